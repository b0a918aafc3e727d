"""The in-process pipeline: configuration, wiring (against a hand-wired reference written from
the nodes' descriptions), frames, timing of control and sensors, determinism, replay."""
import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from modelo_omnidireccional.core.control import FollowerConfig
from modelo_omnidireccional.core.detector import PostDetector
from modelo_omnidireccional.core.ekf import EkfConfig
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import (between, compose, quaternion_to_yaw,
                                                  yaw_to_quaternion)
from modelo_omnidireccional.core.kinematics import MecanumGeometry, feasible_wheel_speeds
from modelo_omnidireccional.core.ekf.localization import Localization
from modelo_omnidireccional.core.odometry import WheelOdometry
from modelo_omnidireccional.offline.pipeline import (EstimatorSpec, Pipeline, PipelineConfig,
                                                  replay_estimator, run_pipeline)
from modelo_omnidireccional.sim import (FaultConfig, MotorConfig, SimConfig,
                                                   Simulator, SlipConfig)
from modelo_omnidireccional.core.trajectory import SquareConfig
from modelo_omnidireccional.nodelogic.messages import split_seconds, stamp_to_seconds

# A few seconds with a turn, a sideways leg and one twist beyond the motor limit.
SCHEDULE = ((0.0, 0.2, 0.0, 0.3), (1.0, 0.0, 0.25, -0.2), (2.0, -0.5, -0.5, 0.0),
            (3.0, 0.1, 0.1, 0.1))
IDEAL = SimConfig(slip=SlipConfig(enabled=False),
                  motors=MotorConfig(time_constant=0.0, max_acceleration=math.inf))


def schedule_config(**changes):
    values = dict(seed=3, control='schedule', twist_schedule=SCHEDULE, duration=4.0)
    values.update(changes)
    return PipelineConfig(**values)


@pytest.mark.parametrize('changes, field', [
    (dict(control='joystick'), 'control'),
    (dict(pose_source='gps'), 'pose_source'),
    (dict(control_rate=30.0), 'control_rate'),        # 200 Hz physics / 30 Hz is not whole
    (dict(control_rate=0.0), 'control_rate'),
    (dict(duration=-1.0), 'duration'),
    (dict(duration=math.inf), 'duration'),
    (dict(max_wheel_speed=0.0), 'max_wheel_speed'),
    (dict(seed=-2), 'seed'),
    (dict(twist_schedule=((0.5, 0.1, 0.0, 0.0),)), 'twist_schedule'),
    (dict(twist_schedule=((0.0, 0.1, 0.0),)), 'twist_schedule'),
    (dict(twist_schedule=((0.0, 0, 0, 0), (0.0, 1, 0, 0))), 'twist_schedule'),
    (dict(twist_schedule=((0.0, math.nan, 0, 0),)), 'twist_schedule'),
    (dict(ekf_initial_pose=(0.0, 0.0)), 'ekf_initial_pose'),
    (dict(extra_estimators=(EstimatorSpec('a'), EstimatorSpec('a'))), 'extra_estimators'),
    (dict(extra_estimators=('seed',)), 'extra_estimators'),
    (dict(ekf='seed'), 'ekf'),
    (dict(stop_when_done=1), 'stop_when_done'),
])
def test_invalid_configuration_is_refused_in_one_line_naming_the_field(changes, field):
    with pytest.raises(ConfigError) as error:
        PipelineConfig(**changes)
    message = str(error.value)
    assert field in message and '\n' not in message


def test_an_estimator_may_not_take_the_primary_name():
    with pytest.raises(ConfigError, match='name'):
        EstimatorSpec('ekf')
    with pytest.raises(ConfigError, match='initial_pose'):
        EstimatorSpec('origin', initial_pose=(0.0, math.nan, 0.0))


def _as_message(value: float, kind: str = 'float64') -> float:
    """What a value is once it has been through a message field."""
    return float(np.float32(value)) if kind == 'float32' else value


def _yaw_through_quaternion(theta: float) -> float:
    return quaternion_to_yaw(*yaw_to_quaternion(theta))


def _stamp(seconds: float) -> float:
    return stamp_to_seconds(SimpleNamespace(**dict(zip(('sec', 'nanosec'),
                                                       split_seconds(seconds)))))


def reference_run(config: PipelineConfig):
    """The system wired by hand from the nodes' descriptions and the lock-step order of an
    instant: the timers (omni_odometry_node's command timer, a driver's Twist at 20 Hz: IK
    scaled to the motor limit), then the encoder reading (odometry on header stamps,
    published from the second reading; the EKF, started at map -> odom (+) the first
    odometry pose, takes it through the message: its stamp and its yaw through a
    quaternion), then the scan (its float32 fields; laser_detector_node's float32
    landmarks)."""
    sim = Simulator(config.sim, seed=config.seed)
    node_defaults = Pipeline(config).ekf_processor.config
    geometry = MecanumGeometry()
    odometry = WheelOdometry()
    detector = PostDetector()
    localizer = None
    rows = dict(t=[], truth=[], odom=[], twist=[], ekf=[], cov=[], command=[], wheels=[])
    landmarks = []
    command, wheels = np.zeros(3), np.zeros(4)
    map_to_odom = np.array(sim.map_to_odom)
    map_to_odom[2] = _yaw_through_quaternion(map_to_odom[2])   # as /tf_static carries it

    def tick(now):
        nonlocal command, wheels
        command = np.array([row[1:] for row in config.twist_schedule if row[0] <= now + 1e-9][-1])
        wheels = feasible_wheel_speeds(geometry, command, 10.4).wheel_speeds
        sim.set_wheel_commands(wheels)

    while sim.time < config.duration - 1e-9:
        out = sim.step()
        before = command.copy(), wheels.copy()
        if sim.step_count % 10 == 0:
            tick(sim.time)
        published = False
        if out.encoders is not None:
            update = odometry.update(out.encoders.ticks, _stamp(out.encoders.stamp))
            if update.accepted and not update.initialised:
                stamp = update.stamp
                pose = np.array([update.pose[0], update.pose[1],
                                 _yaw_through_quaternion(update.pose[2])])
                if localizer is None:
                    # The estimator ekf_node runs with its default parameters (the global
                    # layer, started at the known pose).
                    localizer = Localization(EkfConfig(), sim.posts, node_defaults.localizer,
                                             compose(map_to_odom, pose))
                localizer.on_odometry(stamp, pose, update.twist)
                published = True
                for key, value in (('t', stamp), ('truth', out.ground_truth.pose_map),
                                   ('odom', pose), ('twist', update.twist),
                                   ('command', before[0]), ('wheels', before[1])):
                    rows[key].append(value)
        if out.scan is not None:
            scan = out.scan
            laser = tuple(float(v) for v in sim.laser_pose)
            found = detector.detect(np.asarray(scan.ranges, dtype=float),
                                    _as_message(scan.angle_min, 'float32'),
                                    _as_message(scan.angle_increment, 'float32'),
                                    _as_message(scan.range_min, 'float32'),
                                    _as_message(scan.range_max, 'float32'), laser).detections
            z = np.array([[np.float32(d.range), np.float32(d.bearing)] for d in found],
                         dtype=float).reshape(-1, 2)
            landmarks.append(z)
            if localizer is not None:
                localizer.on_landmarks(_stamp(scan.stamp), z)
        if published:
            rows['ekf'].append(localizer.estimate.pose)
            rows['cov'].append(localizer.estimate.covariance)
    return {key: np.array(value) for key, value in rows.items()}, landmarks


def test_the_pipeline_is_wired_like_the_nodes():
    config = schedule_config()
    trace = run_pipeline(config)
    reference, landmarks = reference_run(config)
    np.testing.assert_array_equal(trace.t, reference['t'])
    for mine, theirs in ((trace.truth, 'truth'), (trace.odom_pose, 'odom'),
                         (trace.odom_twist, 'twist'), (trace.ekf.pose, 'ekf'),
                         (trace.ekf.covariance, 'cov'), (trace.command, 'command'),
                         (trace.wheel_command, 'wheels')):
        np.testing.assert_array_equal(mine, reference[theirs])
    assert len(trace.landmarks) == len(landmarks) == 40
    for mine, theirs in zip(trace.landmarks, landmarks):
        np.testing.assert_array_equal(mine, theirs)
    assert trace.ekf.nis.size > 100     # the EKF did use the posts


def test_runs_are_deterministic_from_the_seed():
    first, second = run_pipeline(schedule_config()), run_pipeline(schedule_config())
    other = run_pipeline(schedule_config(seed=4))
    for name in ('t', 'truth', 'odom_pose', 'scan_detections'):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    np.testing.assert_array_equal(first.ekf.covariance, second.ekf.covariance)
    np.testing.assert_array_equal(first.ekf.nis, second.ekf.nis)
    assert not np.array_equal(first.truth, other.truth)   # the slip noise differs


def test_frames_start_pose_and_odometry_in_map():
    trace = run_pipeline(schedule_config())
    for row in (0, 17, len(trace.t) - 1):
        np.testing.assert_allclose(trace.odom_map[row],
                                   compose(trace.map_to_odom, trace.odom_pose[row]), atol=1e-15)
    np.testing.assert_array_equal(trace.map_to_odom, (-2.0, 2.0, math.pi / 2))
    # The EKF starts at map->odom (+) the first published odometry pose, 0.1 s in.
    np.testing.assert_array_equal(trace.ekf.initial_pose, trace.odom_map[0])
    assert trace.t[0] == pytest.approx(0.1)
    assert np.hypot(*(trace.ekf.initial_pose[:2] - (-2.0, 2.0))) < 0.03


def test_without_slip_odometry_follows_the_truth_to_a_tick():
    """Ideal motors and rolling: from the first published row on, odometry moves like the
    truth up to the encoders' quantisation (0.63 mm of rolling per tick). Nothing moves
    before the first reading: the driver's timer first fires one period in (0.05 s), the
    instant of the first encoder reading, whose counts odometry takes as its reference."""
    trace = run_pipeline(schedule_config(sim=IDEAL, duration=3.0))
    per_tick = 0.05 * 2 * math.pi / 500
    for row in range(len(trace.t)):
        odometry = between(trace.odom_pose[0], trace.odom_pose[row])
        truth = between(trace.truth[0], trace.truth[row])
        assert np.hypot(*(odometry[:2] - truth[:2])) < 3 * per_tick
        assert abs(odometry[2] - truth[2]) < 3 * per_tick / 0.35
    first_offset = np.hypot(*(trace.odom_map[0, :2] - trace.truth[0, :2]))
    assert first_offset < per_tick
    assert np.all(trace.wheel_command[0] != 0.0)


def test_an_infeasible_twist_is_scaled_as_a_whole_like_the_seeds_experiment():
    """(-0.5, -0.5, 0) asks 20 rad/s of two wheels: scaled by 10.4/20, the robot moves at
    0.26 m/s on each axis (platform notes), on the commanded diagonal."""
    trace = run_pipeline(schedule_config(sim=IDEAL, twist_schedule=((0.0, -0.5, -0.5, 0.0),),
                                         duration=2.0))
    np.testing.assert_allclose(trace.command_scale, 10.4 / 20.0)
    assert np.max(np.abs(trace.wheel_command)) == pytest.approx(10.4)
    np.testing.assert_allclose(trace.wheel_command[0],
                               feasible_wheel_speeds(MecanumGeometry(), (-0.5, -0.5, 0), 10.4)
                               .wheel_speeds)
    steady = trace.t > 0.5
    np.testing.assert_allclose(trace.odom_twist[steady], [[-0.26, -0.26, 0.0]] * steady.sum(),
                               atol=0.005)


def test_the_schedule_switches_at_its_start_times():
    trace = run_pipeline(schedule_config())
    for t, expected in ((0.95, SCHEDULE[0]), (1.0, SCHEDULE[0]), (1.05, SCHEDULE[1]),
                        (2.5, SCHEDULE[2]), (3.95, SCHEDULE[3])):
        row = int(np.argmin(np.abs(trace.t - t)))
        # Row t holds the command that drove up to t: a switch at 1.0 shows from 1.05 on.
        np.testing.assert_array_equal(trace.command[row], expected[1:])


def test_the_follower_on_truth_completes_a_small_square_and_the_run_stops_there():
    square = SquareConfig(half_side=0.5, per_side=2)
    sim = dataclasses.replace(IDEAL, initial_pose=(-0.5, 0.5, 3 * math.pi / 4))
    trace = run_pipeline(PipelineConfig(seed=0, sim=sim, square=square, pose_source='truth',
                                        duration=60.0))
    assert trace.done and len(trace.reached_at) == trace.total_waypoints == 8
    assert trace.duration == pytest.approx(trace.finished_at)
    # The truth is there at t = 0; the follower's timer first fires one period in.
    assert trace.started_at == pytest.approx(0.05)
    assert trace.lap_time == pytest.approx(trace.finished_at - 0.05)
    assert np.all(np.diff(trace.reached) >= 0) and trace.reached[-1] >= 7
    np.testing.assert_array_equal(trace.feedback, trace.truth)


def test_without_a_pose_the_follower_holds_still():
    """On the EKF pose, nothing moves before the first published odometry (t = 0.1 s).
    At an instant timers run before the sensors' messages (as in lock-step), so the tick
    at 0.1 s still has no pose and the follower starts at the next one, 0.15 s."""
    pipeline = Pipeline(PipelineConfig(seed=0, duration=1.0))
    outputs = [pipeline.step() for _ in range(29)]
    assert outputs[-1].time == pytest.approx(0.145)
    assert np.all(outputs[-1].ground_truth.wheel_speeds == 0.0)
    assert not pipeline.follower.started
    trace = pipeline.trace()
    assert trace.t.size == 1 and np.all(trace.command == 0.0)
    pipeline.step()
    assert pipeline.follower.started and not pipeline.finished   # the tick at 0.15 s


def test_an_extra_estimator_sees_the_same_inputs_and_replay_reproduces_it():
    """With 30 ms of scan latency the localizer rewinds for every scan; an extra estimator
    (the plain filter) with the primary's configuration and an offline replay of the recorded
    inputs give the same trace exactly, within 1e-6 of the primary's (whose global layer
    associates with the learned sensor model). Another initial pose gives another trace."""
    sim = SimConfig(faults=FaultConfig(lidar_latency=0.03))
    extras = (EstimatorSpec('copy', EkfConfig()),
              EstimatorSpec('seed_origin', EkfConfig.seed(), initial_pose=(0.0, 0.0, 0.0)))
    trace = run_pipeline(schedule_config(sim=sim, extra_estimators=extras))
    np.testing.assert_allclose(trace.scan_delivered - trace.scan_t, 0.03, atol=1e-9)
    replayed = replay_estimator(trace, EkfConfig())
    seed_replayed = replay_estimator(trace, EkfConfig.seed(), initial_pose=(0.0, 0.0, 0.0))
    for other, reference in ((replayed, trace.estimates['copy']),
                             (seed_replayed, trace.estimates['seed_origin'])):
        np.testing.assert_array_equal(other.pose, reference.pose)
        np.testing.assert_array_equal(other.covariance, reference.covariance)
        np.testing.assert_array_equal(other.nis, reference.nis)
        np.testing.assert_array_equal(other.update_t, reference.update_t)
    copy = trace.estimates['copy']
    np.testing.assert_allclose(copy.pose, trace.ekf.pose, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(copy.update_t, trace.ekf.update_t)
    assert trace.ekf.nis.size > 100
    assert not np.allclose(trace.estimates['seed_origin'].pose, trace.ekf.pose)


def test_scans_before_the_first_odometry_are_detected_but_not_fed_to_the_ekf():
    sim = SimConfig(faults=FaultConfig(encoder_dropouts=((0.0, 0.5),)))
    trace = run_pipeline(schedule_config(sim=sim, duration=1.5))
    assert trace.t[0] == pytest.approx(0.6)       # 0.55 initialises, 0.6 is published
    assert trace.scan_t[0] == pytest.approx(0.1) and trace.scan_detections[0] > 0
    assert trace.ekf.update_t.min() == pytest.approx(0.6)


def test_landmarks_carry_the_messages_float32_precision():
    trace = run_pipeline(schedule_config(duration=1.0))
    values = np.concatenate(trace.landmarks)
    assert values.size and values.dtype == np.float64
    np.testing.assert_array_equal(values, values.astype(np.float32).astype(float))


def test_follower_gains_and_square_come_from_the_config():
    config = PipelineConfig(follower=FollowerConfig(kp_x=2.0), square=SquareConfig(per_side=5))
    pipeline = Pipeline(config)
    assert pipeline.follower.config.kp_x == 2.0 and len(pipeline.follower.waypoints) == 20
    assert pipeline.localizer() is None          # created at the first published odometry
    with pytest.raises(KeyError):
        pipeline.localizer('nope')
