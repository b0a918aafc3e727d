"""Numpy-only core: nothing under this package imports rclpy or message types."""
