"""ctrl_world_ros: the Ctrl-World video world model as a virtual DROID robot for ROS 2.

Importing the package sets ``MUJOCO_GL=egl`` (headless offscreen rendering for the
simulator) when the variable is unset: mujoco reads it when it is first imported, and
pytorch-kinematics imports mujoco, so it must be set before any submodule loads. Set
``MUJOCO_GL`` yourself (e.g. ``osmesa`` or ``glfw``) to choose another OpenGL backend.
"""

import os

os.environ.setdefault('MUJOCO_GL', 'egl')

__version__ = '0.1.0'
