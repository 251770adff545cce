"""The reference MuJoCo DROID simulator: scene, calibrated arm, cameras, tasks (no rclpy).

Rendering is offscreen; the package root sets ``MUJOCO_GL=egl`` when it is unset (see
:mod:`ctrl_world_ros`).
"""
