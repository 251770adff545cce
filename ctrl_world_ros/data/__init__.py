"""Datasets and episode readers (no rclpy)."""
