"""QoS profiles used across the project, named for what they are for."""
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

# Commands, odometry, landmarks: what `ros2 topic pub` and rclcpp use by default.
DEFAULT = QoSProfile(depth=10)

# Data a late subscriber must still get (the map of posts, the waypoints, /tf_static):
# transient-local, like a latched topic.
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     history=HistoryPolicy.KEEP_LAST)

# /tf_static keeps every static transform published, as tf2_ros does.
TF_STATIC = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL,
                       history=HistoryPolicy.KEEP_LAST)

TF = QoSProfile(depth=100)

# LiDAR scans: best effort is what drivers publish; a best-effort subscriber also matches
# a reliable publisher, so this reads both.
SENSOR = qos_profile_sensor_data
