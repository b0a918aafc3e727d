"""Offline replay of a recorded rosbag2 bag through the nodes' logic (`./omni replay`).

`replay_bag(BAG, OUT, nodes=('odometry', 'detector', 'ekf'))` reads BAG (sqlite3 or MCAP, e.g.
a course-scene recording) in log-time order and hands each message to the chosen nodes' core
objects exactly as the nodes do (same parameter tables and `build_config`, same conversions,
same refusals), as fast as the machine allows and without DDS or clocks, so the result is a
function of the bag and the parameters only. It writes the MCAP bag OUT: every recorded
message (bytes untouched) except what a replayed node produces, plus the new outputs, each
stamped with the log time of the input message that produced it.

    node      consumes                         produces (recorded copies are dropped)
    odometry  /robot/encoders                  /robot/odometry; /tf odom -> base_link
    detector  /robot/front_laser/scan; TF      /landmarks; /landmarks/markers
    ekf       /robot/odometry; /landmarks;     /robot/odometry_ekf; /tf map -> base_link_ekf
              /posts; TF (map -> odom)         (or map -> odom with publish_map_to_odom);
                                               /ekf/diagnostics is dropped, not re-made

A replayed node's input that another replayed node produces comes from that node only (the
recorded copy is dropped): `--nodes odometry,ekf` runs the EKF on the new odometry. Not
re-made: the odometry node's wheel commands (timer-driven; the recorded ones drove the robot)
and the EKF's timer-driven diagnostics.

Parameters: each node's declared defaults (PARAMS), then the package's config/<node>.yaml,
then `params_file` (ROS 2 format: `node_name: ros__parameters: ...` or `/**:`), checked as
rclpy and the node check them (type, range, choices, then build_config); an error is one line.

Where the node would wait for /posts and the bag has none (course-scene recordings hold only
/tf and the sensors) and map_file is empty, the EKF uses the default world's posts (the course
scene's) and says so.
"""
from __future__ import annotations

import math
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np
import yaml

from . import bags
from .core.detector import PostDetector, validate_scan
from .core.ekf import INVALID, validate_posts
from .core.errors import ConfigError, OmniError
from .core.geometry import compose, yaw_to_quaternion
from .core.localizer import EkfLocalizer
from .core.odometry import WheelOdometry
from .launching import config_path
from .nodes import ekf_node, laser_detector_node, omni_odometry_node
from .ros import qos
from .ros.conversions import (all_finite, covariance_6x6, pose2d_of, seconds_to_stamp,
                              stamp_to_seconds)
from .ros.params import _check_choice
from .ros.tf_cache import TransformTree

NODE_CHOICES = ('odometry', 'detector', 'ekf')

ENCODERS, SCAN, ODOMETRY, LANDMARKS, MARKERS, POSTS = (
    '/robot/encoders', '/robot/front_laser/scan', '/robot/odometry', '/landmarks',
    '/landmarks/markers', '/posts')
ODOMETRY_EKF, DIAGNOSTICS, TF, TF_STATIC = ('/robot/odometry_ekf', '/ekf/diagnostics', '/tf',
                                            '/tf_static')
ODOMETRY_T, TF_T, LANDMARKS_T, MARKERS_T = ('nav_msgs/msg/Odometry', 'tf2_msgs/msg/TFMessage',
                                            'robmovil_msgs/msg/LandmarkArray',
                                            'visualization_msgs/msg/MarkerArray')
# Parameters rclpy declares itself; a params file may set them for any node.
_ROS_OWNED = frozenset({'use_sim_time', 'start_type_description_service', 'qos_overrides'})
# Outputs of a replayed node that depend on its timers, not on its inputs: dropped, not re-made.
_NOT_REMADE = frozenset({'/ekf/diagnostics'})
_REFUSALS_LOGGED = 10   # per node; later ones are only counted (the node throttles its warnings)


class ReplayError(OmniError):
    """The replay cannot start: bad arguments, parameters or bag."""


@dataclass(frozen=True)
class _Kind:
    module: object        # the node module: PARAMS, build_config
    executable: str       # its config/*.yaml is found by executable name
    node_name: str        # its key in a parameters file


KINDS = {
    'odometry': _Kind(omni_odometry_node, 'omni_odometry_node', 'omni_odometry'),
    'detector': _Kind(laser_detector_node, 'laser_detector_node', 'laser_detector'),
    'ekf': _Kind(ekf_node, 'ekf_node', ekf_node.NODE_NAME),
}


# --- parameters ---------------------------------------------------------------------------------
def parse_nodes(text: str | Iterable[str]) -> tuple[str, ...]:
    """'odometry,ekf' (or a list) -> the names in pipeline order; unknown or empty: ReplayError."""
    names = [n.strip() for n in (text.split(',') if isinstance(text, str) else text)]
    names = [n for n in names if n]
    unknown = [n for n in names if n not in KINDS]
    if unknown or not names:
        raise ReplayError(f"--nodes must list some of {', '.join(NODE_CHOICES)}, got "
                          f"{','.join(names) if names else 'nothing'}")
    return tuple(n for n in NODE_CHOICES if n in names)


def _type_name(default) -> str:
    for kind, name in ((bool, 'bool'), (int, 'integer'), (float, 'float'), (str, 'string'),
                       (list, 'list of floats')):
        if isinstance(default, kind):
            return name
    return type(default).__name__


def _checked_value(spec, value, where: str):
    """The value as the node would hold it, or ReplayError: type (float accepts an integer, as
    DeclaredParameters does), range (inclusive, as the descriptor makes rclpy enforce), choices."""
    default = spec.default
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = number
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, list):
        ok = isinstance(value, list) and all(isinstance(v, (int, float))
                                             and not isinstance(v, bool) for v in value)
        value = [float(v) for v in value] if ok else value
    else:
        ok = type(value) is type(default)
    if not ok:
        raise ReplayError(f'{where} must be a {_type_name(default)}, got {value!r}')
    if spec.range is not None and number and not isinstance(default, bool):
        lo, hi = spec.range
        if not lo <= value <= hi:
            raise ReplayError(f'{where} = {value!r} is outside its range [{lo:g}, {hi:g}]')
    try:
        _check_choice(spec, value)
    except ConfigError as error:
        raise ReplayError(f'{where}: {error}') from None
    return value


def _apply_params_file(path: str, kind: _Kind, values: dict) -> None:
    try:
        with open(path, encoding='utf-8') as f:
            document = yaml.safe_load(f)
    except OSError as error:
        raise ReplayError(f'parameters file {path}: {error.strerror or error}') from None
    except yaml.YAMLError as error:
        raise ReplayError(f'parameters file {path} is not valid YAML: '
                          f'{" ".join(str(error).split())}') from None
    if document is None:
        return
    if not isinstance(document, dict):
        raise ReplayError(f'parameters file {path}: expected `node_name: ros__parameters: '
                          '{...}` entries')
    specs = {p.name: p for p in kind.module.PARAMS}
    for key, section in document.items():
        wildcard = key == '/**'
        if not wildcard and str(key).lstrip('/') != kind.node_name:
            continue
        params = section.get('ros__parameters') if isinstance(section, dict) else None
        if not isinstance(params, dict):
            if isinstance(section, dict) and params is None and 'ros__parameters' in section:
                continue   # `ros__parameters:` with nothing under it
            raise ReplayError(f'parameters file {path}: {key}: expected a ros__parameters '
                              'mapping')
        for name, value in params.items():
            spec = specs.get(name)
            if spec is None:
                if wildcard or name in _ROS_OWNED:
                    continue   # /** is for every node: the others' parameters are not ours
                raise ReplayError(f'parameters file {path}: {kind.node_name} has no '
                                  f'parameter {name!r}')
            values[name] = _checked_value(spec, value,
                                          f'{path}: {kind.node_name} parameter {name}')


def node_parameters(node: str, params_file: str | None = None) -> dict:
    """The parameter values node ('odometry', 'detector', 'ekf') runs with under ./omni up:
    declared defaults, then config/<node>.yaml, then params_file."""
    kind = KINDS[node]
    values = {spec.name: spec.default for spec in kind.module.PARAMS}
    default_file = config_path(kind.executable)
    for path in ([default_file] if default_file else []) + ([params_file] if params_file else []):
        _apply_params_file(str(path), kind, values)
    return values


def node_config(node: str, params_file: str | None = None):
    """The node's build_config of node_parameters (its validated configuration dataclass)."""
    kind = KINDS[node]
    try:
        return kind.module.build_config(dict(node_parameters(node, params_file)))
    except ConfigError as error:
        raise ReplayError(f'{kind.node_name}: invalid parameter: {error}') from None


# --- rosbags messages ---------------------------------------------------------------------------
_NUMPY_TYPES = {'bool': np.bool_, 'byte': np.uint8, 'char': np.uint8, 'int8': np.int8,
                'uint8': np.uint8, 'int16': np.int16, 'uint16': np.uint16, 'int32': np.int32,
                'uint32': np.uint32, 'int64': np.int64, 'uint64': np.uint64,
                'float32': np.float32, 'float64': np.float64}


def new_message(store, msgtype: str):
    """A rosbags message of msgtype with every field at its zero value, as rclpy's constructor
    gives (rosbags classes have no defaults). The one .msg default among the types built here,
    geometry_msgs/Quaternion's w = 1, is kept, so an untouched orientation is the identity."""
    from rosbags.interfaces import Nodetype

    def value(nodetype, detail):
        if nodetype == Nodetype.BASE:
            typename = detail[0]
            if typename in ('string', 'wstring'):
                return ''
            if typename == 'bool':
                return False
            return 0.0 if typename.startswith('float') else 0
        if nodetype == Nodetype.NAME:
            return new_message(store, detail)
        (sub_type, sub_detail), length = detail
        numeric = sub_type == Nodetype.BASE and sub_detail[0] in _NUMPY_TYPES
        if nodetype == Nodetype.ARRAY:
            if numeric:
                return np.zeros(length, dtype=_NUMPY_TYPES[sub_detail[0]])
            return [value(sub_type, sub_detail) for _ in range(length)]
        return np.zeros(0, dtype=_NUMPY_TYPES[sub_detail[0]]) if numeric else []

    _, fields = store.fielddefs[msgtype]
    message = store.types[msgtype](**{name: value(*spec) for name, spec in fields})
    if msgtype == 'geometry_msgs/msg/Quaternion':
        message.w = 1.0
    return message


def _set_quaternion(q, theta: float) -> None:
    q.x, q.y, q.z, q.w = yaw_to_quaternion(float(theta))


def _set_pose(target, pose2d) -> None:
    """geometry_msgs/Pose fields of a planar pose, as conversions.pose_msg sets them."""
    target.position.x, target.position.y = float(pose2d[0]), float(pose2d[1])
    _set_quaternion(target.orientation, pose2d[2])


def _stamp(store, seconds: float):
    """builtin_interfaces/Time of seconds, as conversions.seconds_to_stamp rounds it."""
    rclpy_time = seconds_to_stamp(seconds)
    stamp = new_message(store, 'builtin_interfaces/msg/Time')
    stamp.sec, stamp.nanosec = rclpy_time.sec, rclpy_time.nanosec
    return stamp


def _transform_stamped(store, parent: str, child: str, pose2d, stamp):
    """conversions.transform_stamped as a rosbags message."""
    msg = new_message(store, 'geometry_msgs/msg/TransformStamped')
    msg.header.stamp, msg.header.frame_id, msg.child_frame_id = stamp, parent, child
    msg.transform.translation.x = float(pose2d[0])
    msg.transform.translation.y = float(pose2d[1])
    _set_quaternion(msg.transform.rotation, pose2d[2])
    return msg


def _covariance(cov3) -> np.ndarray:
    return np.array(covariance_6x6(cov3), dtype=np.float64)


def _qos(profile):
    return bags.make_qos(profile.history.value, profile.depth, profile.reliability.value,
                         profile.durability.value, profile.deadline.nanoseconds,
                         profile.lifespan.nanoseconds, profile.liveliness.value,
                         profile.liveliness_lease_duration.nanoseconds,
                         profile.avoid_ros_namespace_conventions)


def _frame(name: str) -> str:
    return name.lstrip('/')


# --- the replay ---------------------------------------------------------------------------------
@dataclass
class ReplayResult:
    """What a replay read, wrote, dropped and refused."""

    output: Path
    nodes: tuple
    messages_read: int = 0
    seconds: float = 0.0                                     # wall time of the replay
    written: dict = field(default_factory=dict)              # topic -> messages written
    produced: dict = field(default_factory=dict)             # topic -> new messages among them
    replaced: dict = field(default_factory=dict)             # topic -> recorded messages dropped
    replaced_transforms: dict = field(default_factory=dict)  # 'parent -> child' -> dropped
    not_remade: dict = field(default_factory=dict)           # topic -> recorded, dropped
    refused: dict = field(default_factory=dict)              # (node, reason) -> count
    not_copied: dict = field(default_factory=dict)           # topic -> reason (type unknown)
    notes: list = field(default_factory=list)                # what each node decided, once

    def refused_count(self, node: str | None = None) -> int:
        return sum(n for (who, _), n in self.refused.items() if node in (None, who))

    def summary_lines(self) -> list[str]:
        rate = self.messages_read / self.seconds if self.seconds > 0 else float('inf')
        lines = [f'{self.messages_read} messages replayed through {", ".join(self.nodes)} in '
                 f'{self.seconds:.2f} s ({rate:.0f} messages/s) -> {self.output}']
        if self.produced:
            lines.append('new: ' + ', '.join(f'{t} {n}' for t, n in sorted(self.produced.items())))
        dropped = [f'{t} {n}' for t, n in sorted(self.replaced.items())]
        dropped += [f'/tf {e} {n}' for e, n in sorted(self.replaced_transforms.items())]
        if dropped:
            lines.append('recorded outputs replaced: ' + ', '.join(dropped))
        if self.not_remade:
            lines.append('recorded outputs dropped, not re-made (timer-driven): ' + ', '.join(
                f'{t} {n}' for t, n in sorted(self.not_remade.items())))
        for (node, reason), n in sorted(self.refused.items()):
            lines.append(f'{node}: {n} input message(s) refused: {reason}')
        for topic, reason in sorted(self.not_copied.items()):
            lines.append(f'not copied: {topic}: {reason}')
        return lines


class _Session:
    """The message bus of one replay: the bag's messages and the nodes' outputs, in order."""

    def __init__(self, store, writer: bags.McapBagWriter, result: ReplayResult, log):
        self.store = store
        self.writer = writer
        self.result = result
        self.log = log
        self.tf = TransformTree(lambda text: self.refuse('tf', text, None))
        self.subscribers: dict[str, list] = {}
        self.replaced_topics: set[str] = set()
        self.replaced_edges: set[tuple[str, str]] = set()
        self._logged: dict[str, int] = {}
        self.log_time = 0   # [ns] of the input being processed: the stamp of every output

    # --- wiring -------------------------------------------------------------------------------
    def subscribe(self, topic: str, callback) -> None:
        self.subscribers.setdefault(topic, []).append(callback)

    def note(self, node: str, text: str) -> None:
        self.result.notes.append(f'{node}: {text}')
        self.log(f'{node}: {text}')

    def refuse(self, node: str, reason: str, log_time: Optional[int] = -1) -> None:
        log_time = self.log_time if log_time == -1 else log_time
        key = (node, reason)
        self.result.refused[key] = self.result.refused.get(key, 0) + 1
        shown = self._logged.get(node, 0)
        if shown < _REFUSALS_LOGGED:
            self._logged[node] = shown + 1
            when = f' (log time {log_time * 1e-9:.9f} s)' if log_time is not None else ''
            more = '; further refusals only counted' if shown + 1 == _REFUSALS_LOGGED else ''
            self.log(f'{node}: {reason}{when}{more}')

    # --- input --------------------------------------------------------------------------------
    def feed(self, connection, log_time: int, raw: bytes) -> None:
        topic = connection.topic
        self.log_time = log_time
        self.result.messages_read += 1
        if topic in self.replaced_topics:
            counts = self.result.not_remade if topic in _NOT_REMADE else self.result.replaced
            counts[topic] = counts.get(topic, 0) + 1
            return
        consumers = self.subscribers.get(topic, ())
        msg = None
        if topic in (TF, TF_STATIC) or consumers:
            msg = self._deserialize(topic, connection.msgtype, raw)
        if topic == TF and msg is not None and self.replaced_edges:
            kept = []
            for t in msg.transforms:
                edge = (_frame(t.header.frame_id), _frame(t.child_frame_id))
                if edge in self.replaced_edges:
                    name = f'{edge[0]} -> {edge[1]}'
                    counts = self.result.replaced_transforms
                    counts[name] = counts.get(name, 0) + 1
                else:
                    kept.append(t)
            if len(kept) != len(msg.transforms):
                if not kept:
                    return
                msg = self.store.types[TF_T](transforms=kept)
                raw = bags.serialize(self.store, msg, TF_T)
        self._write(topic, connection.msgtype, log_time, raw, connection)
        if msg is not None:
            self._deliver(topic, msg)

    def _deserialize(self, topic: str, msgtype: str, raw: bytes):
        try:
            return bags.deserialize(self.store, raw, msgtype)
        except Exception as error:   # rosbags raises several types on truncated or alien CDR
            node = next((name for name, t in (('odometry', ENCODERS), ('detector', SCAN))
                         if t == topic), 'replay')
            self.refuse(node, f'{topic}: cannot deserialize a {msgtype}: '
                              f'{" ".join(str(error).split()) or type(error).__name__}')
            return None

    def _write(self, topic: str, msgtype: str, log_time: int, raw: bytes, connection=None,
               profile=None) -> None:
        if topic in self.result.not_copied:
            return
        if not self.writer.has_topic(topic):
            offered = []
            if connection is not None:
                offered = list(getattr(getattr(connection, 'ext', None),
                                       'offered_qos_profiles', None) or [])
            elif profile is not None:
                offered = [_qos(profile)]
            try:
                self.writer.add_topic(topic, msgtype, offered)
            except bags.BagError as error:
                self.result.not_copied[topic] = str(error)
                self.log(f'{topic} not copied: {error}')
                return
        self.writer.write(topic, log_time, raw)
        self.result.written[topic] = self.result.written.get(topic, 0) + 1

    def _deliver(self, topic: str, msg) -> None:
        if topic in (TF, TF_STATIC):
            self.tf.store(msg, topic == TF_STATIC)
        for callback in self.subscribers.get(topic, ()):
            callback(msg)

    # --- output -------------------------------------------------------------------------------
    def publish(self, topic: str, msgtype: str, msg, profile) -> None:
        """Write a node's output at the current log time, then deliver it as a subscriber
        would get it: deserialized from the bytes (so float32 fields arrive rounded)."""
        raw = bags.serialize(self.store, msg, msgtype)
        self._write(topic, msgtype, self.log_time, raw, profile=profile)
        self.result.produced[topic] = self.result.produced.get(topic, 0) + 1
        self._deliver(topic, bags.deserialize(self.store, raw, msgtype))


# --- the nodes' logic ---------------------------------------------------------------------------
class _OdometryReplay:
    """omni_odometry_node.on_encoders / publish_odometry."""

    def __init__(self, config, session: _Session):
        self.cfg, self.session = config, session
        self.odometry = WheelOdometry(config.odometry)
        session.subscribe(ENCODERS, self.on_encoders)
        session.replaced_topics.add(ODOMETRY)
        if config.publish_tf:
            session.replaced_edges.add((_frame(config.odom_frame), _frame(config.base_frame)))

    def on_encoders(self, msg) -> None:
        if len(msg.ticks) != 4:
            self.session.refuse('odometry', f'encoders refused: {len(msg.ticks)} ticks, expected '
                                            '4 (FL, FR, RL, RR)')
            return
        result = self.odometry.update(np.asarray(msg.ticks, dtype=np.int64),
                                      stamp_to_seconds(msg.header.stamp))
        if not result.accepted:
            self.session.refuse('odometry', f'encoders refused: {result.reason}')
            return
        if result.initialised:
            return
        cfg, store = self.cfg, self.session.store
        stamp = msg.header.stamp
        odom = new_message(store, ODOMETRY_T)
        odom.header.stamp, odom.header.frame_id = stamp, cfg.odom_frame
        odom.child_frame_id = cfg.base_frame
        _set_pose(odom.pose.pose, result.pose)
        odom.pose.covariance = _covariance(result.covariance)
        odom.twist.twist.linear.x = float(result.twist[0])
        odom.twist.twist.linear.y = float(result.twist[1])
        odom.twist.twist.angular.z = float(result.twist[2])
        odom.twist.covariance = _covariance(result.twist_covariance)
        self.session.publish(ODOMETRY, ODOMETRY_T, odom, qos.DEFAULT)
        if cfg.publish_tf:
            transform = _transform_stamped(store, cfg.odom_frame, cfg.base_frame, result.pose,
                                           stamp)
            self.session.publish(TF, TF_T, store.types[TF_T](transforms=[transform]), qos.TF)


class _DetectorReplay:
    """laser_detector_node.on_scan / laser_pose / publish."""

    def __init__(self, config, session: _Session):
        self.cfg, self.session = config, session
        self.detector = PostDetector(config.detector)
        self._pose_source = None
        session.subscribe(SCAN, self.on_scan)
        session.replaced_topics.update((LANDMARKS, MARKERS))

    def on_scan(self, msg) -> None:
        reason = validate_scan(len(msg.ranges), msg.angle_min, msg.angle_max,
                               msg.angle_increment)
        laser_pose = self.laser_pose(msg.header.frame_id) if reason is None else None
        if reason is None:
            result = self.detector.detect(np.asarray(msg.ranges, dtype=float), msg.angle_min,
                                          msg.angle_increment, msg.range_min, msg.range_max,
                                          laser_pose)
            reason = result.scan_error
        if reason is not None:
            self.session.refuse('detector', f'scan refused: {reason}')
            return
        self.publish(msg.header.stamp, result.detections)

    def laser_pose(self, frame: str) -> tuple:
        cfg = self.cfg
        found = self.session.tf.lookup(cfg.base_frame, frame) if frame else None
        if found is not None:
            pose = tuple(float(v) for v in found.pose)
            source = ('tf', frame, pose)
            text = (f'laser pose from TF {cfg.base_frame} -> {frame}: '
                    f'({pose[0]:.4g} m, {pose[1]:.4g} m, {pose[2]:.4g} rad)')
        else:
            pose = cfg.laser_pose
            source = ('parameters', frame, pose)
            why = f'no transform {cfg.base_frame} -> {frame}' if frame else 'scan has no frame_id'
            text = (f'laser pose from parameters laser_x/laser_y/laser_yaw ({why}): '
                    f'({pose[0]:.4g} m, {pose[1]:.4g} m, {pose[2]:.4g} rad)')
        if source != self._pose_source:
            self._pose_source = source
            self.session.note('detector', text)
        return pose

    def publish(self, stamp, detections) -> None:
        cfg, store = self.cfg, self.session.store
        Landmark = store.types['robmovil_msgs/msg/Landmark']
        landmarks = new_message(store, LANDMARKS_T)
        landmarks.header.stamp, landmarks.header.frame_id = stamp, cfg.base_frame
        landmarks.landmarks = [Landmark(range=float(d.range), bearing=float(d.bearing))
                               for d in detections]
        self.session.publish(LANDMARKS, LANDMARKS_T, landmarks, qos.DEFAULT)

        marker_type = 'visualization_msgs/msg/Marker'
        Marker = store.types[marker_type]
        clear = new_message(store, marker_type)
        clear.action, clear.ns = Marker.DELETEALL, laser_detector_node.MARKER_NAMESPACE
        clear.header.stamp, clear.header.frame_id = stamp, cfg.base_frame
        markers = [clear]
        diameter = 2.0 * cfg.detector.post_radius
        height = laser_detector_node.MARKER_HEIGHT
        for k, d in enumerate(detections):
            m = new_message(store, marker_type)
            m.ns, m.id, m.type, m.action = (laser_detector_node.MARKER_NAMESPACE, k,
                                            Marker.CYLINDER, Marker.ADD)
            m.header.stamp, m.header.frame_id = stamp, cfg.base_frame
            m.pose.position.x, m.pose.position.y = float(d.x), float(d.y)
            m.pose.position.z = 0.5 * height
            m.pose.orientation.w = 1.0
            m.scale.x, m.scale.y, m.scale.z = diameter, diameter, height
            m.color.r, m.color.g, m.color.b, m.color.a = 1.0, 0.5, 0.0, 0.8
            markers.append(m)
        array = store.types[MARKERS_T](markers=markers)
        self.session.publish(MARKERS, MARKERS_T, array, qos.DEFAULT)


class _EkfReplay:
    """ekf_node.on_posts / on_odometry / start / on_landmarks / publish_estimate (the filter
    never restarts: parameters do not change during a replay; diagnostics are timer-driven)."""

    def __init__(self, config, session: _Session, bag_has_posts: bool):
        self.cfg, self.session = config, session
        self.posts = None
        self.map_source = ''
        if config.map_file:
            try:
                self.posts = ekf_node.load_map_file(config.map_file)
            except ConfigError as error:
                raise ReplayError(f'{ekf_node.NODE_NAME}: invalid parameter: map_file: '
                                  f'{error}') from None
            self.map_source = config.map_file
        elif not bag_has_posts:
            from .core.simulator import default_world_path, load_world
            path = default_world_path()
            self.posts = validate_posts(load_world(path).world.posts)
            self.map_source = f'the default world {path.name}'
            session.note('ekf', f'map: {len(self.posts)} posts from {self.map_source} (the bag '
                                'has no /posts and map_file is empty)')
        self.localizer: Optional[EkfLocalizer] = None
        self.last_odom = None        # (stamp [s], TwistWithCovariance message)
        self._stamps: OrderedDict = OrderedDict()
        self._last_tf_stamp = -math.inf
        self._waiting_noted = False
        session.subscribe(POSTS, self.on_posts)
        session.subscribe(ODOMETRY, self.on_odometry)
        session.subscribe(LANDMARKS, self.on_landmarks)
        session.replaced_topics.update((ODOMETRY_EKF, DIAGNOSTICS))
        child = config.odom_frame if config.publish_map_to_odom else config.ekf_frame
        session.replaced_edges.add((_frame(config.map_frame), _frame(child)))

    def on_posts(self, msg) -> None:
        cfg = self.cfg
        problem = ''
        if msg.header.frame_id and msg.header.frame_id != cfg.map_frame:
            problem = f'frame {msg.header.frame_id!r}, expected {cfg.map_frame!r}'
        elif not msg.poses:
            problem = 'empty'
        else:
            try:
                posts = validate_posts([[p.position.x, p.position.y] for p in msg.poses])
            except ConfigError as error:
                problem = str(error)
        if problem:
            self.session.refuse('ekf', f'/posts refused: {problem}')
            return
        if self.posts is not None and posts.shape == self.posts.shape \
                and np.array_equal(posts, self.posts):
            self.map_source = '/posts'
            return
        if self.localizer is not None:
            result = self.localizer.set_map(posts)
            if not result.accepted:
                self.session.refuse('ekf', f'/posts refused: {result.reason}')
                return
        self.posts, self.map_source = posts, '/posts'
        self.session.note('ekf', f'map: {len(posts)} posts from /posts')

    def on_odometry(self, msg) -> None:
        cfg = self.cfg
        if msg.header.frame_id and msg.header.frame_id != cfg.odom_frame:
            self.session.refuse('ekf', f'odometry refused: frame {msg.header.frame_id!r}, '
                                       f'expected {cfg.odom_frame!r}')
            return
        stamp = stamp_to_seconds(msg.header.stamp)
        pose = pose2d_of(msg.pose.pose)
        t = msg.twist.twist
        twist = np.array([t.linear.x, t.linear.y, t.angular.z])
        if self.localizer is None:
            if not all_finite(pose, twist):
                self.session.refuse('ekf', 'odometry refused: pose and twist must be finite')
                return
            if not self.start(pose):
                return
        result = self.localizer.on_odometry(stamp, pose, twist)
        if not result.accepted:
            self.session.refuse('ekf', f'odometry refused: {result.reason}')
            return
        if self.last_odom is None or stamp > self.last_odom[0]:
            self.last_odom = (stamp, msg.twist)
        self._remember(stamp, msg.header.stamp)
        self.publish_estimate()

    def start(self, odom_pose) -> bool:
        cfg = self.cfg
        if cfg.initial_pose_source == 'parameter':
            pose, origin = np.array(cfg.initial_pose), 'parameter initial_pose'
        else:
            found = self.session.tf.lookup(cfg.map_frame, cfg.odom_frame)
            if found is None:
                if not self._waiting_noted:
                    self._waiting_noted = True
                    self.session.note('ekf', f'waiting for the initial pose: no transform '
                                             f'{cfg.map_frame} -> {cfg.odom_frame} yet; odometry '
                                             'before it is not used')
                return False
            pose = compose(found.pose, odom_pose)
            origin = (f'{cfg.map_frame} -> {cfg.odom_frame} {ekf_node._fmt(found.pose)} o first '
                      f'odometry {ekf_node._fmt(odom_pose)}')
        self.localizer = EkfLocalizer(cfg.ekf, pose, posts=self.posts)
        self.session.note('ekf', f'filter started at {ekf_node._fmt(self.localizer.pose)} in '
                                 f'{cfg.map_frame} from {origin} '
                                 f'(log time {self.session.log_time * 1e-9:.9f} s)')
        return True

    def on_landmarks(self, msg) -> None:
        cfg = self.cfg
        if msg.header.frame_id and msg.header.frame_id != cfg.base_frame:
            self.session.refuse('ekf', f'landmarks refused: frame {msg.header.frame_id!r}, '
                                       f'expected {cfg.base_frame!r}')
            return
        if self.localizer is None:
            self.session.refuse('ekf', 'landmarks refused: no map of posts yet (/posts or '
                                       'map_file)' if self.posts is None else
                                'landmarks dropped: the filter waits for its initial pose')
            return
        detections = np.array([[lm.range, lm.bearing] for lm in msg.landmarks],
                              dtype=float).reshape(-1, 2)
        stamp = stamp_to_seconds(msg.header.stamp)
        result = self.localizer.on_landmarks(stamp, detections)
        if not result.accepted:
            self.session.refuse('ekf', f'landmarks refused: {result.reason}')
            return
        invalid = [u for u in result.updates if u.status == INVALID]
        if invalid:
            self.session.refuse('ekf', f'landmarks refused: {invalid[0].reason}')
        if len(detections):
            self._remember(stamp, msg.header.stamp)
            self.publish_estimate()

    def _remember(self, stamp: float, msg_stamp) -> None:
        self._stamps[stamp] = msg_stamp
        while len(self._stamps) > ekf_node._STAMPS_KEPT:
            self._stamps.popitem(last=False)

    def publish_estimate(self) -> None:
        cfg, store, localizer = self.cfg, self.session.store, self.localizer
        t = localizer.stamp
        stamp = self._stamps.get(t)
        if stamp is None:
            stamp = _stamp(store, t)
        pose, covariance = localizer.pose, localizer.covariance
        if not all_finite(pose, covariance):
            self.session.refuse('ekf', 'estimate is not finite: not published')
            return
        odom = new_message(store, ODOMETRY_T)
        odom.header.stamp, odom.header.frame_id = stamp, cfg.map_frame
        odom.child_frame_id = cfg.ekf_frame
        _set_pose(odom.pose.pose, pose)
        odom.pose.covariance = _covariance(covariance)
        if self.last_odom is not None:
            odom.twist = self.last_odom[1]
        self.session.publish(ODOMETRY_EKF, ODOMETRY_T, odom, qos.DEFAULT)
        if t > self._last_tf_stamp:
            self._last_tf_stamp = t
            if cfg.publish_map_to_odom:
                transform = _transform_stamped(store, cfg.map_frame, cfg.odom_frame,
                                               localizer.map_to_odom(), stamp)
            else:
                transform = _transform_stamped(store, cfg.map_frame, cfg.ekf_frame, pose, stamp)
            self.session.publish(TF, TF_T, store.types[TF_T](transforms=[transform]), qos.TF)


def _stderr(text: str) -> None:
    print(f'omni replay: {text}', file=sys.stderr)


def replay_bag(bag, output, nodes=NODE_CHOICES, params_file: str | None = None,
               log: Callable[[str], None] | None = _stderr) -> ReplayResult:
    """Replay bag through `nodes` (names or 'odometry,detector,ekf') into the new MCAP bag
    `output`; see the module doc. Raises ReplayError (or bags.BagError) before writing
    anything when the arguments, parameters or bag are unusable."""
    log = log or (lambda text: None)
    names = parse_nodes(nodes)
    configs = {name: node_config(name, params_file) for name in names}
    output = Path(output)
    if output.exists():
        raise ReplayError(f'{output} exists already: give a new output directory')
    store = bags.typestore()
    reader = bags.open_bag(bag)
    result = ReplayResult(output=output, nodes=names)
    started = time.perf_counter()
    try:
        connections = list(reader.connections)
        bag_has_posts = any(c.topic == POSTS for c in connections)
        writer = bags.McapBagWriter(output, store)
        try:
            session = _Session(store, writer, result, log)
            # Built in pipeline order, so an input reaches odometry before the EKF sees it.
            if 'odometry' in configs:
                _OdometryReplay(configs['odometry'], session)
            if 'detector' in configs:
                _DetectorReplay(configs['detector'], session)
            if 'ekf' in configs:
                _EkfReplay(configs['ekf'], session, bag_has_posts)
            for connection, timestamp, raw in reader.messages(connections=connections):
                session.feed(connection, int(timestamp), bytes(raw))
        finally:
            writer.close()
    finally:
        reader.close()
    result.seconds = time.perf_counter() - started
    return result
