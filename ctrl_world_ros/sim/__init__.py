"""The reference MuJoCo DROID simulator: scene, calibrated arm, cameras, tasks (no rclpy).

Importing this package sets ``MUJOCO_GL=egl`` (headless offscreen rendering) when the
variable is unset, before any submodule imports mujoco; set ``MUJOCO_GL`` yourself
(e.g. ``osmesa`` or ``glfw``) to choose another OpenGL backend.
"""

import os

os.environ.setdefault('MUJOCO_GL', 'egl')
