"""The ROS 2 layer: the robot nodes (world model, simulator), settings, recorder, demo.

The only modules of the package that import rclpy (``node_config``, ``sim_robot_config``
and ``world_model_setup`` are plain Python and usable without a ROS graph). What both robot
nodes share (interface, command checks, chunking, episodes) is in ``robot_interface``,
with their observation publishers in ``observation_outputs`` and their recording in
``episode_recorder``; what every node process shares (parameters declared, start-up, spin,
exit status) in ``node_startup``.
"""
