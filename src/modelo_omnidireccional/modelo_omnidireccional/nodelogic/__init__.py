"""Each node's message logic, once, without rclpy: used by the node and by `./omni replay`.

A processor (odometry.OdometryProcessor, detector.DetectorProcessor, ekf.EkfProcessor) holds
the node's core object, takes input messages by field name (rclpy messages and rosbags'
deserialized ones have the same fields), applies the node's checks, and returns a `Step`: the
output messages, built through a message factory (messages.RclpyMessages for the node,
messages.RosbagsMessages for the replay), and the log lines with their throttle keys. The node
wires subscriptions, timers, parameters and publishers to it; the replay wires bag messages.
"""
