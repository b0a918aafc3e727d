"""./omni replay and ./omni report on bags built here like course-scene recordings.

The input bag is sqlite3 with robmovil_msgs types, as the course scene records: encoders at
20 Hz from constant wheel increments (so the odometry has a closed form), scans cast by the
core simulator's LiDAR from the true pose, /tf_static map -> odom and base_link -> front_laser,
and /tf holding stale odom -> base_link, ground truth odom -> base_link_gt and map -> odom, plus
stale /robot/odometry and /robot/odometry_ekf that a replay must replace.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from modelo_omnidireccional.offline import bags
from modelo_omnidireccional.core.geometry import compose, inverse, yaw_to_quaternion
from modelo_omnidireccional.sim import (LidarConfig, Simulator, default_world_path,
                                                   load_world)
from modelo_omnidireccional.offline.replay import ReplayError, replay_bag

pytestmark = [pytest.mark.system]

R, L = 0.05, 0.35                         # wheel radius, lx + ly [m] (the defaults)
RAD_PER_TICK = 2 * math.pi / 500
TICKS_PER_STEP = np.array([10, 16, 12, 14])   # FL, FR, RL, RR: no slip (10 + 16 - 12 - 14 = 0)
TICK_OFFSET = np.array([1000, -500, 20, 7])   # absolute counts at the first reading
STEPS = 40                                # encoder intervals: readings k = 0..STEPS, 2 s
DT = 0.05                                 # [s] 20 Hz
SCAN_EVERY = 2                            # a scan at every second reading: 10 Hz
T0 = 100                                  # [s] header stamp of reading 0
LOG_DELAY_NS = 2_000_000                  # recorded 2 ms after the stamp
MAP_TO_ODOM = (-2.0, 2.0, math.pi / 2)
LASER_MOUNT = (0.2736, 0.0, 0.0)
STALE = 99.0                              # x of every stale recorded estimate [m]

# Body displacement per interval (dx, dy, dtheta) = T+ (ticks * rad/tick): Taheri et al. eq. 26.
_w = TICKS_PER_STEP * RAD_PER_TICK
STEP_DELTA = (R / 4) * np.array([_w.sum(), -_w[0] + _w[1] + _w[2] - _w[3],
                                 (-_w[0] + _w[1] - _w[2] + _w[3]) / L])


def closed_form_pose(k: float) -> np.ndarray:
    """Pose in odom after k intervals of constant twist: the circular arc, from the origin."""
    dx, dy, dth = STEP_DELTA
    th = k * dth
    return np.array([(dx * math.sin(th) + dy * (math.cos(th) - 1)) / dth,
                     (dx * (1 - math.cos(th)) + dy * math.sin(th)) / dth, th])


def stamp_ns(k: int) -> int:
    return T0 * 10**9 + k * 50_000_000


# --- building bags ------------------------------------------------------------------------------
class _Msgs:
    def __init__(self, store):
        self.store, self.t = store, store.types

    def time(self, ns: int):
        return self.t['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9)

    def header(self, ns: int, frame: str):
        return self.t['std_msgs/msg/Header'](stamp=self.time(ns), frame_id=frame)

    def quaternion(self, yaw: float):
        x, y, z, w = yaw_to_quaternion(yaw)
        return self.t['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w)

    def transform(self, ns: int, parent: str, child: str, pose):
        t = self.t
        return t['geometry_msgs/msg/TransformStamped'](
            header=self.header(ns, parent), child_frame_id=child,
            transform=t['geometry_msgs/msg/Transform'](
                translation=t['geometry_msgs/msg/Vector3'](x=float(pose[0]), y=float(pose[1]),
                                                           z=0.0),
                rotation=self.quaternion(float(pose[2]))))

    def tf(self, transforms):
        return self.t['tf2_msgs/msg/TFMessage'](transforms=transforms)

    def odometry(self, ns: int, parent: str, child: str, pose):
        t = self.t
        pose_msg = t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](x=float(pose[0]), y=float(pose[1]), z=0.0),
            orientation=self.quaternion(float(pose[2])))
        zero = t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
        return t['nav_msgs/msg/Odometry'](
            header=self.header(ns, parent), child_frame_id=child,
            pose=t['geometry_msgs/msg/PoseWithCovariance'](pose=pose_msg,
                                                           covariance=np.eye(6).ravel()),
            twist=t['geometry_msgs/msg/TwistWithCovariance'](
                twist=t['geometry_msgs/msg/Twist'](linear=zero, angular=zero),
                covariance=np.zeros(36)))

    def encoders(self, ns: int, ticks):
        return self.t['robmovil_msgs/msg/MultiEncoderTicks'](
            header=self.header(ns, 'base_link'), ticks=np.asarray(ticks, dtype=np.int32))

    def scan(self, ns: int, ranges, lidar: LidarConfig):
        return self.t['sensor_msgs/msg/LaserScan'](
            header=self.header(ns, 'front_laser'), angle_min=lidar.angle_min,
            angle_max=lidar.angle_max, angle_increment=lidar.angle_increment,
            time_increment=0.0, scan_time=1.0 / lidar.rate, range_min=lidar.range_min,
            range_max=lidar.range_max, ranges=np.asarray(ranges, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32))


def true_pose_map(k: float) -> np.ndarray:
    return compose(MAP_TO_ODOM, closed_form_pose(k))


def write_course_bag(path, *, malformed: bool = False) -> dict:
    """The course-scene-like sqlite3 bag; returns what was written per topic (for checks).
    malformed: reading 10 has 3 ticks and reading 20 is truncated CDR."""
    store = bags.typestore()
    m = _Msgs(store)
    world = load_world(default_world_path())
    sim = Simulator(world)
    lidar = world.lidar
    events = []   # (log time ns, topic, msgtype, raw)

    def add(log_ns, topic, msgtype, msg=None, raw=None):
        events.append((log_ns, topic, msgtype,
                       raw if raw is not None else bags.serialize(store, msg, msgtype)))

    tf_t, odo_t = 'tf2_msgs/msg/TFMessage', 'nav_msgs/msg/Odometry'
    add(stamp_ns(0) - 10**6, '/tf_static', tf_t, m.tf([
        m.transform(0, 'map', 'odom', MAP_TO_ODOM),
        m.transform(0, 'base_link', 'front_laser', LASER_MOUNT)]))
    for k in range(STEPS + 1):
        ns, log_ns = stamp_ns(k), stamp_ns(k) + LOG_DELAY_NS
        ticks = TICK_OFFSET + k * TICKS_PER_STEP
        enc_t = 'robmovil_msgs/msg/MultiEncoderTicks'
        if malformed and k == 10:
            add(log_ns, '/robot/encoders', enc_t, m.encoders(ns, ticks[:3]))
        elif malformed and k == 20:
            add(log_ns, '/robot/encoders', enc_t,
                raw=bags.serialize(store, m.encoders(ns, ticks), enc_t)[:12])
        else:
            add(log_ns, '/robot/encoders', enc_t, m.encoders(ns, ticks))
        truth = closed_form_pose(k)
        add(log_ns + 1000, '/tf', tf_t, m.tf([
            m.transform(ns, 'odom', 'base_link', (STALE, 0.0, 0.0)),
            m.transform(ns, 'odom', 'base_link_gt', truth),
            m.transform(ns, 'map', 'odom', MAP_TO_ODOM)]))
        add(log_ns + 2000, '/robot/odometry', odo_t, m.odometry(ns, 'odom', 'base_link',
                                                              (STALE, 0.0, 0.0)))
        if k % SCAN_EVERY == 0:
            ranges = sim.true_ranges(true_pose_map(k))
            add(log_ns + 3000, '/robot/front_laser/scan', 'sensor_msgs/msg/LaserScan',
                m.scan(ns, ranges, lidar))
    add(stamp_ns(5) + LOG_DELAY_NS + 4000, '/robot/odometry_ekf', odo_t,
        m.odometry(stamp_ns(5), 'map', 'base_link_ekf', (STALE, 0.0, 0.0)))
    events.sort(key=lambda e: e[0])
    connections = {}
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        for log_ns, topic, msgtype, raw in events:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], log_ns, raw)
    written: dict = {}
    for log_ns, topic, _, raw in events:
        written.setdefault(topic, []).append((log_ns, raw))
    return written


@pytest.fixture(scope='module')
def course_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('course') / 'bag'
    return path, write_course_bag(path)


def read_bag(path):
    """[(topic, log time ns, raw)] in order, and the deserialized messages per topic."""
    store = bags.typestore()
    rows = [(m.topic, m.timestamp, m.raw) for m in bags.bag_messages(path)]
    msgs: dict = {}
    for topic, ns, raw in rows:
        msgtype = {'/robot/odometry': 'nav_msgs/msg/Odometry',
                   '/robot/odometry_ekf': 'nav_msgs/msg/Odometry',
                   '/tf': 'tf2_msgs/msg/TFMessage', '/tf_static': 'tf2_msgs/msg/TFMessage',
                   '/landmarks': 'robmovil_msgs/msg/LandmarkArray',
                   '/landmarks/markers': 'visualization_msgs/msg/MarkerArray',
                   '/ekf/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}.get(topic)
        if msgtype:
            msgs.setdefault(topic, []).append((ns, bags.deserialize(store, raw, msgtype)))
    return rows, msgs


def pose2d(pose) -> np.ndarray:
    q = pose.orientation
    return np.array([pose.position.x, pose.position.y,
                     math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y ** 2 + q.z ** 2))])


def stamp_of(header) -> int:
    return header.stamp.sec * 10**9 + header.stamp.nanosec


def quiet(_text):
    pass


# --- odometry -----------------------------------------------------------------------------------
def test_odometry_replay_follows_the_closed_form_and_replaces_the_recorded_estimate(
        course_bag, tmp_path):
    bag, written = course_bag
    result = replay_bag(bag, tmp_path / 'out', 'odometry', log=quiet)
    rows, msgs = read_bag(tmp_path / 'out')

    odometry = msgs['/robot/odometry']
    assert len(odometry) == STEPS      # the first reading only sets the reference
    for k, (log_ns, msg) in enumerate(odometry, start=1):
        assert stamp_of(msg.header) == stamp_ns(k)
        assert log_ns == stamp_ns(k) + LOG_DELAY_NS    # the encoder message's log time
        assert (msg.header.frame_id, msg.child_frame_id) == ('odom', 'base_link')
        np.testing.assert_allclose(pose2d(msg.pose.pose), closed_form_pose(k), atol=1e-12)
        twist = msg.twist.twist
        np.testing.assert_allclose([twist.linear.x, twist.linear.y, twist.angular.z],
                                   STEP_DELTA / DT, rtol=1e-9)
        cov = np.asarray(msg.pose.covariance).reshape(6, 6)
        assert cov[0, 0] > 0 and cov[2, 2] == 1e6      # planar block, z unestimated
    assert np.linalg.norm(closed_form_pose(STEPS)[:2]) > 0.25   # it moved: not a trivial match

    edges: dict = {}
    for log_ns, msg in msgs['/tf']:
        for t in msg.transforms:
            edges.setdefault((t.header.frame_id, t.child_frame_id), []).append((log_ns, t))
    new = edges[('odom', 'base_link')]
    assert len(new) == STEPS and all(t.transform.translation.x != STALE for _, t in new)
    for k, (_, t) in enumerate(new, start=1):
        assert stamp_of(t.header) == stamp_ns(k)
        assert t.transform.translation.x == pytest.approx(closed_form_pose(k)[0], abs=1e-12)
    assert len(edges[('odom', 'base_link_gt')]) == STEPS + 1      # kept
    assert len(edges[('map', 'odom')]) == STEPS + 1
    assert result.replaced == {'/robot/odometry': STEPS + 1}
    assert result.replaced_transforms == {'odom -> base_link': STEPS + 1}

    # Every other recorded message is copied byte for byte, at its log time.
    out = {}
    for topic, ns, raw in rows:
        out.setdefault(topic, []).append((ns, raw))
    for topic in ('/robot/encoders', '/robot/front_laser/scan', '/tf_static',
                  '/robot/odometry_ekf'):
        assert out[topic] == written[topic], topic
    assert result.refused == {}


def test_params_file_selects_the_seed_euler_step_and_bad_values_are_refused(
        course_bag, tmp_path):
    bag, _ = course_bag
    params = tmp_path / 'params.yaml'
    params.write_text('/**:\n  ros__parameters:\n    use_sim_time: true\n    other_node_param: 1\n'
                      'omni_odometry:\n  ros__parameters:\n    integration: euler\n')
    replay_bag(bag, tmp_path / 'euler', ['odometry'], params_file=str(params), log=quiet)
    _, msgs = read_bag(tmp_path / 'euler')
    # The seed's step: pose += (R(theta) (dx, dy), dtheta), from the pose before the step.
    expected, pose = [], np.zeros(3)
    for _ in range(STEPS):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        dx, dy, dth = STEP_DELTA
        pose = pose + [c * dx - s * dy, s * dx + c * dy, dth]
        expected.append(pose.copy())
    got = np.array([pose2d(msg.pose.pose) for _, msg in msgs['/robot/odometry']])
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert np.linalg.norm(got[-1, :2] - closed_form_pose(STEPS)[:2]) > 1e-4  # not the arc

    cases = {
        'omni_odometry:\n  ros__parameters:\n    wheel_radius: -0.05\n': ('wheel_radius',
                                                                          'outside its range'),
        'omni_odometry:\n  ros__parameters:\n    integration: rk4\n': ('integration', 'rk4'),
        'omni_odometry:\n  ros__parameters:\n    wheel_radiuss: 0.05\n': ('wheel_radiuss',
                                                                          'no parameter'),
        'omni_odometry:\n  ros__parameters:\n    slip_std_x: fast\n': ('slip_std_x', 'float'),
        'ekf_localizer:\n  ros__parameters:\n    map_frame: odom\n': ('map_frame', 'differ'),
        'omni_odometry: [1, 2\n': ('not valid YAML', ''),
    }
    for k, (text, (name, why)) in enumerate(cases.items()):
        bad = tmp_path / f'bad{k}.yaml'
        bad.write_text(text)
        with pytest.raises(ReplayError) as error:
            replay_bag(bag, tmp_path / f'bad{k}', 'odometry,ekf', params_file=str(bad),
                       log=quiet)
        message = str(error.value)
        assert name in message and why in message and '\n' not in message, message
        assert not (tmp_path / f'bad{k}').exists()
    with pytest.raises(ReplayError, match='--nodes'):
        replay_bag(bag, tmp_path / 'x', 'odometry,planner', log=quiet)


def test_malformed_encoder_messages_are_reported_and_skipped(tmp_path):
    write_course_bag(tmp_path / 'bag', malformed=True)
    lines = []
    result = replay_bag(tmp_path / 'bag', tmp_path / 'out', 'odometry,detector,ekf',
                        log=lines.append)
    assert result.refused_count('odometry') == 2
    reasons = ' | '.join(reason for (node, reason) in result.refused if node == 'odometry')
    assert '3 ticks, expected 4' in reasons and 'cannot deserialize' in reasons
    assert any('3 ticks' in line for line in lines)
    assert any('3 ticks' in line for line in result.summary_lines())

    _, msgs = read_bag(tmp_path / 'out')
    stamps = [stamp_of(msg.header) for _, msg in msgs['/robot/odometry']]
    assert stamps == [stamp_ns(k) for k in range(1, STEPS + 1) if k not in (10, 20)]
    # Absolute ticks: the interval over a skipped reading is integrated whole, still exact.
    for _, msg in msgs['/robot/odometry']:
        k = round((stamp_of(msg.header) - stamp_ns(0)) / 50_000_000)
        np.testing.assert_allclose(pose2d(msg.pose.pose), closed_form_pose(k), atol=1e-12)
    # One estimate per odometry message the filter took (at its stamp), none for the two
    # skipped readings.
    ekf_stamps = [stamp_of(msg.header) for _, msg in msgs['/robot/odometry_ekf']]
    assert ekf_stamps == stamps


# --- detector and EKF ---------------------------------------------------------------------------
def test_detector_and_ekf_replay_see_the_posts_and_track_the_true_pose(course_bag, tmp_path):
    bag, _ = course_bag
    result = replay_bag(bag, tmp_path / 'out', 'odometry,detector,ekf', log=quiet)
    _, msgs = read_bag(tmp_path / 'out')
    posts = np.array(load_world(default_world_path()).world.posts)

    scans = msgs['/landmarks']
    assert len(scans) == STEPS // SCAN_EVERY + 1
    for log_ns, msg in scans:
        k = round((stamp_of(msg.header) - stamp_ns(0)) / 50_000_000)
        assert k % SCAN_EVERY == 0 and log_ns == stamp_ns(k) + LOG_DELAY_NS + 3000
        assert msg.header.frame_id == 'base_link'
        # The true posts in base_link, against which every detection is checked.
        body = np.array([compose(inverse(true_pose_map(k)), (x, y, 0.0))[:2] for x, y in posts])
        assert len(msg.landmarks) >= 3
        for lm in msg.landmarks:
            seen = np.array([lm.range * math.cos(lm.bearing), lm.range * math.sin(lm.bearing)])
            assert np.min(np.linalg.norm(body - seen, axis=1)) < 0.01
    markers = msgs['/landmarks/markers']
    assert [len(m.markers) for _, m in markers] == [len(lm.landmarks) + 1 for _, lm in scans]

    ekf = msgs['/robot/odometry_ekf']
    assert all(msg.pose.pose.position.x != STALE for _, msg in ekf)
    # One estimate per odometry stamp (the scans' corrections go out with the next one).
    assert [stamp_of(msg.header) for _, msg in ekf] == [stamp_ns(k) for k in range(1, STEPS + 1)]
    first = ekf[0][1]
    np.testing.assert_allclose(pose2d(first.pose.pose), true_pose_map(1), atol=1e-9)
    errors = [np.linalg.norm(pose2d(msg.pose.pose)[:2] - true_pose_map(
        (stamp_of(msg.header) - stamp_ns(0)) / 50_000_000)[:2]) for _, msg in ekf]
    assert max(errors) < 0.01
    assert all((msg.header.frame_id, msg.child_frame_id) == ('map', 'base_link_ekf')
               for _, msg in ekf)
    tf_ekf = [t for _, m in msgs['/tf'] for t in m.transforms if t.child_frame_id == 'base_link_ekf']
    assert len(tf_ekf) == STEPS           # one per stamp: a scan at an odometry stamp adds none
    assert result.replaced['/robot/odometry_ekf'] == 1
    assert any('default world' in note for note in result.notes)
    assert any('laser pose from TF' in note for note in result.notes)


def test_ekf_replay_remakes_the_diagnostics_on_the_log_time(course_bag, tmp_path):
    """The node's diagnostics, from the processor that builds them for the node: one every
    1 / diagnostics_rate of log time from the first message, stamped with it, the recorded
    ones dropped."""
    bag, _ = course_bag
    params = tmp_path / 'params.yaml'
    params.write_text('ekf_localizer:\n  ros__parameters:\n    diagnostics_rate: 10.0\n')
    replay_bag(bag, tmp_path / 'out', 'odometry,detector,ekf', params_file=str(params),
               log=quiet)
    raw, msgs = read_bag(tmp_path / 'out')
    diagnostics = msgs['/ekf/diagnostics']
    inputs = [log_ns for topic, log_ns, _ in raw if topic != '/ekf/diagnostics']
    first, last = min(inputs), max(inputs)
    period = 100_000_000
    assert [log_ns for log_ns, _ in diagnostics] == \
        list(range(first + period, last + 1, period))
    for log_ns, msg in diagnostics:
        assert stamp_of(msg.header) == log_ns
        (status,) = msg.status
        values = {kv.key: kv.value for kv in status.values}
        assert status.name == 'ekf_localizer'
        assert (values['state'], status.level) in (('LOCALIZED', 0), ('DEGRADED', 1)), values
        assert values['initialised'] == 'true' and values['posts'] == '16'
    assert diagnostics[-1][1].status[0].level == 0     # localized by the end
    accepted = [int({kv.key: kv.value for kv in m.status[0].values}['accepted'])
                for _, m in diagnostics]
    assert accepted == sorted(accepted) and accepted[-1] > 0
    final = {kv.key: kv.value for kv in diagnostics[-1][1].status[0].values}
    k = round((float(final['stamp']) - T0) / DT)
    np.testing.assert_allclose([float(final['x']), float(final['y'])], true_pose_map(k)[:2],
                               atol=0.01)


def test_replay_is_deterministic(course_bag, tmp_path):
    bag, _ = course_bag
    runs = []
    for name in ('a', 'b'):
        replay_bag(bag, tmp_path / name, 'odometry,detector,ekf', log=quiet)
        runs.append(read_bag(tmp_path / name)[0])
    assert len(runs[0]) > 200 and runs[0] == runs[1]


# --- the command lines --------------------------------------------------------------------------
def omni(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'modelo_omnidireccional.cli', *args],
                          capture_output=True, text=True, timeout=120)


def test_omni_replay_command(course_bag, tmp_path):
    bag, _ = course_bag
    done = omni('replay', str(bag), '--nodes', 'ekf,odometry', '-o', str(tmp_path / 'out'))
    assert done.returncode == 0, done.stderr
    assert 'messages replayed through odometry, ekf' in done.stdout
    replay_bag(bag, tmp_path / 'here', 'odometry,ekf', log=quiet)
    assert read_bag(tmp_path / 'out')[0] == read_bag(tmp_path / 'here')[0]

    bad = tmp_path / 'bad.yaml'
    bad.write_text('ekf_localizer:\n  ros__parameters:\n    gate_probability: 2.0\n')
    done = omni('replay', str(bag), '--nodes', 'ekf', '-o', str(tmp_path / 'x'),
                '--params', str(bad))
    assert done.returncode == 1 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert 'gate_probability' in done.stderr and not (tmp_path / 'x').exists()


def write_tf_only_bag(path) -> None:
    """Course-scene style: /tf only. Truth moves on a line at constant yaw; odometry is off by
    (0.03, -0.04) m (0.05 m), the EKF by (0.06, 0.08) m in map (0.1 m), at other stamps."""
    store = bags.typestore()
    m = _Msgs(store)
    tf_t = 'tf2_msgs/msg/TFMessage'
    origin = np.array([1.0, -0.5, 0.7])          # map -> odom

    def truth_odom(t):
        return np.array([0.2 * t, 0.1 * t, 0.3])
    events = []
    for i in range(0, 251):                      # 50 Hz, 5 s
        t = i / 50
        ns = 10**9 + round(t * 1e9)
        events.append((ns, m.tf([m.transform(ns, 'odom', 'base_link_gt', truth_odom(t))])))
        if i % 50 == 0:
            events.append((ns + 1, m.tf([m.transform(ns, 'map', 'odom', origin)])))
    for i in range(1, 99):                       # 20 Hz, 7 ms after the truth samples
        t = i / 20 + 0.007
        ns = 10**9 + round(t * 1e9)
        odom = truth_odom(t) + [0.03, -0.04, 0.0]
        ekf = compose(origin, truth_odom(t)) + [0.06, 0.08, 0.0]
        events.append((ns, m.tf([m.transform(ns, 'odom', 'base_link', odom),
                                 m.transform(ns, 'map', 'base_link_ekf', ekf)])))
    events.sort(key=lambda e: e[0])
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection('/tf', tf_t, typestore=store)
        for ns, msg in events:
            writer.write(conn, ns, bags.serialize(store, msg, tf_t))


def test_omni_report_on_a_tf_only_bag(tmp_path):
    write_tf_only_bag(tmp_path / 'bag')
    done = omni('report', str(tmp_path / 'bag'), '-o', str(tmp_path / 'report'))
    assert done.returncode == 0, done.stderr
    metrics = json.loads((tmp_path / 'report' / 'metrics.json').read_text())
    assert metrics['frames'] == {'ground_truth': True, 'odometry': True, 'ekf': True}
    assert metrics['odom_position_rmse_m'] == pytest.approx(0.05, abs=1e-9)
    assert metrics['ekf_position_rmse_m'] == pytest.approx(0.1, abs=1e-9)
    assert metrics['ekf_yaw_rmse_rad'] == pytest.approx(0.0, abs=1e-9)
    assert 'odom_position_rmse_m 0.05' in done.stdout
    for name in ('report.md', 'path.png', 'position_error.png'):
        assert (tmp_path / 'report' / name).stat().st_size > 0


# --- the same bytes as the nodes ----------------------------------------------------------------
@pytest.mark.ros
def test_replay_outputs_are_the_bytes_the_nodes_publish(course_bag, tmp_path, ros_domain_id):
    """The three node classes, in a private context, fed the bag's messages by calling their
    callbacks in log-time order (no spinning, no timers), publish exactly the replay's bytes."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message, serialize_message
    from robmovil_msgs.msg import LandmarkArray, MultiEncoderTicks
    from sensor_msgs.msg import LaserScan
    from tf2_msgs.msg import TFMessage
    from visualization_msgs.msg import MarkerArray

    from modelo_omnidireccional.nodes.ekf_node import EkfNode
    from modelo_omnidireccional.nodes.laser_detector_node import LaserDetectorNode
    from modelo_omnidireccional.nodes.omni_odometry_node import OmniOdometryNode

    bag, _ = course_bag
    replay_bag(bag, tmp_path / 'out', 'odometry,detector,ekf', log=quiet)
    replayed: dict = {}
    for topic, _, raw in read_bag(tmp_path / 'out')[0]:
        replayed.setdefault(topic, []).append(raw)

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    published: dict = {}
    try:
        odo = OmniOdometryNode(context=context)
        det = LaserDetectorNode(context=context)
        # The node waits for /posts, which this bag lacks; the replay then uses the same world.
        ekf = EkfNode(context=context, parameter_overrides=[
            Parameter('map_file', value=str(default_world_path()))])

        def capture(topic, deliver=None):
            def publish(msg):
                raw = serialize_message(msg)
                published.setdefault(topic, []).append(raw)
                if deliver is not None:   # as DDS delivers it: float32 fields rounded
                    deliver(deserialize_message(raw, type(msg)))
            return publish
        odo.odom_pub.publish = capture('/robot/odometry', ekf.on_odometry)
        odo.tf_pub.publish = capture('/tf')
        det.landmarks_pub.publish = capture('/landmarks', ekf.on_landmarks)
        det.markers_pub.publish = capture('/landmarks/markers')
        det.processor.markers_wanted = lambda: True   # as with a viewer subscribed
        ekf.odom_pub.publish = capture('/robot/odometry_ekf')
        ekf.tf_pub.publish = capture('/tf')
        for m in bags.bag_messages(bag):
            if m.topic in ('/tf', '/tf_static'):
                msg = deserialize_message(m.raw, TFMessage)
                for node in (det, ekf):
                    node.tf.store(msg, m.topic == '/tf_static')
            elif m.topic == '/robot/encoders':
                odo.on_encoders(deserialize_message(m.raw, MultiEncoderTicks))
            elif m.topic == '/robot/front_laser/scan':
                det.on_scan(deserialize_message(m.raw, LaserScan))
        for node in (odo, det, ekf):
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)

    # rmw leaves CDR padding bytes uninitialised, so the messages are compared field by field
    # (rclpy's ==, exact floats) after deserializing both with rclpy.
    types = {'/robot/odometry': Odometry, '/landmarks': LandmarkArray,
             '/landmarks/markers': MarkerArray, '/robot/odometry_ekf': Odometry, '/tf': TFMessage}

    def decoded(topic, raws):
        return [deserialize_message(raw, types[topic]) for raw in raws]
    for topic in ('/robot/odometry', '/landmarks', '/landmarks/markers', '/robot/odometry_ekf'):
        assert len(published[topic]) > 10, topic
        assert decoded(topic, published[topic]) == decoded(topic, replayed[topic]), topic
    new_tf = [msg for msg in decoded('/tf', replayed['/tf'])
              if all(t.child_frame_id in ('base_link', 'base_link_ekf') for t in msg.transforms)]
    assert decoded('/tf', published['/tf']) == new_tf and len(new_tf) == 2 * STEPS
