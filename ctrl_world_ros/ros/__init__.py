"""The ROS 2 layer: the world-model node, its settings, recorder, conversions and demo.

The only modules of the package that import rclpy (``node_config`` and
``world_model_setup`` are plain Python and usable without a ROS graph).
"""
