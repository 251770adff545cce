"""DROID robot facts: URDF, kinematics, action semantics and adapters (no rclpy)."""
