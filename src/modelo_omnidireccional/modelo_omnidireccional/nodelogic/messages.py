"""What a processor returns (Step, LogLine), the message factories, and the field-level
conversions and builders shared by the nodes and the replay. No rclpy import: the rclpy
factory imports message classes by name on first use."""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field

import numpy as np

from ..core.geometry import quaternion_to_yaw, yaw_to_quaternion

ODOMETRY_T = 'nav_msgs/msg/Odometry'
POSE_WITH_COVARIANCE_T = 'geometry_msgs/msg/PoseWithCovarianceStamped'
TF_T = 'tf2_msgs/msg/TFMessage'
TRANSFORM_T = 'geometry_msgs/msg/TransformStamped'
TIME_T = 'builtin_interfaces/msg/Time'


# --- what a processor returns -------------------------------------------------------------------
@dataclass(frozen=True)
class LogLine:
    level: str               # 'debug', 'info', 'warn' or 'error'
    text: str                # one line
    key: str = ''            # lines of one key share a throttle (rclpy throttles per call site)
    throttle: float = 0.0    # [s] the node logs a key at most once per this long; 0: every time
    refusal: bool = False    # an input (or its output) was dropped: the replay counts these


@dataclass
class Step:
    """The outputs of one input, in publishing order, and what to log about it."""

    outputs: list = field(default_factory=list)   # (topic, message)
    lines: list = field(default_factory=list)     # LogLine

    def publish(self, topic: str, msg) -> None:
        self.outputs.append((topic, msg))

    def log(self, level: str, text: str, key: str = '', throttle: float = 0.0,
            refusal: bool = False) -> None:
        self.lines.append(LogLine(level, text, key, throttle, refusal))

    def refuse(self, key: str, text: str, throttle: float = 2.0, level: str = 'warn') -> None:
        """An input refused (or an output withheld): a throttled warning the replay counts."""
        self.log(level, text, key, throttle, refusal=True)


# --- message factories --------------------------------------------------------------------------
class RclpyMessages:
    """rclpy message classes by type name ('nav_msgs/msg/Odometry'), imported on first use."""

    def __init__(self):
        self._classes: dict = {}

    def cls(self, msgtype: str):
        found = self._classes.get(msgtype)
        if found is None:
            package, kind, name = msgtype.split('/')
            found = getattr(importlib.import_module(f'{package}.{kind}'), name)
            self._classes[msgtype] = found
        return found

    def new(self, msgtype: str):
        return self.cls(msgtype)()


_NUMPY_TYPES = {'bool': np.bool_, 'byte': np.uint8, 'char': np.uint8, 'int8': np.int8,
                'uint8': np.uint8, 'int16': np.int16, 'uint16': np.uint16, 'int32': np.int32,
                'uint32': np.uint32, 'int64': np.int64, 'uint64': np.uint64,
                'float32': np.float32, 'float64': np.float64}


def _zero_builder(store, msgtype: str, builders: dict):
    """A callable returning a new zeroed rosbags message of msgtype (see new_message); the
    field layout is read from the typestore once per type, nested types share `builders`."""
    found = builders.get(msgtype)
    if found is not None:
        return found
    from rosbags.interfaces import Nodetype

    def field_maker(nodetype, detail):
        if nodetype == Nodetype.BASE:
            typename = detail[0]
            zero = ('' if typename in ('string', 'wstring') else False if typename == 'bool'
                    else 0.0 if typename.startswith('float') else 0)
            return lambda: zero
        if nodetype == Nodetype.NAME:
            return _zero_builder(store, detail, builders)
        (sub_type, sub_detail), length = detail
        if sub_type == Nodetype.BASE and sub_detail[0] in _NUMPY_TYPES:
            dtype = _NUMPY_TYPES[sub_detail[0]]
            size = length if nodetype == Nodetype.ARRAY else 0
            return lambda: np.zeros(size, dtype=dtype)
        if nodetype == Nodetype.ARRAY:
            element = field_maker(sub_type, sub_detail)
            return lambda: [element() for _ in range(length)]
        return list

    _, fields = store.fielddefs[msgtype]
    makers = tuple((name, field_maker(*spec)) for name, spec in fields)
    cls = store.types[msgtype]
    identity = msgtype == 'geometry_msgs/msg/Quaternion'

    def build():
        message = cls(**{name: make() for name, make in makers})
        if identity:
            message.w = 1.0
        return message
    builders[msgtype] = build
    return build


def new_message(store, msgtype: str, builders: dict | None = None):
    """A rosbags message of msgtype with every field at its zero value, as rclpy's constructor
    gives (rosbags classes have no defaults). The one .msg default among the types built here,
    geometry_msgs/Quaternion's w = 1, is kept, so an untouched orientation is the identity.
    `builders` caches the per-type builders between calls (RosbagsMessages keeps one)."""
    return _zero_builder(store, msgtype, {} if builders is None else builders)()


class RosbagsMessages:
    """The rosbags typestore's classes, as RclpyMessages gives rclpy's (zeroed instances)."""

    def __init__(self, store):
        self.store = store
        self._builders: dict = {}

    def cls(self, msgtype: str):
        return self.store.types[msgtype]

    def new(self, msgtype: str):
        return new_message(self.store, msgtype, self._builders)


# --- field conversions --------------------------------------------------------------------------
def stamp_to_seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def split_seconds(seconds: float) -> tuple[int, int]:
    """(sec, nanosec) of a time in seconds, rounded to the nanosecond."""
    sec = math.floor(seconds)
    nanosec = int(round((seconds - sec) * 1e9))
    if nanosec >= 1_000_000_000:   # rounding up to the next second
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), nanosec


def yaw_of(q) -> float:
    return quaternion_to_yaw(q.x, q.y, q.z, q.w)


def pose2d_of(msg) -> np.ndarray:
    """(x, y, yaw) of a geometry_msgs/Pose."""
    return np.array([msg.position.x, msg.position.y, yaw_of(msg.orientation)])


def pose2d_of_transform(msg) -> np.ndarray:
    """(x, y, yaw) of a geometry_msgs/Transform."""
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


# --- builders (fill a factory's zeroed message in place, so both factories give the same) ------
def stamp_msg(messages, seconds: float):
    stamp = messages.new(TIME_T)
    stamp.sec, stamp.nanosec = split_seconds(seconds)
    return stamp


def set_quaternion(q, theta: float) -> None:
    q.x, q.y, q.z, q.w = yaw_to_quaternion(float(theta))


def set_pose(target, pose2d) -> None:
    """geometry_msgs/Pose fields of a planar pose."""
    target.position.x, target.position.y = float(pose2d[0]), float(pose2d[1])
    set_quaternion(target.orientation, pose2d[2])


def covariance_array(cov3) -> np.ndarray:
    # A float64 array: what rosbags serializes, and what rclpy keeps for a float64[36] field.
    return np.array(covariance_6x6(cov3), dtype=np.float64)


def odometry_msg(messages, stamp, frame: str, child: str, pose2d, covariance):
    """nav_msgs/Odometry with the pose and its planar covariance; the twist left at zero."""
    odom = messages.new(ODOMETRY_T)
    odom.header.stamp, odom.header.frame_id = stamp, frame
    odom.child_frame_id = child
    set_pose(odom.pose.pose, pose2d)
    odom.pose.covariance = covariance_array(covariance)
    return odom


def pose_with_covariance_of(messages, odometry):
    """geometry_msgs/PoseWithCovarianceStamped of a nav_msgs/Odometry: its header, pose and
    pose covariance. What AMCL publishes on amcl_pose, and what RViz and the Foxglove-family
    3D panels draw with its covariance ellipse (some of them draw no Odometry)."""
    msg = messages.new(POSE_WITH_COVARIANCE_T)
    msg.header = odometry.header
    msg.pose = odometry.pose
    return msg


def tf_msg(messages, parent: str, child: str, pose2d, stamp, z: float = 0.0):
    """tf2_msgs/TFMessage holding the one planar transform parent -> child."""
    t = messages.new(TRANSFORM_T)
    t.header.stamp, t.header.frame_id, t.child_frame_id = stamp, parent, child
    t.transform.translation.x = float(pose2d[0])
    t.transform.translation.y = float(pose2d[1])
    t.transform.translation.z = float(z)
    set_quaternion(t.transform.rotation, pose2d[2])
    array = messages.new(TF_T)
    array.transforms = [t]
    return array
