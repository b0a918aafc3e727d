"""The executables: thin rclpy adapters around the core, one module each."""
