"""Hostile input over real DDS against the running nodes .

Each case gives a node a message it must refuse (or, for /posts that changes, a legitimate
surprise) between valid ones, and checks that the node
  - logs one clear one-line warning, and a bounded number for a flood of 50 such messages
    (at most one a second plus one: rclpy's throttle, counted as it reaches /rosout),
  - drops the message: nothing is published for it (outputs come in input order: one
    reliable publisher, one executor) and its state is what it was before,
  - keeps running: the next valid message gives exactly what a core object fed only the
    valid messages gives,
  - publishes only finite numbers, in every field of every message it sent.

Every message is published only after the node's subscription is matched, and the next is
sent only once the node's callback has run (its callback is wrapped to count deliveries), so
no DDS queue depth or discovery race decides the outcome. A node is started per case: that
costs tens of milliseconds and keeps rclpy's throttle state, which lives in the node's
logger, from one case out of the next case's count.
"""
from __future__ import annotations

import array
import math
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped, Twist
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from robmovil_msgs.msg import Landmark, LandmarkArray, MultiEncoderTicks
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float64, Int32
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from modelo_omnidireccional.core.control import FollowerConfig, WaypointFollower
from modelo_omnidireccional.core.ekf import EkfConfig
from modelo_omnidireccional.core.geometry import compose, wrap_angle
from modelo_omnidireccional.core.kinematics import WHEEL_NAMES, inverse_kinematics
from modelo_omnidireccional.core.ekf.timeline import EkfLocalizer
from modelo_omnidireccional.sim.world import default_world_path
from modelo_omnidireccional.core.odometry import WheelOdometry
from modelo_omnidireccional.core.trajectory import square_waypoints
from modelo_omnidireccional.nodelogic.ekf import load_map_file
from modelo_omnidireccional.nodes.ekf_node import EkfNode
from modelo_omnidireccional.nodes.laser_detector_node import LaserDetectorNode
from modelo_omnidireccional.nodes.omni_odometry_node import OmniOdometryNode
from modelo_omnidireccional.nodes.trajectory_follower_node import TrajectoryFollowerNode
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import (covariance_3x3, pose2d_of, pose_msg,
                                                    seconds_to_stamp, transform_stamped)

pytestmark = pytest.mark.ros

# Probes keep everything they receive or send: a shallow queue would make a count depend on
# how fast the executor happened to be.
DEEP = QoSProfile(depth=1000)
DEEP_LATCHED = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
FLOOD = 50                       # bad messages in a flood
WARNINGS_PER_SECOND = 1.0        # "throttled": at most this many a second, plus the first


# --- what every case checks ---------------------------------------------------------------------

def non_finite_fields(msg, path: str = '') -> list[str]:
    """Paths of every float in msg (nested messages, sequences, fixed arrays) that is NaN or
    inf, and of every string that reads as such a number (diagnostic values are strings)."""
    bad = []

    def check(value, where):
        if hasattr(value, 'get_fields_and_field_types'):
            bad.extend(non_finite_fields(value, where))
        elif isinstance(value, float):
            if not math.isfinite(value):
                bad.append(where)
        elif isinstance(value, str):
            try:
                number = float(value)
            except ValueError:
                return
            if not math.isfinite(number):
                bad.append(f'{where}={value!r}')
        elif isinstance(value, (np.ndarray, array.array)):
            values = np.asarray(value)
            if values.dtype.kind == 'f' and not np.all(np.isfinite(values)):
                bad.append(where)
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                check(item, f'{where}[{i}]')

    for name in msg.get_fields_and_field_types():
        check(getattr(msg, name), f'{path}.{name}')
    return bad


def test_the_finiteness_check_finds_a_nan_anywhere():
    # The check every case relies on must itself be able to fail.
    odom = Odometry()
    assert non_finite_fields(odom) == []
    odom.pose.covariance[7] = math.nan
    assert non_finite_fields(odom) == ['.pose.covariance']
    markers = MarkerArray(markers=[Marker() for _ in range(2)])
    markers.markers[1].pose.position.y = -math.inf
    assert non_finite_fields(markers) == ['.markers[1].pose.position.y']
    landmarks = LandmarkArray(landmarks=[Landmark(range=1.0, bearing=math.nan)])
    assert non_finite_fields(landmarks) == ['.landmarks[0].bearing']
    diagnostics = DiagnosticArray(status=[DiagnosticStatus(values=[KeyValue(key='x',
                                                                            value='nan')])])
    assert non_finite_fields(diagnostics) == [".status[0].values[0].value='nan'"]


class Outputs:
    """Records every message a node publishes on the given topics."""

    def __init__(self, probe_node, topics):
        self.received = {topic: [] for _, topic, _ in topics}
        for msg_type, topic, profile in topics:
            probe_node.create_subscription(msg_type, topic, self.received[topic].append, profile)

    def __getitem__(self, topic):
        return self.received[topic]

    def assert_finite(self):
        assert any(self.received.values()), 'nothing was published: the check would be empty'
        for topic, messages in self.received.items():
            for k, msg in enumerate(messages):
                bad = non_finite_fields(msg)
                assert not bad, f'{topic} message {k} has non-finite {bad}'


class NodeLog:
    """The node's log as it reaches /rosout (after rclpy's throttle), in order.

    sync() logs a marker through the node's own logger and waits for it: /rosout is one
    reliable writer per node, so every line logged before the marker has arrived by then."""

    def __init__(self, ros, probe_node, node):
        self.ros, self.node = ros, node
        self.name = node.get_logger().name
        self.records: list[Log] = []
        self._markers = 0
        # /rosout is transient-local: lines logged before the match still arrive.
        probe_node.create_subscription(Log, '/rosout', self._on_log, DEEP_LATCHED)

    def _on_log(self, msg: Log) -> None:
        if msg.name == self.name:
            self.records.append(msg)

    def sync(self) -> None:
        self._markers += 1
        text = f'hostile-input test marker {self._markers}'
        self.node.get_logger().info(text)
        assert self.ros.spin_until(lambda: any(m.msg == text for m in self.records)), \
            'the node log never reached /rosout'

    def mark(self) -> int:
        self.sync()
        return len(self.records)

    def warnings_since(self, mark: int) -> list[str]:
        self.sync()
        return [m.msg for m in self.records[mark:] if m.level == Log.WARN]

    def errors_since(self, mark: int) -> list[str]:
        return [m.msg for m in self.records[mark:] if m.level > Log.WARN]


def count_deliveries(node, topic: str) -> list[int]:
    """[n]: how many messages the node's callbacks on `topic` have run for so far."""
    counter = [0]
    subscriptions = [s for s in node.subscriptions if s.topic_name == topic]
    assert subscriptions, f'the node has no subscription on {topic}'
    for sub in subscriptions:
        def counted(msg, inner=sub.callback):
            counter[0] += 1
            return inner(msg)
        sub.callback = counted
    return counter


class Sender:
    """Publishes to one of the node's inputs, one message at a time, each only once the node's
    callback has run for the previous one."""

    def __init__(self, ros, probe_node, node, msg_type, topic, profile):
        self.ros = ros
        self.pub = probe_node.create_publisher(msg_type, topic, profile)
        self.delivered = count_deliveries(node, topic)
        self.subscriptions = [s for s in node.subscriptions if s.topic_name == topic]

    def matched(self) -> bool:
        return self.pub.get_subscription_count() > 0 and \
            all(s.get_publisher_count() > 0 for s in self.subscriptions)

    def send(self, msg) -> None:
        count = self.delivered[0]
        self.pub.publish(msg)
        assert self.ros.spin_until(lambda: self.delivered[0] > count), \
            f'{self.pub.topic_name}: the node never received the message'


def assert_one_clear_warning(warnings: list[str], *phrases: str) -> None:
    assert len(warnings) == 1, warnings
    assert '\n' not in warnings[0] and all(p in warnings[0] for p in phrases), warnings[0]


def assert_throttled(warnings: list[str], elapsed: float, *phrases: str) -> None:
    assert 1 <= len(warnings) <= 1 + WARNINGS_PER_SECOND * elapsed, (len(warnings), elapsed)
    assert all(all(p in w for p in phrases) for w in warnings), warnings


def send_bad(log: NodeLog, sender: Sender, messages: list):
    """Send the bad messages; (warnings they caused, wall seconds it took)."""
    mark = log.mark()
    started = time.monotonic()
    for msg in messages:
        sender.send(msg)
    elapsed = time.monotonic() - started
    warnings = log.warnings_since(mark)
    assert log.errors_since(mark) == []
    return warnings, elapsed


def check_warnings(warnings, elapsed, repeat, *phrases):
    if repeat == 1:
        assert_one_clear_warning(warnings, *phrases)
    else:
        assert_throttled(warnings, elapsed, *phrases)


def wait_matched(ros, log, *endpoints):
    assert ros.spin_until(lambda: all(e() for e in endpoints))
    log.sync()   # the node's /rosout reaches the probe before anything is published


# --- omni_odometry_node -------------------------------------------------------------------------

class OdometryProbe:
    def __init__(self, ros, node):
        n = self.node = ros.add(rclpy.create_node('hostile_probe', context=ros.context))
        self.encoders = Sender(ros, n, node, MultiEncoderTicks, '/robot/encoders', DEEP)
        self.cmd_vel = Sender(ros, n, node, Twist, '/robot/cmd_vel', DEEP)
        self.outputs = Outputs(n, [(Float64, f'/robot/{w}_wheel/cmd_vel', DEEP)
                                   for w in WHEEL_NAMES]
                               + [(Odometry, '/robot/odometry', DEEP), (TFMessage, '/tf', DEEP)])
        self.log = NodeLog(ros, n, node)
        self.wheel_pubs = node.wheel_pubs
        wait_matched(ros, self.log, self.encoders.matched, self.cmd_vel.matched,
                     lambda: node.odom_pub.get_subscription_count() > 0,
                     lambda: node.tf_pub.get_subscription_count() > 0,
                     lambda: all(p.get_subscription_count() > 0 for p in node.wheel_pubs))

    @property
    def odometry(self):
        return self.outputs['/robot/odometry']

    def wheels(self):
        lists = [self.outputs[f'/robot/{w}_wheel/cmd_vel'] for w in WHEEL_NAMES]
        return np.array([l[-1].data for l in lists]) if all(lists) else None


def start_odometry(ros):
    # On wall time: a long cmd_timeout, so a slow machine's pauses between the test's
    # messages never add the timeout's own warning to the one each bad input must give
    # (the timeout has its tests in test_omni_odometry_node.py).
    node = ros.add(OmniOdometryNode(context=ros.context, parameter_overrides=[
        Parameter('cmd_timeout', value=3600.0)]))
    return node, OdometryProbe(ros, node)


def encoders(ticks, stamp):
    msg = MultiEncoderTicks()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id = 'base_link'
    msg.ticks = [int(t) for t in ticks]
    return msg


def int32(values):
    return ((np.asarray(values, dtype=np.int64) + 2**31) % 2**32) - 2**31


START_TICKS = np.array([2**31 - 5, -40, 1000, 7])    # wheel 0 about to wrap: a hard start
STEP = np.array([21, 19, 23, 18])                    # [ticks per 50 ms] ~2.5 rad/s
DT = 0.05

# case: (k -> the k-th bad reading from the reference (ticks, stamp), phrases of the warning)
BAD_ENCODERS = {
    '0 ticks': (lambda ref, t, k: ([], t + DT), ('encoders refused', '0 ticks')),
    '3 ticks': (lambda ref, t, k: ([1, 2, 3], t + DT), ('encoders refused', '3 ticks')),
    '5 ticks': (lambda ref, t, k: (list(ref + STEP) + [9], t + DT),
                ('encoders refused', '5 ticks')),
    # A 2^31 jump of one counter (its int32 reading flips sign); in a flood the glitches
    # alternate 2^31 and 2^30 so that none continues from the previous one (two equal jumps in
    # a row are a real counter jump, which odometry re-bases to by design).
    'jump of 2^31 ticks': (lambda ref, t, k: (int32(ref + [2**31 if k % 2 == 0 else 2**30,
                                                           0, 0, 0]), t + 0.001 * (k + 1)),
                           ('encoders refused', 'implausible', 'wheel speed')),
    'repeated stamp': (lambda ref, t, k: (ref + STEP, t), ('encoders refused', 'not after')),
    'backwards stamp': (lambda ref, t, k: (ref + STEP, t - 0.5 - 0.01 * k),
                        ('encoders refused', 'not after')),
}


@pytest.mark.parametrize('repeat', [1, FLOOD], ids=['once', 'flood'])
@pytest.mark.parametrize('case', list(BAD_ENCODERS))
def test_bad_encoder_reading_is_refused_and_odometry_carries_on(ros, case, repeat):
    node, probe = start_odometry(ros)
    reference = WheelOdometry(node.odometry.config)
    ticks, stamp = START_TICKS.copy(), 10.0
    for _ in range(3):
        reference.update(int32(ticks), stamp)
        probe.encoders.send(encoders(int32(ticks), stamp))
        ticks, stamp = ticks + STEP, round(stamp + DT, 9)
    ticks, stamp = ticks - STEP, round(stamp - DT, 9)   # the last reading sent: the reference
    assert ros.spin_until(lambda: len(probe.odometry) == 2)
    before = reference.pose

    make, phrases = BAD_ENCODERS[case]
    bad = [encoders(*make(int32(ticks), stamp, k)) for k in range(repeat)]
    warnings, elapsed = send_bad(probe.log, probe.encoders, bad)
    check_warnings(warnings, elapsed, repeat, *phrases)
    # Nothing retracted: the pose published last still is the node's pose.
    np.testing.assert_array_equal(node.odometry.pose, before)

    ticks, stamp = ticks + STEP, round(stamp + DT, 9)
    expected = reference.update(int32(ticks), stamp)
    assert expected.accepted and not expected.rebased
    probe.encoders.send(encoders(int32(ticks), stamp))
    assert ros.spin_until(lambda: len(probe.odometry) >= 3)
    # In input order: the bad readings published nothing, the valid one integrates from the
    # last valid reading, as the core fed only valid readings does.
    assert len(probe.odometry) == 3
    latest = probe.odometry[-1]
    assert latest.header.stamp == seconds_to_stamp(stamp)
    np.testing.assert_allclose(pose2d_of(latest.pose.pose), expected.pose, atol=1e-12)
    np.testing.assert_allclose(covariance_3x3(latest.pose.covariance), expected.covariance,
                               atol=1e-15)
    assert np.linalg.norm(expected.pose[:2] - before[:2]) > 1e-3    # it did move
    probe.outputs.assert_finite()


def twist(vx, vy, wz):
    msg = Twist()
    msg.linear.x, msg.linear.y, msg.angular.z = float(vx), float(vy), float(wz)
    return msg


BAD_TWISTS = {
    **{f'{value} in {axis}': tuple(value if i == k else 0.1 for i in range(3))
       for value in (math.nan, math.inf, -math.inf)
       for k, axis in enumerate(('linear.x', 'linear.y', 'angular.z'))},
    # Finite, but its wheel speeds overflow to inf (and inf * 0 scaling to NaN).
    '1e308 in linear.x': (1e308, 0.0, 0.0),
}


@pytest.mark.parametrize('repeat', [1, FLOOD], ids=['once', 'flood'])
@pytest.mark.parametrize('case', list(BAD_TWISTS))
def test_bad_twist_is_refused_the_wheels_stop_and_the_next_twist_drives(ros, case, repeat):
    node, probe = start_odometry(ros)
    geometry = node.odometry.config.geometry
    first, second = (0.2, -0.1, 0.3), (-0.1, 0.15, -0.2)
    probe.cmd_vel.send(twist(*first))
    assert ros.spin_until(lambda: (w := probe.wheels()) is not None
                          and np.allclose(w, inverse_kinematics(geometry, first), atol=1e-12))

    warnings, elapsed = send_bad(probe.log, probe.cmd_vel, [twist(*BAD_TWISTS[case])] * repeat)
    check_warnings(warnings, elapsed, repeat, 'cmd_vel refused')
    # Refusing a command stops the robot (the node's rule for unusable commands).
    assert ros.spin_until(lambda: np.all(probe.wheels() == 0.0))

    probe.cmd_vel.send(twist(*second))
    assert ros.spin_until(lambda: np.allclose(probe.wheels(), inverse_kinematics(geometry, second),
                                              atol=1e-12))
    probe.outputs.assert_finite()


# --- laser_detector_node ------------------------------------------------------------------------

FOV = math.radians(240.0)
N_BEAMS = 683
ANGLE_MIN = -FOV / 2.0
INCREMENT = FOV / (N_BEAMS - 1)
SCENE_LASER = (0.2736, 0.0, 0.0)   # the node's default laser pose in base_link
POST_RADIUS = 0.05
POST = (2.0, 0.5)                  # in base_link [m]


def cast_post():
    """Exact ranges of one post seen from the default laser pose; inf where a beam misses."""
    lx, ly, lyaw = SCENE_LASER
    angle = lyaw + ANGLE_MIN + INCREMENT * np.arange(N_BEAMS)
    ux, uy = np.cos(angle), np.sin(angle)
    ox, oy = POST[0] - lx, POST[1] - ly
    along = ux * ox + uy * oy
    disc = along ** 2 - (ox ** 2 + oy ** 2 - POST_RADIUS ** 2)
    t = along - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def scan(stamp, ranges=None, angle_min=ANGLE_MIN, increment=INCREMENT, n_angles=N_BEAMS):
    msg = LaserScan()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id = 'front_laser'
    msg.angle_min = angle_min
    msg.angle_increment = increment
    msg.angle_max = angle_min + increment * (n_angles - 1)
    msg.range_min, msg.range_max = 0.02, 5.6
    msg.ranges = [float(r) for r in (cast_post() if ranges is None else ranges)]
    return msg


# case: (fields of the bad scan, phrases of the warning, an empty LandmarkArray is published)
BAD_SCANS = {
    'ranges length contradicts the angles': (dict(ranges=np.full(N_BEAMS - 10, 2.0)),
                                             ('scan refused', 'ranges has 673'), False),
    'zero increment': (dict(increment=0.0), ('scan refused', 'angle_increment'), False),
    'negative increment': (dict(increment=-INCREMENT), ('scan refused', 'angle_increment'),
                           False),
    'NaN angle_min': (dict(angle_min=math.nan), ('scan refused', 'angle_min'), False),
    # Every beam unusable: the scan is processed (an empty LandmarkArray says so downstream)
    # but the warning says why nothing can be seen.
    'all NaN': (dict(ranges=np.full(N_BEAMS, math.nan)), ('no valid beam', '683'), True),
    'all inf': (dict(ranges=np.full(N_BEAMS, math.inf)), ('no valid beam', '683'), True),
}


@pytest.mark.parametrize('repeat', [1, FLOOD], ids=['once', 'flood'])
@pytest.mark.parametrize('case', list(BAD_SCANS))
def test_bad_scan_is_refused_and_the_next_scan_gives_the_post(ros, case, repeat):
    node = ros.add(LaserDetectorNode(context=ros.context))
    n = ros.add(rclpy.create_node('hostile_probe', context=ros.context))
    scans = Sender(ros, n, node, LaserScan, '/robot/front_laser/scan', DEEP)
    outputs = Outputs(n, [(LandmarkArray, '/landmarks', DEEP),
                          (MarkerArray, '/landmarks/markers', DEEP)])
    log = NodeLog(ros, n, node)
    wait_matched(ros, log, scans.matched,
                 lambda: node.landmarks_pub.get_subscription_count() > 0,
                 lambda: node.markers_pub.get_subscription_count() > 0)
    landmarks, markers = outputs['/landmarks'], outputs['/landmarks/markers']

    scans.send(scan(1.0))
    assert ros.spin_until(lambda: len(landmarks) == 1 and len(markers) == 1)
    assert len(landmarks[0].landmarks) == 1

    fields, phrases, processed = BAD_SCANS[case]
    bad = [scan(2.0 + 0.01 * k, **fields) for k in range(repeat)]
    warnings, elapsed = send_bad(log, scans, bad)
    check_warnings(warnings, elapsed, repeat, *phrases)

    scans.send(scan(3.0))
    expected = 1 + (repeat if processed else 0) + 1
    assert ros.spin_until(lambda: len(landmarks) >= expected and len(markers) >= expected)
    assert len(landmarks) == len(markers) == expected
    for msg in landmarks[1:-1]:          # the unusable scans, when processed: nothing seen
        assert msg.landmarks == [] and msg.header.stamp.sec == 2
    assert node.scans_refused == (0 if processed else repeat)
    good = landmarks[-1]
    assert good.header.stamp == seconds_to_stamp(3.0) and len(good.landmarks) == 1
    assert good.landmarks[0].range == pytest.approx(math.hypot(*POST), abs=1e-6)
    assert good.landmarks[0].bearing == pytest.approx(math.atan2(POST[1], POST[0]), abs=1e-6)
    outputs.assert_finite()


# --- ekf_node -----------------------------------------------------------------------------------

MAP_ODOM = np.array([-2.0, 2.0, math.pi / 2])      # the course scene's start
POSTS = load_map_file(str(default_world_path()))   # the default world's 16 posts
ODOM_TWIST = np.array([0.3, 0.1, 0.2])             # [m/s, m/s, rad/s] in base_link


def nearest_detections(pose_map, posts=POSTS, count=4):
    """Exact (range, bearing) in base_link of the `count` nearest posts, as float32 on the wire."""
    d = posts - pose_map[:2]
    ranges = np.hypot(d[:, 0], d[:, 1])
    order = np.argsort(ranges)[:count]
    bearings = wrap_angle(np.arctan2(d[order, 1], d[order, 0]) - pose_map[2])
    return np.column_stack([ranges[order], bearings]).astype(np.float32).astype(float)


def odometry_msg(stamp, pose, twist_=ODOM_TWIST):
    msg = Odometry()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
    msg.pose.pose = pose_msg(pose)
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(twist_[0]), float(twist_[1])
    msg.twist.twist.angular.z = float(twist_[2])
    return msg


def landmarks_msg(stamp, detections):
    msg = LandmarkArray()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id = 'base_link'
    msg.landmarks = [Landmark(range=float(r), bearing=float(b)) for r, b in detections]
    return msg


def posts_msg(posts):
    msg = PoseArray()
    msg.header.frame_id = 'map'
    msg.poses = [pose_msg((x, y, 0.0)) for x, y in posts]
    return msg


class EkfRun:
    """An ekf_node started on the default map at the scene's start, its probe, and the core
    localizer fed the same valid inputs (the reference)."""

    def __init__(self, ros):
        self.ros = ros
        node = self.node = ros.add(EkfNode(context=ros.context,
                                           parameter_overrides=[Parameter('diagnostics_rate',
                                                                          value=50.0)]))
        n = ros.add(rclpy.create_node('hostile_probe', context=ros.context))
        self.odom = Sender(ros, n, node, Odometry, '/robot/odometry', DEEP)
        self.landmarks = Sender(ros, n, node, LandmarkArray, '/landmarks', DEEP)
        self.posts = Sender(ros, n, node, PoseArray, '/posts', DEEP_LATCHED)
        self.tf_static = n.create_publisher(TFMessage, '/tf_static', qos.TF_STATIC)
        self.outputs = Outputs(n, [(Odometry, '/robot/odometry_ekf', DEEP),
                                   (TFMessage, '/tf', DEEP),
                                   (DiagnosticArray, '/ekf/diagnostics', DEEP)])
        self.log = NodeLog(ros, n, node)
        wait_matched(ros, self.log, self.odom.matched, self.landmarks.matched,
                     self.posts.matched, lambda: self.tf_static.get_subscription_count() > 0,
                     lambda: node.odom_pub.get_subscription_count() > 0,
                     lambda: node.tf_pub.get_subscription_count() > 0,
                     lambda: node.diagnostics_pub.get_subscription_count() > 0)
        self.posts.send(posts_msg(POSTS))
        self.tf_static.publish(TFMessage(transforms=[
            transform_stamped('map', 'odom', MAP_ODOM, seconds_to_stamp(0.0))]))
        assert ros.spin_until(lambda: node.tf.lookup('map', 'odom') is not None)

        self.stamp, self.odom_pose = 50.0, np.zeros(3)
        self.reference = None
        self.step_odometry()
        self.reference = EkfLocalizer(EkfConfig(), compose(MAP_ODOM, self.wire(self.odom_pose)),
                                      posts=POSTS)
        self.reference.on_odometry(self.stamp, self.wire(self.odom_pose), ODOM_TWIST)
        self.step_odometry()
        self.scan()

    @property
    def estimates(self):
        return self.outputs['/robot/odometry_ekf']

    @staticmethod
    def wire(pose):
        return pose2d_of(pose_msg(pose))   # the pose as the node reads it (quaternion round trip)

    def step_odometry(self):
        if self.reference is not None:
            self.odom_pose = compose(self.odom_pose, ODOM_TWIST * 0.05)
            self.stamp = round(self.stamp + 0.05, 9)
            self.reference.on_odometry(self.stamp, self.wire(self.odom_pose), ODOM_TWIST)
        self.odom.send(odometry_msg(self.stamp, self.odom_pose))
        # Its estimate has a stamp no earlier output had; outputs come in order, so once it is
        # here every output of earlier inputs is too.
        stamp = seconds_to_stamp(self.stamp)
        assert self.ros.spin_until(lambda: self.estimates
                                   and self.estimates[-1].header.stamp == stamp)

    def scan(self, posts=POSTS):
        """Valid landmarks at the latest odometry stamp, seen from the reference's pose, then
        the next odometry, which publishes their correction (the estimate at the scan's own
        stamp went out before it: one estimate per stamp)."""
        detections = nearest_detections(self.reference.pose, posts)
        self.reference.on_landmarks(self.stamp, detections)
        taken = self.node.processor.scans_received
        self.landmarks.send(landmarks_msg(self.stamp, detections))
        assert self.ros.spin_until(lambda: self.node.processor.scans_received > taken)
        self.step_odometry()

    def assert_matches_reference(self):
        latest = self.estimates[-1]
        assert latest.header.stamp == seconds_to_stamp(self.reference.stamp)
        np.testing.assert_allclose(pose2d_of(latest.pose.pose), self.reference.pose, atol=1e-9)
        np.testing.assert_allclose(covariance_3x3(latest.pose.covariance),
                                   self.reference.covariance, atol=1e-12)


BAD_LANDMARKS = {
    'NaN range': [[math.nan, 0.3]],
    'NaN bearing': [[2.0, math.nan]],
    'inf range': [[math.inf, 0.3]],
    'all of a scan NaN': [[math.nan, 0.1], [1.0, math.nan], [math.nan, math.nan]],
}


@pytest.mark.parametrize('repeat', [1, FLOOD], ids=['once', 'flood'])
@pytest.mark.parametrize('case', list(BAD_LANDMARKS))
def test_nan_landmarks_are_refused_and_the_ekf_keeps_its_estimate(ros, case, repeat):
    run = EkfRun(ros)
    run.assert_matches_reference()
    before = run.estimates[-1]
    count = len(run.estimates)
    counters = run.node.counters()

    # At the latest odometry stamp: no prediction between, so the state must not move at all.
    bad = [landmarks_msg(run.stamp, BAD_LANDMARKS[case])] * repeat
    warnings, elapsed = send_bad(run.log, run.landmarks, bad)
    check_warnings(warnings, elapsed, repeat, 'landmarks refused')
    assert run.node.counters()['invalid'] - counters['invalid'] == \
        repeat * len(BAD_LANDMARKS[case])
    assert run.node.counters()['accepted'] == counters['accepted']

    run.step_odometry()
    # Whatever it re-published meanwhile is the estimate it had, at the stamp it had.
    for msg in run.estimates[count:-1]:
        assert msg.header.stamp == before.header.stamp
        assert pose2d_of(msg.pose.pose).tolist() == pose2d_of(before.pose.pose).tolist()
        assert list(msg.pose.covariance) == list(before.pose.covariance)
    run.scan()
    run.assert_matches_reference()
    assert run.node.counters()['accepted'] == counters['accepted'] + 4
    run.outputs.assert_finite()


BAD_POSTS = {
    'empty': ([], ('/posts refused', 'empty', 'keeping the previous map (16 posts)')),
    'NaN position': ([[1.0, 2.0], [math.nan, 0.5]],
                     ('/posts refused', 'keeping the previous map (16 posts)')),
}


@pytest.mark.parametrize('repeat', [1, FLOOD], ids=['once', 'flood'])
@pytest.mark.parametrize('case', list(BAD_POSTS))
def test_bad_posts_are_refused_and_the_previous_map_is_kept(ros, case, repeat):
    run = EkfRun(ros)
    pose, covariance = run.node.localizer.pose, run.node.localizer.covariance
    posts, phrases = BAD_POSTS[case]
    warnings, elapsed = send_bad(run.log, run.posts, [posts_msg(posts)] * repeat)
    check_warnings(warnings, elapsed, repeat, *phrases)
    assert run.node.posts_refused == repeat
    np.testing.assert_array_equal(run.node.posts, POSTS)
    np.testing.assert_array_equal(run.node.localizer.filter.posts, POSTS)
    np.testing.assert_array_equal(run.node.localizer.pose, pose)
    np.testing.assert_array_equal(run.node.localizer.covariance, covariance)

    run.step_odometry()
    run.scan()                      # seen against the old map: all four accepted
    run.assert_matches_reference()
    run.outputs.assert_finite()


def test_posts_that_change_replace_the_map_without_moving_the_estimate(ros):
    run = EkfRun(ros)
    moved = POSTS[::2] + np.array([0.7, -0.4])      # another layout: 8 posts, shifted
    for layout in (moved, POSTS, moved):            # and back, and again
        pose, covariance = run.node.localizer.pose, run.node.localizer.covariance
        count = len(run.estimates)
        mark = run.log.mark()
        run.posts.send(posts_msg(layout))
        assert run.log.warnings_since(mark) == []    # a new map is news, not an error
        infos = [m.msg for m in run.log.records[mark:] if m.level == Log.INFO
                 and m.msg.startswith('map: ')]
        assert len(infos) == 1 and f'{len(layout)} posts from /posts, replacing' in infos[0]
        np.testing.assert_array_equal(run.node.localizer.filter.posts, layout)
        np.testing.assert_array_equal(run.node.localizer.pose, pose)    # not retracted
        np.testing.assert_array_equal(run.node.localizer.covariance, covariance)
        assert len(run.estimates) == count           # the map alone publishes nothing
        run.reference.set_map(layout)
        accepted = run.node.counters()['accepted']
        run.step_odometry()
        run.scan(posts=layout)                       # seen from the new layout: accepted
        run.assert_matches_reference()
        assert run.node.counters()['accepted'] == accepted + 4
    run.outputs.assert_finite()


# --- trajectory_follower_node (its only input is TF) ----------------------------------------

def tf_msg(x, y, q=None, child='base_link_ekf', stamp=0.0):
    msg = TFMessage(transforms=[transform_stamped('map', child, (x, y, 0.0),
                                                  seconds_to_stamp(stamp))])
    if q is not None:
        rotation = msg.transforms[0].transform.rotation
        rotation.x, rotation.y, rotation.z, rotation.w = q
    return msg


BAD_TRANSFORMS = {
    'NaN x': dict(x=math.nan, y=0.0),
    'inf y': dict(x=1.5, y=math.inf),
    'NaN rotation': dict(x=1.5, y=0.0, q=(0.0, 0.0, math.nan, 1.0)),
    'empty child frame': dict(x=1.5, y=0.0, child=''),
}


@pytest.mark.parametrize('repeat', [1, FLOOD], ids=['once', 'flood'])
@pytest.mark.parametrize('case', list(BAD_TRANSFORMS))
def test_bad_transform_is_ignored_and_the_follower_drives_on_the_last_good_pose(ros, case,
                                                                               repeat):
    node = ros.add(TrajectoryFollowerNode(context=ros.context, parameter_overrides=[
        Parameter('use_sim_time', value=True), Parameter('pose_source', value='ekf')]))
    n = ros.add(rclpy.create_node('hostile_probe', context=ros.context))
    tf = Sender(ros, n, node, TFMessage, '/tf', DEEP)
    clock = n.create_publisher(Clock, '/clock', DEEP)
    outputs = Outputs(n, [(Twist, '/robot/cmd_vel', DEEP),
                          (PoseArray, '/trajectory_waypoints', DEEP_LATCHED),
                          (PoseStamped, '/trajectory/goal', DEEP_LATCHED),
                          (Int32, '/trajectory/waypoints_reached', DEEP_LATCHED)])
    log = NodeLog(ros, n, node)
    wait_matched(ros, log, tf.matched, lambda: clock.get_subscription_count() > 0,
                 lambda: node.cmd_pub.get_subscription_count() > 0)
    commands = outputs['/robot/cmd_vel']

    def tick(t):
        """Advance /clock to t: one control step; its command."""
        count = len(commands)
        clock.publish(Clock(clock=seconds_to_stamp(t)))
        assert ros.spin_until(lambda: len(commands) > count)
        msg = commands[-1]
        return np.array([msg.linear.x, msg.linear.y, msg.angular.z])

    first, second = np.array([1.5, 0.0, 0.0]), np.array([1.6, 0.3, 0.0])
    reference = WaypointFollower(square_waypoints(), FollowerConfig())
    reference.start(first)
    tf.send(tf_msg(*first[:2], stamp=10.0))
    np.testing.assert_allclose(tick(10.05), reference.compute(first, 10.05, 0.05).twist,
                               atol=1e-9)

    fields = BAD_TRANSFORMS[case]
    warnings, elapsed = send_bad(log, tf, [tf_msg(stamp=10.06, **fields)] * repeat)
    check_warnings(warnings, elapsed, repeat, 'ignoring a transform')
    found = node.tf.lookup('map', 'base_link_ekf')      # the last good pose still stands
    assert found.stamp == pytest.approx(10.0) and np.allclose(found.pose, first, atol=1e-12)
    np.testing.assert_allclose(tick(10.1), reference.compute(first, 10.1, 0.1).twist, atol=1e-9)

    tf.send(tf_msg(*second[:2], stamp=10.12))
    command = tick(10.15)
    np.testing.assert_allclose(command, reference.compute(second, 10.15, 0.03).twist, atol=1e-9)
    assert np.linalg.norm(command) > 0.01          # it drives, it did not just stop
    outputs.assert_finite()
