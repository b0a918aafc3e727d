"""ekf_node over real DDS: odometry and landmarks synthesized from a known true path and the posts.

The true path starts at the course scene's map -> odom and moves with a constant twist; the
odometry reports a scaled (biased) twist, integrated the same way, and each scan gives exact
range/bearing to the nearest posts from the true pose. An in-process Localization fed the
same values is the reference the node must reproduce.
"""
import math
import os

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from robmovil_msgs.msg import Landmark, LandmarkArray
from tf2_msgs.msg import TFMessage

from modelo_omnidireccional.core.ekf import EkfConfig
from modelo_omnidireccional.core.geometry import compose, inverse, wrap_angle
from modelo_omnidireccional.core.ekf.models import invariant_pose_covariance
from modelo_omnidireccional.core.ekf.localization import Localization
from modelo_omnidireccional.sim.world import default_world_path
from modelo_omnidireccional.nodelogic.ekf import PARAMS, load_map_file
from modelo_omnidireccional.nodes.ekf_node import EkfNode
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import (covariance_3x3, pose2d_of, pose2d_of_transform,
                                                    pose_msg, seconds_to_stamp, stamp_to_seconds,
                                                    transform_stamped)
from modelo_omnidireccional.ros.params import ParameterError

pytestmark = pytest.mark.ros

MAP_ODOM = np.array([-2.0, 2.0, math.pi / 2])   # the course scene's start
POSTS = load_map_file(str(default_world_path()))  # the 16 posts of the default world
DT = 0.05                                        # [s] odometry period
T0 = 100.0                                       # [s] first stamp
TRUE_TWIST = np.array([0.4, 0.15, 0.25])         # base_link [m/s, m/s, rad/s]
ODOM_SCALE = np.array([0.8, 0.8, 1.2])           # odometry / truth: a biased odometry


def detections_from(pose_map, posts=POSTS, count=4, max_range=5.0):
    """Exact (range, bearing) in base_link of the `count` nearest posts, float32 as on the wire."""
    d = posts - pose_map[:2]
    ranges = np.hypot(d[:, 0], d[:, 1])
    order = [i for i in np.argsort(ranges) if ranges[i] < max_range][:count]
    bearings = wrap_angle(np.arctan2(d[order, 1], d[order, 0]) - pose_map[2])
    return np.array(np.column_stack([ranges[order], bearings]), dtype=np.float32).astype(float)


class Path:
    """Truth and biased odometry (both in odom) at odometry stamps, and scans in between."""

    def __init__(self, twist=TRUE_TWIST, scale=ODOM_SCALE):
        self.true_twist = np.asarray(twist, float)
        self.odom_twist = self.true_twist * scale
        self.truth = np.zeros(3)
        self.odom = np.zeros(3)
        self.stamp = T0

    def step(self):
        self.truth = compose(self.truth, self.true_twist * DT)
        self.odom = compose(self.odom, self.odom_twist * DT)
        self.stamp = round(self.stamp + DT, 9)

    def scan(self, map_odom=MAP_ODOM, posts=POSTS, between=False):
        """A scan at the current stamp (where the simulator and the scene stamp theirs: on an
        encoder reading), or with between half a period after it, from the true pose then."""
        ahead = DT / 2 if between else 0.0
        stamp = round(self.stamp + ahead, 9)
        truth = compose(map_odom, compose(self.truth, self.true_twist * ahead))
        return stamp, detections_from(truth, posts)


def odom_msg(stamp, pose, twist=(0.0, 0.0, 0.0), frame='odom'):
    msg = Odometry()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id = frame
    msg.child_frame_id = 'base_link'
    msg.pose.pose = pose_msg(pose)
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(twist[0]), float(twist[1])
    msg.twist.twist.angular.z = float(twist[2])
    return msg


def wire_pose(pose):
    """The pose as the node reads it back from the message (quaternion round trip)."""
    return pose2d_of(pose_msg(pose))


class Probe:
    """The other side of the node: publishes its inputs, records its outputs."""

    def __init__(self, ros):
        self.ros = ros
        self.node = ros.add(rclpy.create_node('probe', context=ros.context))
        n = self.node
        self.odom_pub = n.create_publisher(Odometry, '/robot/odometry', qos.DEFAULT)
        self.landmarks_pub = n.create_publisher(LandmarkArray, '/landmarks', qos.DEFAULT)
        self.posts_pub = n.create_publisher(PoseArray, '/posts', qos.LATCHED)
        self.tf_static_pub = n.create_publisher(TFMessage, '/tf_static', qos.TF_STATIC)
        self.ekf = []
        self.pose = []
        self.tf = []
        self.diagnostics = []
        n.create_subscription(Odometry, '/robot/odometry_ekf', self.ekf.append, qos.DEFAULT)
        n.create_subscription(PoseWithCovarianceStamped, '/ekf/pose', self.pose.append,
                              qos.DEFAULT)
        self.tf_sub = n.create_subscription(TFMessage, '/tf', self.tf.append, qos.TF)
        n.create_subscription(DiagnosticArray, '/ekf/diagnostics', self.diagnostics.append,
                              qos.DEFAULT)

    def transforms(self, child):
        return [t for m in self.tf for t in m.transforms if t.child_frame_id == child]

    def map_to_odom(self, node, pose=MAP_ODOM):
        self.tf_static_pub.publish(TFMessage(transforms=[
            transform_stamped('map', 'odom', pose, seconds_to_stamp(0.0))]))
        assert self.ros.spin_until(lambda: node.tf.lookup('map', 'odom') is not None)

    def posts(self, node, posts, frame='map'):
        msg = PoseArray()
        msg.header.frame_id = frame
        msg.poses = [pose_msg((x, y, 0.0)) for x, y in posts]
        self.posts_pub.publish(msg)
        assert self.ros.spin_until(lambda: node.posts is not None
                                   and np.array_equal(node.posts, np.asarray(posts, float)))

    def odometry(self, stamp, pose, twist=(0.0, 0.0, 0.0), expect=True, **kw):
        """Publish one odometry message; with expect, wait for the estimate it produces."""
        count = len(self.ekf)
        self.odom_pub.publish(odom_msg(stamp, pose, twist, **kw))
        if expect:
            self.ros.spin_for_messages(self.ekf, count + 1)
            assert self.ekf[-1].header.stamp == seconds_to_stamp(stamp)

    def landmarks(self, stamp, detections, frame='base_link'):
        msg = LandmarkArray()
        msg.header.stamp = seconds_to_stamp(stamp)
        msg.header.frame_id = frame
        msg.landmarks = [Landmark(range=float(r), bearing=float(b)) for r, b in detections]
        self.landmarks_pub.publish(msg)

    def scan(self, stamp, detections):
        """Publish a scan and wait until the node has taken it. Its correction is published
        with the next odometry (one estimate per stamp: the one at the scan's own stamp went
        out with the odometry of that stamp)."""
        taken = self.ekf_node.processor.scans_received
        self.landmarks(stamp, detections)
        assert self.ros.spin_until(lambda: self.ekf_node.processor.scans_received > taken)

    def last_diagnostic(self):
        status = self.diagnostics[-1].status[0]
        return status, {kv.key: kv.value for kv in status.values}


def start(ros, **overrides):
    node = EkfNode(context=ros.context,
                   parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    ros.add(node)
    probe = Probe(ros)
    probe.ekf_node = node
    assert ros.spin_until(lambda: probe.odom_pub.get_subscription_count() > 0
                          and probe.landmarks_pub.get_subscription_count() > 0
                          and probe.posts_pub.get_subscription_count() > 0
                          and probe.tf_static_pub.get_subscription_count() > 0
                          and node.odom_pub.get_subscription_count() > 0
                          and node.pose_pub.get_subscription_count() > 0
                          and node.diagnostics_pub.get_subscription_count() > 0
                          and probe.tf_sub.get_publisher_count() > 0)
    return node, probe


def started(ros, **overrides):
    """A node with the posts and map -> odom, started by a first odometry at the odom origin."""
    node, probe = start(ros, **overrides)
    probe.posts(node, POSTS)
    probe.map_to_odom(node)
    path = Path()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    return node, probe, path


# --- initial pose -------------------------------------------------------------------------------

def test_initial_pose_is_map_to_odom_composed_with_the_first_odometry(ros):
    node, probe = start(ros)
    probe.map_to_odom(node)
    first = np.array([0.3, -0.2, 0.4])
    probe.odometry(T0, first)
    expected = compose(MAP_ODOM, wire_pose(first))
    msg = probe.ekf[0]
    assert msg.header.frame_id == 'map' and msg.child_frame_id == 'base_link_ekf'
    np.testing.assert_allclose(pose2d_of(msg.pose.pose), expected, atol=1e-9)
    assert np.linalg.norm(pose2d_of(msg.pose.pose)[:2]) > 1.0          # not the origin
    # The filter starts from the initial covariance; what is published is its invariant
    # error's second moment at this pose (to first order the same).
    np.testing.assert_allclose(node.localizer.filter.P[:3, :3],
                               np.diag(EkfConfig().initial_covariance_diagonal), atol=1e-15)
    np.testing.assert_allclose(covariance_3x3(msg.pose.covariance), invariant_pose_covariance(
        expected, np.diag(EkfConfig().initial_covariance_diagonal)), atol=1e-15)
    assert ros.spin_until(lambda: probe.transforms('base_link_ekf'))
    tf = probe.transforms('base_link_ekf')[0]
    assert tf.header.frame_id == 'map' and tf.header.stamp == seconds_to_stamp(T0)
    np.testing.assert_allclose(pose2d_of_transform(tf.transform), expected, atol=1e-9)


def test_without_map_to_odom_it_waits_and_then_starts_from_it(ros):
    node, probe = start(ros, diagnostics_rate=50.0)
    probe.odometry(T0, np.zeros(3), expect=False)
    assert ros.spin_until(lambda: node.counters()['odometry_waiting'] == 1)
    assert node.localizer is None
    assert ros.spin_until(lambda: probe.diagnostics
                          and probe.last_diagnostic()[0].level == DiagnosticStatus.WARN
                          and 'waiting' in probe.last_diagnostic()[0].message)
    probe.map_to_odom(node)
    second = np.array([0.1, 0.05, -0.2])
    probe.odometry(T0 + DT, second)     # in order: had the first one produced output, it'd be first
    assert len(probe.ekf) == 1
    np.testing.assert_allclose(pose2d_of(probe.ekf[0].pose.pose),
                               compose(MAP_ODOM, wire_pose(second)), atol=1e-9)


def test_initial_pose_from_the_parameter_needs_no_tf(ros):
    node, probe = start(ros, initial_pose_source='parameter', initial_pose=[1.0, -0.5, 0.3])
    probe.odometry(T0, np.array([5.0, 5.0, 1.0]))   # odom -> base_link does not matter here
    np.testing.assert_allclose(pose2d_of(probe.ekf[0].pose.pose), [1.0, -0.5, 0.3], atol=1e-9)


# --- estimate -----------------------------------------------------------------------------------

def test_landmarks_correct_a_biased_odometry_and_the_node_matches_the_core(ros):
    node, probe, path = started(ros)
    # The estimator the node runs (its configs: the global layer, started at the known pose).
    config = node.processor.config
    reference = Localization(config.ekf, POSTS, config.localizer,
                             compose(MAP_ODOM, wire_pose(path.odom)))
    reference.on_odometry(path.stamp, wire_pose(path.odom), path.odom_twist)
    for k in range(60):
        path.step()
        # The estimate at this odometry stamp, with the scan before it (now covered) applied.
        probe.odometry(path.stamp, path.odom, path.odom_twist)
        reference.on_odometry(path.stamp, wire_pose(path.odom), path.odom_twist)
        np.testing.assert_allclose(pose2d_of(probe.ekf[-1].pose.pose), reference.estimate.pose,
                                   atol=1e-9)
        np.testing.assert_allclose(covariance_3x3(probe.ekf[-1].pose.covariance),
                                   reference.estimate.covariance, atol=1e-12)
        if k % 2 == 0:
            # Stamped half a period after this odometry: it waits for the next one (never
            # applied to an extrapolated pose), so nothing is published for it yet.
            stamp, detections = path.scan(between=True)
            published = len(probe.ekf)
            probe.landmarks(stamp, detections)
            assert ros.spin_until(lambda: node.processor.waiting_scans == 1)
            assert len(probe.ekf) == published
            reference.on_landmarks(stamp, detections)
    truth = compose(MAP_ODOM, path.truth)
    odometry_error = np.linalg.norm(compose(MAP_ODOM, path.odom)[:2] - truth[:2])
    ekf_error = np.linalg.norm(node.localizer.pose[:2] - truth[:2])
    assert odometry_error > 0.2, odometry_error        # the bias is visible
    assert ekf_error < 0.2 * odometry_error, (ekf_error, odometry_error)   # mostly removed
    assert abs(wrap_angle(node.localizer.pose[2] - truth[2])) < 0.05
    assert node.counters()['accepted'] == reference.counters()['accepted'] > 100
    # 6x6 covariance: the (x, y, yaw) block is the filter's, z/roll/pitch are "unknown".
    cov = np.asarray(probe.ekf[-1].pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(cov[np.ix_([0, 1, 5], [0, 1, 5])], node.localizer.covariance,
                               atol=1e-12)
    assert cov[2, 2] == cov[3, 3] == cov[4, 4] == 1e6
    # The twist is the odometry's.
    twist = probe.ekf[-1].twist.twist
    np.testing.assert_allclose([twist.linear.x, twist.linear.y, twist.angular.z],
                               path.odom_twist, atol=1e-12)
    # TF: one map -> base_link_ekf per new stamp, stamped as the input.
    assert ros.spin_until(lambda: len(probe.transforms('base_link_ekf')) == len(probe.ekf))
    for tf, msg in zip(probe.transforms('base_link_ekf'), probe.ekf):
        assert tf.header.frame_id == 'map' and tf.header.stamp == msg.header.stamp
        np.testing.assert_allclose(pose2d_of_transform(tf.transform), pose2d_of(msg.pose.pose),
                                   atol=1e-9)
    # /ekf/pose: every estimate again, as PoseWithCovarianceStamped (AMCL's amcl_pose).
    assert ros.spin_until(lambda: len(probe.pose) == len(probe.ekf))
    for pose, msg in zip(probe.pose, probe.ekf):
        assert pose.header == msg.header and pose.pose.pose == msg.pose.pose
        np.testing.assert_array_equal(pose.pose.covariance, msg.pose.covariance)


def test_diagnostics_count_accepted_and_rejected(ros):
    node, probe, path = started(ros, diagnostics_rate=50.0)
    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    stamp, detections = path.scan()
    bogus = [0.5, 0.0]                  # no post half a metre ahead
    probe.scan(stamp, np.vstack([detections[:1], [bogus]]))

    def counted():
        if not probe.diagnostics:
            return False
        status, values = probe.last_diagnostic()
        return values['accepted'] == '1' and values['rejected'] == '1'
    assert ros.spin_until(counted)
    status, values = probe.last_diagnostic()
    # One post accepted and one detection nobody explains, most visible posts unseen: the
    # localizer says so (DEGRADED, a warning), and keeps publishing.
    assert status.name == 'ekf_localizer' and status.level == DiagnosticStatus.WARN
    assert values['state'] == 'DEGRADED' and values['hypotheses'] == '1'
    assert float(values['unassociated_fraction']) == pytest.approx(0.5)
    assert float(values['last_nis']) >= 0.0
    assert values['late'] == values['dropped'] == '0' and values['posts'] == '16'
    # The default filter estimates the odometry scales: their estimate and std, the same as
    # the core's, are in the diagnostics (std below the prior's once an update applied).
    scales, covariance = node.localizer.scales, node.localizer.scale_covariance
    for axis, value, variance in zip(('x', 'y', 'yaw'), scales, np.diag(covariance)):
        assert float(values[f'scale_{axis}']) == pytest.approx(value, abs=1e-5)
        assert 0.0 < float(values[f'std_scale_{axis}']) <= 0.1


def test_diagnostics_warn_when_no_landmark_is_accepted_for_a_while(ros):
    node, probe, path = started(ros, diagnostics_rate=50.0, landmark_timeout=0.1)
    assert ros.spin_until(lambda: probe.diagnostics
                          and probe.last_diagnostic()[0].level == DiagnosticStatus.WARN
                          and 'no landmark accepted' in probe.last_diagnostic()[0].message)


# --- refused input ------------------------------------------------------------------------------

def test_nan_odometry_and_backwards_stamps_are_refused_and_the_node_keeps_going(ros):
    node, probe, path = started(ros)
    before = node.localizer.pose
    probe.odometry(path.stamp + DT, [math.nan, 0.0, 0.0], expect=False)
    probe.odometry(path.stamp, np.zeros(3), expect=False)               # the same stamp again
    probe.odometry(path.stamp - 5.0, np.zeros(3), expect=False)         # older than the buffer
    probe.odometry(path.stamp + 2 * DT, np.zeros(3), (0.1, 0.0, 0.0), frame='world', expect=False)
    path.step()
    path.step()
    # One publisher, reliable, one executor: estimates come in input order, so had a refused
    # message produced one, it would come before this one.
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    assert len(probe.ekf) == 2
    assert node.counters()['odometry_refused'] == 4
    assert np.all(np.isfinite(node.localizer.pose))
    assert np.all(np.isfinite(node.localizer.covariance))
    assert np.linalg.norm(node.localizer.pose[:2] - before[:2]) < 0.2


def test_nan_landmarks_are_refused_one_by_one(ros):
    node, probe, path = started(ros)
    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    stamp, detections = path.scan()
    probe.scan(stamp, np.vstack([[[math.nan, 0.1]], detections[:1], [[0.4, math.nan]]]))
    counters = node.counters()
    assert counters['invalid'] == 2 and counters['accepted'] == 1
    assert all(np.isfinite(pose2d_of(m.pose.pose)).all() for m in probe.ekf)
    assert np.all(np.isfinite(node.localizer.covariance))


def test_landmarks_before_any_map_are_refused(ros):
    node, probe = start(ros)
    probe.landmarks(T0, [[1.0, 0.0]])                    # not even started
    assert ros.spin_until(lambda: node.counters()['scans_refused'] == 1)
    probe.map_to_odom(node)
    probe.odometry(T0, np.zeros(3))
    probe.landmarks(T0 + DT / 2, [[1.0, 0.0]])           # started, but still no map
    assert ros.spin_until(lambda: node.counters()['scans_refused'] == 2)
    probe.odometry(T0 + DT, np.zeros(3))
    assert len(probe.ekf) == 2                           # the refused scans published nothing
    probe.posts(node, POSTS)
    truth = compose(MAP_ODOM, np.zeros(3))
    probe.scan(T0 + DT, detections_from(truth))
    assert node.counters()['accepted'] == 4


def test_posts_change_replaces_the_map_and_an_empty_one_is_refused(ros):
    node, probe, path = started(ros)
    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    probe.scan(*path.scan())
    assert node.counters()['accepted'] == 4

    empty = PoseArray()
    empty.header.frame_id = 'map'
    probe.posts_pub.publish(empty)
    assert ros.spin_until(lambda: node.posts_refused == 1)
    np.testing.assert_array_equal(node.posts, POSTS)

    moved = POSTS[::2] + np.array([0.7, -0.4])           # another layout: 8 posts, shifted
    probe.posts(node, moved)
    np.testing.assert_array_equal(node.localizer.filter.posts, moved)
    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    probe.scan(*path.scan(posts=moved))                  # seen from the new layout: accepted
    counters = node.counters()
    assert counters['accepted'] == 8 and counters['rejected'] == 0
    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    # The old layout no longer matches: every detection is refused, and the scan refutes the
    # pose (the localizer may then hold its output while it searches, so no estimate is
    # awaited here).
    probe.landmarks(*path.scan(posts=POSTS))
    assert ros.spin_until(lambda: node.counters()['rejected']
                          + node.counters()['ambiguous'] == 4)
    assert node.counters()['accepted'] == 8


# --- REP 105 ------------------------------------------------------------------------------------

def test_rep105_mode_publishes_map_to_odom_consistent_with_the_estimate(ros):
    start_pose = [1.0, -0.5, 0.3]
    node, probe = start(ros, publish_map_to_odom=True, initial_pose_source='parameter',
                        initial_pose=start_pose)
    probe.posts(node, POSTS)
    path = Path()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    sent = {path.stamp: wire_pose(path.odom)}
    for k in range(10):
        path.step()
        probe.odometry(path.stamp, path.odom, path.odom_twist)
        sent[path.stamp] = wire_pose(path.odom)
        probe.scan(*path.scan(map_odom=np.array(start_pose)))
    assert node.counters()['accepted'] > 0
    # One map -> odom per new stamp (a scan at an odometry stamp re-publishes the estimate
    # on /robot/odometry_ekf, not on /tf).
    assert ros.spin_until(lambda: len(probe.transforms('odom'))
                          == len({stamp_to_seconds(m.header.stamp) for m in probe.ekf}))
    # map -> base_link_ekf goes on beside it, in the same /tf message, for what follows it.
    for m in probe.tf:
        assert [t.child_frame_id for t in m.transforms] == ['odom', 'base_link_ekf']
        assert m.transforms[0].header == m.transforms[1].header
    estimates = {}   # the first estimate at each stamp: the one /tf carries
    for m in probe.ekf:
        estimates.setdefault(stamp_to_seconds(m.header.stamp), pose2d_of(m.pose.pose))
    checked = 0
    for tf in probe.transforms('odom'):
        t = stamp_to_seconds(tf.header.stamp)
        assert tf.header.frame_id == 'map'
        np.testing.assert_allclose(pose2d_of_transform(
            next(b for m in probe.tf for b in m.transforms[1:] if b.header == tf.header).transform),
            estimates[t], atol=1e-12)
        if t in sent:      # at odometry stamps: (map -> base_link_ekf) o (odom -> base_link)^-1
            np.testing.assert_allclose(pose2d_of_transform(tf.transform),
                                       compose(estimates[t], inverse(sent[t])), atol=1e-9)
            checked += 1
    assert checked == 11


# --- parameters ---------------------------------------------------------------------------------

def test_invalid_parameter_change_is_rejected_with_a_reason(ros):
    node, probe, path = started(ros)
    for name, value in [('gate_probability', 1.5), ('association', 'nearest'),
                        ('range_std', 0.0), ('process_noise', 'huge')]:
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and name in result.reason, (name, result.reason)
    result = node.set_parameters([Parameter('ekf_frame', value='other')])[0]
    assert not result.successful and 'read-only' in result.reason
    assert node.localizer.config == EkfConfig()

    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    before, accepted = node.localizer.pose, node.counters()['odometry_accepted']
    result = node.set_parameters([Parameter('gate_probability', value=0.9)])[0]
    assert result.successful
    assert node.localizer.config.gate_probability == 0.9
    np.testing.assert_allclose(node.localizer.pose, before, atol=1e-12)   # restarted in place
    assert node.counters()['odometry_accepted'] == accepted
    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)                # and it carries on
    probe.scan(*path.scan())
    assert node.counters()['accepted'] == 4


def test_preset_seed_is_exactly_the_seed_filter(ros):
    node, probe = start(ros, preset='seed')
    assert node.params.config.ekf == EkfConfig.seed()
    result = node.set_parameters([Parameter('preset', value='default')])[0]
    assert result.successful and node.params.config.ekf == EkfConfig()


def test_bad_start_up_parameters_stop_the_node(ros, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('- [1.0, nan]\n')
    for name, value in [('gate_probability', 1.5), ('process_noise', 'huge'),
                        ('initial_pose', [0.0, 1.0]), ('ekf_frame', 'base_link'),
                        ('map_file', str(tmp_path / 'missing.yaml')), ('map_file', str(bad))]:
        with pytest.raises(ParameterError, match=name):
            EkfNode(context=ros.context, parameter_overrides=[Parameter(name, value=value)])


# --- map file and YAML --------------------------------------------------------------------------

def test_map_file_as_a_list_or_a_world_file(ros, tmp_path):
    listed = tmp_path / 'posts.yaml'
    listed.write_text('- [1.0, 2.0]\n- [-3.0, 0.5, 0.1]\n')
    np.testing.assert_array_equal(load_map_file(str(listed)), [[1.0, 2.0], [-3.0, 0.5]])
    node = ros.add(EkfNode(context=ros.context,
                           parameter_overrides=[Parameter('map_file',
                                                          value=str(default_world_path()))]))
    np.testing.assert_array_equal(node.posts, POSTS)
    assert len(POSTS) == 16


def test_config_yaml_holds_the_declared_defaults():
    path = os.path.join(os.path.dirname(__file__), '..', '..', 'config', 'ekf.yaml')
    with open(path) as f:
        values = yaml.safe_load(f)['/**/ekf_localizer']['ros__parameters']
    assert values == {p.name: p.default for p in PARAMS}
    config = EkfConfig()
    assert values['gate_probability'] == config.gate_probability
    assert values['bearing_std'] == config.bearing_std


# --- global localization, /initialpose, reinitialize ---------------------------------------------

def visible_detections(pose_map, posts=POSTS):
    """Exact (range, bearing) in base_link of every post the scanner sees from pose_map (the
    detector's view: the localizer expects the posts in view, not only the nearest few)."""
    from modelo_omnidireccional.core.ekf.search import ScannerModel
    seen = np.flatnonzero(ScannerModel().visible(pose_map, posts))
    d = posts[seen] - pose_map[:2]
    bearings = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose_map[2])
    return np.array(np.column_stack([np.hypot(d[:, 0], d[:, 1]), bearings]),
                    dtype=np.float32).astype(float)


def test_global_initialization_then_initialpose_then_reinitialize(ros):
    """No map -> odom and no initial pose: nothing is published until the scans alone have
    confirmed one pose, which is then the truth; /ekf/hypotheses shows it. /initialpose
    resets the estimate to the pose given; the service forgets it (nothing published) until
    the scans find it again."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from std_srvs.srv import Empty
    node, probe = start(ros, initialization='global', diagnostics_rate=50.0)
    probe.posts(node, POSTS)
    hypotheses = []
    probe.node.create_subscription(PoseArray, '/ekf/hypotheses', hypotheses.append, qos.DEFAULT)
    truth = np.array([0.7, -1.1, 2.3])               # the node is never told
    odom = np.zeros(3)
    stamp = T0

    def instant(expect_estimate):
        nonlocal stamp
        stamp = round(stamp + DT, 9)
        count = len(probe.ekf)
        probe.odometry(stamp, odom, expect=False)
        assert ros.spin_until(lambda: node.processor.last_odom is not None
                              and node.processor.last_odom.stamp == stamp)
        scans = len(hypotheses)
        probe.landmarks(stamp, visible_detections(truth))
        assert ros.spin_until(lambda: len(hypotheses) > scans)
        if expect_estimate:
            assert ros.spin_until(lambda: len(probe.ekf) > count)
        return node.processor.state

    states = [instant(False) for _ in range(2)]
    assert states == ['INITIALIZING', 'INITIALIZING'] and probe.ekf == []
    assert len(hypotheses[-1].poses) == 1 and hypotheses[-1].header.frame_id == 'map'
    assert instant(True) == 'LOCALIZED'       # the third consistent scan confirms it
    estimate = pose2d_of(probe.ekf[-1].pose.pose)
    assert math.dist(estimate[:2], truth[:2]) < 0.005
    assert abs(wrap_angle(estimate[2] - truth[2])) < 0.005
    assert ros.spin_until(lambda: probe.diagnostics
                          and probe.last_diagnostic()[1]['state'] == 'LOCALIZED')
    status, values = probe.last_diagnostic()
    assert status.level == DiagnosticStatus.OK and values['hypotheses'] == '1'

    # /initialpose: the estimate becomes the pose given (RViz's covariance: 0.25 m^2, 0.07).
    given = truth + np.array([0.03, -0.02, 0.01])
    initial = PoseWithCovarianceStamped()
    initial.header.frame_id = 'map'
    initial.pose.pose = pose_msg(given)
    covariance = np.zeros(36)
    covariance[[0, 7, 35]] = (0.25, 0.25, 0.0685)
    initial.pose.covariance = covariance.tolist()
    publisher = probe.node.create_publisher(PoseWithCovarianceStamped, '/initialpose',
                                            qos.DEFAULT)
    assert ros.spin_until(lambda: publisher.get_subscription_count() > 0)
    publisher.publish(initial)
    assert ros.spin_until(lambda: node.localizer is not None
                          and math.dist(node.localizer.pose[:2], given[:2]) < 1e-9)
    np.testing.assert_allclose(node.localizer.filter.P[:3, :3], np.diag((0.25, 0.25, 0.0685)),
                               atol=1e-12)

    # The service: searching again, nothing published until the pose is confirmed.
    client = probe.node.create_client(Empty, '/ekf_localizer/reinitialize_global_localization')
    assert ros.spin_until(client.service_is_ready)
    future = client.call_async(Empty.Request())
    assert ros.spin_until(future.done)
    assert node.processor.state == 'INITIALIZING'
    published = len(probe.ekf)
    assert [instant(False) for _ in range(2)] == ['INITIALIZING', 'INITIALIZING']
    assert instant(True) == 'LOCALIZED'
    assert len(probe.ekf) == published + 1       # only the confirming scan's estimate
    assert math.dist(pose2d_of(probe.ekf[-1].pose.pose)[:2], truth[:2]) < 0.005


def test_initialpose_in_another_frame_is_refused_and_the_node_keeps_going(ros):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    node, probe, path = started(ros)
    before = node.localizer.pose
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = 'odom'
    msg.pose.pose = pose_msg((1.0, 1.0, 0.0))
    publisher = probe.node.create_publisher(PoseWithCovarianceStamped, '/initialpose',
                                            qos.DEFAULT)
    assert ros.spin_until(lambda: publisher.get_subscription_count() > 0)
    publisher.publish(msg)
    nan = PoseWithCovarianceStamped()
    nan.header.frame_id = 'map'
    nan.pose.pose = pose_msg((math.nan, 0.0, 0.0))
    publisher.publish(nan)
    path.step()
    probe.odometry(path.stamp, path.odom, path.odom_twist)
    moved = compose(compose(MAP_ODOM, path.odom), inverse(compose(MAP_ODOM, np.zeros(3))))
    assert np.linalg.norm(node.localizer.pose[:2] - before[:2]) < \
        np.linalg.norm(moved[:2]) + 0.01          # the odometry step, no jump to (1, 1)
