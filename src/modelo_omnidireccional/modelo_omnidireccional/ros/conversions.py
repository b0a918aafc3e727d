"""Message <-> core conversions. Planar poses are numpy (x [m], y [m], theta [rad])."""
from __future__ import annotations

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, Quaternion, Transform, TransformStamped

from ..core.geometry import yaw_to_quaternion
# The field-level conversions need no rclpy: they live with the processors, re-exported here.
from ..nodelogic.messages import (all_finite, covariance_3x3, covariance_6x6,  # noqa: F401
                                   pose2d_of, pose2d_of_transform, split_seconds,
                                   stamp_to_seconds, yaw_of)


def seconds_to_stamp(seconds: float) -> Time:
    sec, nanosec = split_seconds(seconds)
    return Time(sec=sec, nanosec=nanosec)


def quaternion_msg(theta: float) -> Quaternion:
    x, y, z, w = yaw_to_quaternion(theta)
    return Quaternion(x=x, y=y, z=z, w=w)


def pose_msg(pose2d) -> Pose:
    msg = Pose()
    msg.position.x, msg.position.y = float(pose2d[0]), float(pose2d[1])
    msg.orientation = quaternion_msg(float(pose2d[2]))
    return msg


def transform_msg(pose2d, z: float = 0.0) -> Transform:
    msg = Transform()
    msg.translation.x, msg.translation.y, msg.translation.z = (float(pose2d[0]),
                                                               float(pose2d[1]), float(z))
    msg.rotation = quaternion_msg(float(pose2d[2]))
    return msg


def transform_stamped(parent: str, child: str, pose2d, stamp: Time,
                      z: float = 0.0) -> TransformStamped:
    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.child_frame_id = child
    msg.transform = transform_msg(pose2d, z)
    return msg
