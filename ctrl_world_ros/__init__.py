"""ctrl_world_ros: the Ctrl-World video world model as a virtual DROID robot for ROS 2."""

__version__ = '0.1.0'
