"""Message <-> core conversions. Planar poses are numpy (x [m], y [m], theta [rad])."""
from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, Quaternion, Transform, TransformStamped

from ..core.geometry import quaternion_to_yaw, yaw_to_quaternion


def stamp_to_seconds(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(seconds: float) -> Time:
    sec = math.floor(seconds)
    nanosec = int(round((seconds - sec) * 1e9))
    if nanosec >= 1_000_000_000:   # rounding up to the next second
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return Time(sec=int(sec), nanosec=nanosec)


def quaternion_msg(theta: float) -> Quaternion:
    x, y, z, w = yaw_to_quaternion(theta)
    return Quaternion(x=x, y=y, z=z, w=w)


def yaw_of(q: Quaternion) -> float:
    return quaternion_to_yaw(q.x, q.y, q.z, q.w)


def pose_msg(pose2d) -> Pose:
    msg = Pose()
    msg.position.x, msg.position.y = float(pose2d[0]), float(pose2d[1])
    msg.orientation = quaternion_msg(float(pose2d[2]))
    return msg


def pose2d_of(msg: Pose) -> np.ndarray:
    return np.array([msg.position.x, msg.position.y, yaw_of(msg.orientation)])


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


def pose2d_of_transform(msg: Transform) -> np.ndarray:
    return np.array([msg.translation.x, msg.translation.y, yaw_of(msg.rotation)])


def covariance_6x6(cov3: np.ndarray, unused_variance: float = 1e6) -> list[float]:
    """Place a planar (x, y, yaw) covariance in ROS's row-major 6x6 (x, y, z, roll, pitch, yaw).

    z, roll and pitch are not estimated: a large variance says so (as robot_localization does in
    2D mode) rather than a zero that would claim certainty."""
    full = np.zeros((6, 6))
    idx = [0, 1, 5]
    full[np.ix_(idx, idx)] = cov3
    for i in (2, 3, 4):
        full[i, i] = unused_variance
    return full.reshape(-1).tolist()


def covariance_3x3(cov36) -> np.ndarray:
    """Inverse of covariance_6x6: the (x, y, yaw) block."""
    full = np.asarray(cov36, dtype=float).reshape(6, 6)
    idx = [0, 1, 5]
    return full[np.ix_(idx, idx)]


def all_finite(*values) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in values)
