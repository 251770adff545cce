"""The imagination engine: frame memory, history selection, chunking, prediction (no rclpy)."""
