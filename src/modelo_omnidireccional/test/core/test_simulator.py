"""Simulator: timing, motors, encoders, slip statistics, determinism and faults."""
import math
from dataclasses import replace

import numpy as np
import pytest

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import between
from modelo_omnidireccional.core.kinematics import (MecanumGeometry, forward_kinematics,
                                                    inverse_kinematics)
from modelo_omnidireccional.sim import (EncoderGlitch, FaultConfig, Kick, LidarConfig,
                                                   MotorConfig, SimConfig, Simulator, SlipConfig,
                                                   World, angles_to_ticks, slipped_increments,
                                                   wrap_int32)

GEOMETRY = MecanumGeometry()
TICK = GEOMETRY.radians_per_tick      # [rad]
R, L = GEOMETRY.wheel_radius, GEOMETRY.lever
NO_LIDAR = LidarConfig(enabled=False)
ROOM = World(posts=(), walls=((-3, -3, 3, -3), (3, -3, 3, 3), (3, 3, -3, 3), (-3, 3, -3, -3)))


def ideal_config(**changes) -> SimConfig:
    """No slip, no LiDAR (fast), start at the map origin unless changed."""
    base = SimConfig(slip=SlipConfig(enabled=False), lidar=NO_LIDAR)
    return replace(base, **changes)


def drive(sim, twist_at, until):
    """Run to `until` [s], re-sending IK(twist_at(t)) at every encoder reading (20 Hz) as the
    odometry node would; returns the StepOutputs."""
    outputs = []
    sim.set_wheel_commands(inverse_kinematics(GEOMETRY, twist_at(sim.time)))
    for out in sim.run_until(until):
        outputs.append(out)
        if out.encoders is not None:
            sim.set_wheel_commands(inverse_kinematics(GEOMETRY, twist_at(out.time)))
    return outputs


def exact_se2_step(pose, d):
    """Reference integrator: pose after body increment d = (dx, dy, dth) at constant twist."""
    x, y, th = pose
    dx, dy, dth = d
    if abs(dth) < 1e-9:
        a, b = 1.0 - dth * dth / 6.0, dth / 2.0
    else:
        a, b = math.sin(dth) / dth, (1.0 - math.cos(dth)) / dth
    lx, ly = a * dx - b * dy, b * dx + a * dy
    return (x + math.cos(th) * lx - math.sin(th) * ly,
            y + math.sin(th) * lx + math.cos(th) * ly, th + dth)


def chi2_bounds(dof: int, z: float = 3.29):
    """Two-sided ~99.9 % bounds of chi2(dof)/dof (Wilson-Hilferty approximation)."""
    k = 2.0 / (9.0 * dof)
    return tuple((1.0 - k + s * z * math.sqrt(k)) ** 3 for s in (-1.0, 1.0))


# ------------------------------------------------------------------ timing and frames
def test_steps_and_sensor_stamps_are_exact():
    sim = Simulator()   # the default world: 200 Hz physics, 20 Hz encoders, 10 Hz LiDAR
    outputs = list(sim.run_until(2.0))
    assert len(outputs) == 400
    for n, out in enumerate(outputs, start=1):
        assert out.time == n / 200.0 and out.ground_truth.stamp == out.time
        assert (out.encoders is not None) == (n % 10 == 0)
        assert (out.scan is not None) == (n % 20 == 0)
    stamps = [o.encoders.stamp for o in outputs if o.encoders is not None]
    assert stamps == [k / 20.0 for k in range(1, 41)]
    np.testing.assert_allclose(stamps, 0.05 * np.arange(1, 41), rtol=0, atol=1e-15)
    assert [o.scan.stamp for o in outputs if o.scan is not None] == [k / 10 for k in range(1, 21)]
    assert sim.time == 2.0 and sim.step_count == 400


def test_initial_state_and_frames():
    sim = Simulator()
    np.testing.assert_allclose(sim.pose, [-2.0, 2.0, math.pi / 2.0], atol=1e-15)
    np.testing.assert_array_equal(sim.pose_odom, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(sim.map_to_odom, [-2.0, 2.0, math.pi / 2.0], atol=1e-15)
    np.testing.assert_array_equal(sim.laser_pose, [0.2736, 0.0, 0.0])
    assert sim.posts.shape == (16, 2) and np.all(sim.post_diameters == 0.1)
    gt = sim.ground_truth()
    np.testing.assert_array_equal(gt.wheel_speeds, 0.0)
    # pose_odom is between(map->odom, pose_map) while the robot moves too.
    outputs = drive(sim, lambda t: (0.3, 0.1, 0.4), 1.0)
    for out in outputs[::37]:
        gt = out.ground_truth
        np.testing.assert_allclose(gt.pose_odom, between(sim.map_to_odom, gt.pose_map),
                                   atol=1e-14)


# ------------------------------------------------------------------ motors
def test_wheel_speed_is_the_exact_first_order_lag_without_acceleration_limit():
    motors = MotorConfig(max_acceleration=math.inf)
    sim = Simulator(ideal_config(motors=motors))
    command = np.array([5.0, -3.0, 2.0, 0.0])
    sim.set_wheel_commands(command)
    outputs = list(sim.run_until(0.4))
    t = np.array([o.time for o in outputs])[:, None]
    speeds = np.array([o.ground_truth.wheel_speeds for o in outputs])
    tau = motors.time_constant
    np.testing.assert_allclose(speeds, command * (1.0 - np.exp(-t / tau)), rtol=0, atol=1e-12)
    # Angles: the integral u (t - tau (1 - e^{-t/tau})), to the trapezoid's error bound
    # dt^2 / 12 * integral |w''| dt <= dt^2 / 12 * |u| / tau.
    angles = np.array([o.ground_truth.wheel_angles for o in outputs])
    exact = command * (t - tau * (1.0 - np.exp(-t / tau)))
    bound = sim.dt ** 2 / 12.0 * np.abs(command) / tau + 1e-12
    assert np.all(np.abs(angles - exact) <= bound)


def test_acceleration_limit_caps_the_speed_change_per_step():
    sim = Simulator(ideal_config(motors=MotorConfig(max_acceleration=50.0)))
    sim.set_wheel_commands([10.0, 10.0, -10.0, 0.0])
    speeds = np.array([o.ground_truth.wheel_speeds for o in sim.run_until(0.45)])
    steps = np.abs(np.diff(np.vstack([np.zeros(4), speeds]), axis=0))
    assert np.all(steps <= 50.0 * sim.dt + 1e-12)
    # While the lag asks for more than the limit, the speed is a ramp of exactly 50 rad/s^2.
    np.testing.assert_allclose(speeds[:20, 0], 50.0 * sim.dt * np.arange(1, 21), atol=1e-12)
    # Then the lag takes over: from 7.37 rad/s at 0.15 s, 2.63 * e^{-0.3/0.05} = 6e-3 short.
    assert speeds[-1, 0] == pytest.approx(10.0, abs=1e-2)
    assert speeds[-1, 3] == 0.0


def test_seed_infeasible_command_saturates_at_10_4_and_moves_at_0_26_m_s():
    # IK of (-0.5, -0.5, 0) asks 20 rad/s of FR and RL; the motors give 10.4 (slip off).
    wheels = inverse_kinematics(GEOMETRY, (-0.5, -0.5, 0.0))
    np.testing.assert_allclose(wheels, [0.0, -20.0, -20.0, 0.0], atol=1e-12)
    sim = Simulator(ideal_config(initial_pose=(-2.0, 2.0, math.pi / 2.0)))
    outputs = drive(sim, lambda t: (-0.5, -0.5, 0.0), 4.0)
    speeds = np.array([o.ground_truth.wheel_speeds for o in outputs])
    assert np.max(np.abs(speeds)) <= 10.4
    late = [o for o in outputs if o.time >= 2.0]
    np.testing.assert_allclose(late[-1].ground_truth.wheel_speeds, [0.0, -10.4, -10.4, 0.0],
                               atol=1e-9)
    np.testing.assert_allclose(late[-1].ground_truth.twist_body, [-0.26, -0.26, 0.0], atol=1e-9)
    # Ground truth moves 0.26 m/s on each axis of odom (= body axes here: no rotation)...
    (x0, y0, th0), (x1, y1, th1) = late[0].ground_truth.pose_odom, late[-1].ground_truth.pose_odom
    elapsed = late[-1].time - late[0].time
    assert ((x1 - x0) / elapsed, (y1 - y0) / elapsed) == pytest.approx((-0.26, -0.26), abs=1e-9)
    assert th1 == pytest.approx(0.0, abs=1e-12)
    # ... and in map the robot faces +y, so it moves along (+x, -y).
    (mx0, my0, _), (mx1, my1, _) = late[0].ground_truth.pose_map, late[-1].ground_truth.pose_map
    assert ((mx1 - mx0) / elapsed, (my1 - my0) / elapsed) == pytest.approx((0.26, -0.26), abs=1e-9)


def test_command_older_than_the_timeout_counts_as_zero():
    sim = Simulator(ideal_config())
    sim.set_wheel_commands([5.0, 5.0, 5.0, 5.0])
    outputs = {round(o.time, 6): o for o in sim.run_until(1.5)}
    np.testing.assert_allclose(outputs[0.5].ground_truth.wheel_speeds, 5.0, atol=1e-3)
    assert np.all(outputs[0.51].ground_truth.wheel_speeds < outputs[0.5].ground_truth.wheel_speeds)
    assert np.all(np.abs(outputs[1.5].ground_truth.wheel_speeds) < 1e-6)
    # A command stamped long ago is accepted but acts as zero at once.
    result = sim.set_wheel_commands([5.0] * 4, stamp=sim.time - 1.0)
    assert result.accepted and 'stale' in result.reason
    list(sim.run_until(2.0))
    assert np.all(np.abs(sim.wheel_speeds) < 1e-6)
    # A future stamp is taken as now: the watchdog still stops the wheels.
    assert sim.set_wheel_commands([5.0] * 4, stamp=sim.time + 100.0).accepted
    list(sim.run_until(3.5))
    assert np.all(np.abs(sim.wheel_speeds) < 1e-6)


def test_one_wheel_commands_and_bad_commands():
    sim = Simulator(ideal_config())
    assert sim.set_wheel_command(1, 3.0).accepted
    list(sim.run_until(0.45))
    speeds = sim.wheel_speeds
    assert speeds[1] == pytest.approx(3.0, abs=1e-3) and np.all(speeds[[0, 2, 3]] == 0.0)
    before = sim.wheel_speeds
    for bad in ([math.nan, 0, 0, 0], [math.inf, 0, 0, 0], [1, 2, 3], 'fast', None, [[1, 2, 3, 4]]):
        result = sim.set_wheel_commands(bad)
        assert not result.accepted and result.reason
    for wheel, speed in ((4, 1.0), (-1, 1.0), (True, 1.0), (0, math.nan), (0, '1')):
        assert not sim.set_wheel_command(wheel, speed).accepted
    assert not sim.set_wheel_commands([1, 1, 1, 1], stamp=math.nan).accepted
    sim.step()   # the rejected requests left the FR command in force
    np.testing.assert_allclose(sim.wheel_speeds, before, atol=1e-3)
    assert np.all(np.isfinite(sim.pose))
    assert sim.kick(math.nan, 0.0, 0.0).accepted is False
    assert np.all(np.isfinite(sim.pose))


# ------------------------------------------------------------------ encoders and odometry
def test_encoder_ticks_are_the_floor_of_the_true_angles():
    sim = Simulator(ideal_config())
    outputs = drive(sim, lambda t: (0.3, -0.2, 0.7) if t < 1.0 else (-0.4, 0.1, -0.5), 2.0)
    readings = [o for o in outputs if o.encoders is not None]
    for out in readings:
        assert out.encoders.ticks.dtype == np.int32 and out.encoders.ticks.shape == (4,)
        expected = np.floor(out.ground_truth.wheel_angles / (2.0 * math.pi / 500.0))
        np.testing.assert_array_equal(out.encoders.ticks, expected)
    # Forward is positive: driving straight ahead, every count grows.
    sim = Simulator(ideal_config())
    ticks = [o.encoders.ticks for o in drive(sim, lambda t: (0.2, 0.0, 0.0), 1.0)
             if o.encoders is not None]
    assert np.all(np.diff(np.array(ticks), axis=0) >= 0) and np.all(ticks[-1] > 0)


def test_int32_wrapping_and_tick_floor():
    np.testing.assert_array_equal(wrap_int32([2 ** 31, -2 ** 31 - 1, 2 ** 32 + 5, -7]),
                                  [-2 ** 31, 2 ** 31 - 1, 5, -7])
    np.testing.assert_array_equal(angles_to_ticks([-1e-9, 0.0, TICK, 2.5 * TICK], TICK),
                                  [-1, 0, 1, 2])
    # Through the simulator: a permanent glitch past the int32 range wraps like hardware.
    faults = FaultConfig(encoder_glitches=(EncoderGlitch(0.0, 3, 2 ** 31 - 1, True),))
    sim = Simulator(ideal_config(faults=faults))
    sim.set_wheel_commands([0.0, 0.0, 0.0, 1.0])
    readings = [o for o in sim.run_until(0.5) if o.encoders is not None]
    for out in readings:
        count = math.floor(out.ground_truth.wheel_angles[3] / TICK)
        assert count >= 1   # so 2^31 - 1 + count has left the int32 range ...
        assert out.encoders.ticks[3] == 2 ** 31 - 1 + count - 2 ** 32   # ... and wrapped


def _integrate(readings, angles_of):
    pose, previous = (0.0, 0.0, 0.0), np.zeros(4)   # encoders start at 0 with the robot at odom 0
    errors = []
    for out in readings:
        current = angles_of(out)
        pose = exact_se2_step(pose, forward_kinematics(GEOMETRY, current - previous))
        previous = current
        gt = out.ground_truth.pose_odom
        errors.append((math.hypot(pose[0] - gt[0], pose[1] - gt[1]),
                       abs(math.remainder(pose[2] - gt[2], 2.0 * math.pi))))
    return np.array(errors)


def test_odometry_from_the_encoders_matches_ground_truth_to_quantisation():
    plan = [(0.0, (0.3, 0.0, 0.0)), (2.0, (0.0, 0.2, 0.5)), (4.0, (-0.2, 0.1, -0.8)),
            (6.0, (0.1, -0.25, 0.3)), (8.0, (0.0, 0.0, 0.0))]
    sim = Simulator(ideal_config())
    outputs = drive(sim, lambda t: [v for t0, v in plan if t >= t0 - 1e-9][-1], 9.0)
    readings = [o for o in outputs if o.encoders is not None]
    path = sum(math.hypot(*(b.ground_truth.pose_odom[:2] - a.ground_truth.pose_odom[:2]))
               for a, b in zip(outputs, outputs[1:]))
    # With the true wheel angles, only the 20 Hz constant-twist assumption differs from the
    # 200 Hz ground truth, during the motors' transients: heading is linear in the angles
    # (exact), position within 0.2 mm (measured 0.09 mm over this 9 s run).
    exact = _integrate(readings, lambda o: o.ground_truth.wheel_angles)
    assert exact[:, 1].max() < 1e-12 and exact[:, 0].max() < 2e-4
    # With ticks, each wheel's total is within one tick: heading within r q / L, position
    # within sqrt(2) r q (translation) + (r q / L) * path (heading error acting along it).
    quantised = _integrate(readings, lambda o: o.encoders.ticks.astype(np.int64) * TICK)
    heading_bound = R * TICK / L
    assert quantised[:, 1].max() <= heading_bound + 1e-12
    assert quantised[:, 0].max() <= math.sqrt(2.0) * R * TICK + heading_bound * path + 2e-4


# ------------------------------------------------------------------ slip
def test_slip_model_variance_is_sigma_squared_t_and_zero_when_parked():
    config = SlipConfig()
    rng = np.random.default_rng(98)
    runs, steps, dt = 4000, 100, 0.005
    ideal = np.tile([0.002, -0.001, 0.004], (runs, steps, 1))
    moving = np.ones((runs, steps), dtype=bool)
    got = slipped_increments(config, ideal, moving, dt, rng.standard_normal((runs, steps, 3)))
    residual = got.sum(axis=1) - config.scales * ideal.sum(axis=1)   # (runs, 3)
    ratio = np.mean(residual ** 2, axis=0) / (config.sigmas ** 2 * steps * dt)
    low, high = chi2_bounds(runs)
    assert np.all((low < ratio) & (ratio < high)), ratio
    # Parked: exactly the scaled ideal motion (zero here), whatever the draws.
    parked = slipped_increments(config, np.zeros((5, 3)), np.zeros(5, dtype=bool), dt,
                                rng.standard_normal((5, 3)))
    np.testing.assert_array_equal(parked, 0.0)
    disabled = slipped_increments(SlipConfig(enabled=False), ideal[0], moving[0], dt,
                                  rng.standard_normal((steps, 3)))
    np.testing.assert_array_equal(disabled, ideal[0])


def test_slip_in_the_simulator_matches_scales_and_densities():
    # Three motions x 20 seeds x 4 s; per run, body-frame ground-truth increments between
    # encoder readings are summed and compared with odometry (forward kinematics of ticks).
    # Pure motions only: translating while turning, summed body-frame increments pick up a
    # curvature term (dtheta/2 x step, ~ sigma here) that is not slip.
    slip, duration, runs = SlipConfig(), 4.0, 20
    motions = {0: (0.5, 0.0, 0.0), 1: (0.0, 0.4, 0.0), 2: (0.0, 0.0, 1.0)}
    residuals = []
    for axis, twist in motions.items():
        ratios = []
        for seed in range(runs):
            # Distinct seeds per motion: the same seed would replay the same slip noise.
            sim = Simulator(SimConfig(lidar=NO_LIDAR, initial_pose=(0.0, 0.0, 0.0)),
                            seed=100 * axis + seed)
            outputs = drive(sim, lambda t: twist, duration)
            readings = [o for o in outputs if o.encoders is not None]
            poses = [np.zeros(3)] + [o.ground_truth.pose_odom for o in readings]
            truth = np.sum([between(a, b) for a, b in zip(poses, poses[1:])], axis=0)
            odometry = forward_kinematics(GEOMETRY, readings[-1].encoders.ticks * TICK)
            ratios.append(truth[axis] / odometry[axis])
            nominal = slip.scales * forward_kinematics(GEOMETRY,
                                                       readings[-1].ground_truth.wheel_angles)
            residuals.append(truth - nominal)
        ratios = np.array(ratios)
        # Mean ratio = the scale factor, within 4 standard errors of the run-to-run spread
        # plus the one-tick quantisation of odometry (r q / distance < 1e-3).
        tolerance = 4.0 * ratios.std(ddof=1) / math.sqrt(runs) + 1e-3
        assert abs(ratios.mean() - slip.scales[axis]) < tolerance, (axis, ratios.mean())
    # The random part: the wheels turn from the first physics step on, so for all of it.
    residuals = np.array(residuals)
    moving_time = duration
    variance_ratio = np.mean(residuals ** 2, axis=0) / (slip.sigmas ** 2 * moving_time)
    low, high = chi2_bounds(len(residuals))
    assert np.all((low < variance_ratio) & (variance_ratio < high)), variance_ratio


def test_parked_robot_does_not_wander():
    sim = Simulator(SimConfig(lidar=NO_LIDAR))
    start = sim.pose
    list(sim.run_until(5.0))
    np.testing.assert_array_equal(sim.pose, start)
    # After driving, once the wheels have stopped (watchdog), the pose stays put.
    drive(sim, lambda t: (0.3, 0.2, 0.5) if t < 6.0 else (0.0, 0.0, 0.0), 7.0)
    stopped = sim.pose
    list(sim.run_until(12.0))
    assert np.max(np.abs(sim.pose - stopped)) < 1e-6


# ------------------------------------------------------------------ determinism
def _record(sim, until, rng_seed=5):
    rng = np.random.default_rng(rng_seed)
    poses, ticks, scans = [], [], []
    for out in sim.run_until(until):
        if out.encoders is not None:
            sim.set_wheel_commands(rng.uniform(-8.0, 8.0, 4))
            ticks.append(out.encoders.ticks)
        if out.scan is not None:
            scans.append(out.scan.ranges)
        poses.append(out.ground_truth.pose_map)
    return np.array(poses), np.array(ticks), np.array(scans)


def test_same_seed_same_commands_is_bit_identical_and_seeds_differ():
    config = replace(SimConfig(), faults=FaultConfig(nan_fraction=0.05, spurious_fraction=0.02))
    a = _record(Simulator(config, seed=11), 3.0)
    b = _record(Simulator(config, seed=11), 3.0)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)   # NaNs compare equal position by position
    c = _record(Simulator(config, seed=12), 3.0)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[2], c[2], equal_nan=True)
    np.testing.assert_array_equal(a[1], c[1])   # the wheels depend on the commands only


def test_fault_knobs_do_not_change_the_trajectory_or_the_range_noise():
    clean = _record(Simulator(SimConfig(), seed=3), 2.0)
    faulty = _record(Simulator(replace(SimConfig(), faults=FaultConfig(nan_fraction=0.3)),
                               seed=3), 2.0)
    np.testing.assert_array_equal(clean[0], faulty[0])
    np.testing.assert_array_equal(clean[1], faulty[1])
    kept = ~np.isnan(faulty[2])
    np.testing.assert_array_equal(clean[2][kept], faulty[2][kept])


# ------------------------------------------------------------------ LiDAR in the simulator
def test_scan_fields_mount_and_noise_statistics():
    # Parked at the origin in a 6 m room, a post straight ahead of the laser at 2 m.
    world = replace(ROOM, posts=((0.2736 + 2.05, 0.0),), post_diameters=(0.1,))
    sim = Simulator(SimConfig(world=world, initial_pose=(0.0, 0.0, 0.0)), seed=4)
    true = sim.true_ranges()
    assert true[341] == pytest.approx(2.0, abs=1e-9)   # middle beam, mount offset 0.2736 m
    # First beam, -120 deg: meets the wall y = -3 at 3 / sin(60 deg), x = 0.2736 - 1.73 m.
    assert true[0] == pytest.approx(3.0 / math.sin(math.radians(60.0)), abs=1e-9)
    assert np.all(np.isfinite(true))   # the room closes every beam
    scans = [o.scan for o in sim.run_until(2.0) if o.scan is not None]
    scan = scans[0]
    assert scan.ranges.dtype == np.float32 and scan.ranges.shape == (683,)
    assert scan.angle_min == pytest.approx(-2.0 * math.pi / 3.0)
    assert scan.angle_max == pytest.approx(scan.angle_min + 682 * scan.angle_increment)
    assert scan.angle_increment == pytest.approx(math.radians(240.0) / 682)
    assert (scan.time_increment, scan.scan_time) == (0.0, pytest.approx(0.1))
    assert (scan.range_min, scan.range_max) == (0.02, 5.6)
    residual = np.array([s.ranges for s in scans], dtype=float) - true
    n = residual.size
    assert abs(residual.mean()) < 4.0 * 0.01 / math.sqrt(n)
    low, high = chi2_bounds(n)
    assert low < np.mean(residual ** 2) / 0.01 ** 2 < high


def test_scan_sees_a_known_post_from_the_start_pose():
    sim = Simulator(replace(SimConfig(), lidar=LidarConfig(range_noise_std=0.0)))
    x, y, yaw = sim.pose
    laser = np.array([x + 0.2736 * math.cos(yaw), y + 0.2736 * math.sin(yaw)])
    relative = sim.posts - laser
    bearings = np.arctan2(relative[:, 1], relative[:, 0]) - yaw
    index = int(np.argmin(np.abs(bearings)))   # the post most nearly straight ahead
    beam = int(round((bearings[index] + 2.0 * math.pi / 3.0) / (math.radians(240.0) / 682)))
    ranges = sim.true_ranges()
    distance = np.linalg.norm(relative[index])
    assert distance - 0.05 - 1e-9 <= ranges[beam] <= distance + 0.05


# ------------------------------------------------------------------ faults
def _scans(config, until, seed=0):
    return [o for o in Simulator(config, seed=seed).run_until(until) if o.scan is not None]


def test_scan_dropout_interval_publishes_nothing_inside():
    faults = FaultConfig(scan_dropouts=((0.25, 0.55), (1.0, 1.0)))
    stamps = [o.scan.stamp for o in _scans(replace(SimConfig(), faults=faults), 1.5)]
    assert stamps == [0.1, 0.2, 0.6, 0.7, 0.8, 0.9, 1.1, 1.2, 1.3, 1.4, 1.5]


def test_nan_and_spurious_fractions():
    config = SimConfig(world=ROOM, initial_pose=(0.0, 0.0, 0.0),
                       faults=FaultConfig(nan_fraction=0.2, spurious_fraction=0.1,
                                          spurious_max_range=0.8))
    ranges = np.array([o.scan.ranges for o in _scans(config, 2.0)])
    n = ranges.size
    nan = np.isnan(ranges)
    assert abs(nan.mean() - 0.2) < 5.0 * math.sqrt(0.2 * 0.8 / n)
    # Walls are >= 2.7 m away, so a short range is a spurious return (NaN wins over them).
    short = ranges[~nan] <= 0.8
    expected = 0.1   # P(spurious | not NaN), draws independent
    assert abs(short.mean() - expected) < 5.0 * math.sqrt(expected * (1 - expected) / short.size)
    assert np.all(ranges[~nan][short] >= 0.02)


def test_latency_delays_delivery_and_keeps_the_stamp():
    base = _scans(SimConfig(), 2.0)
    for latency in (0.23, 0.1234):
        late = _scans(replace(SimConfig(), faults=FaultConfig(lidar_latency=latency)), 2.0)
        assert [o.scan.stamp for o in late] == [o.scan.stamp for o in base][:len(late)]
        for out in late:
            assert latency - 1e-9 <= out.time - out.scan.stamp < latency + 1.0 / 200.0
        by_stamp = {o.scan.stamp: o.scan.ranges for o in base}
        for out in late:
            np.testing.assert_array_equal(out.scan.ranges, by_stamp[out.scan.stamp])


def test_kick_moves_ground_truth_and_not_the_encoders():
    kick = Kick(time=1.0, dx=0.3, dy=-0.2, dyaw=0.1)
    config = SimConfig(lidar=NO_LIDAR)
    plain = drive(Simulator(config, seed=9), lambda t: (0.2, 0.1, 0.3), 2.0)
    kicked = drive(Simulator(replace(config, faults=FaultConfig(kicks=(kick,))), seed=9),
                   lambda t: (0.2, 0.1, 0.3), 2.0)
    for a, b in zip(plain, kicked):
        if a.encoders is not None:
            np.testing.assert_array_equal(a.encoders.ticks, b.encoders.ticks)
        if a.time < 1.0:
            np.testing.assert_array_equal(a.ground_truth.pose_map, b.ground_truth.pose_map)
    at_kick = [(a, b) for a, b in zip(plain, kicked) if a.time == 1.0]
    assert len(at_kick) == 1
    (a, b), = at_kick
    np.testing.assert_allclose(b.ground_truth.pose_map - a.ground_truth.pose_map,
                               [0.3, -0.2, 0.1], atol=1e-12)
    assert not np.allclose(plain[-1].ground_truth.pose_map, kicked[-1].ground_truth.pose_map)
    # At run time, kick() acts at once.
    sim = Simulator(config)
    before = sim.pose
    assert sim.kick(0.0, 0.5, -0.2).accepted
    np.testing.assert_allclose(sim.pose - before, [0.0, 0.5, -0.2], atol=1e-12)


def test_encoder_glitches_transient_and_permanent():
    faults = FaultConfig(encoder_glitches=(EncoderGlitch(0.5, 2, 10000),
                                           EncoderGlitch(0.98, 0, -5000, permanent=True)))
    config = ideal_config()
    clean = drive(Simulator(config), lambda t: (0.2, 0.0, 0.1), 1.5)
    glitched = drive(Simulator(replace(config, faults=faults)), lambda t: (0.2, 0.0, 0.1), 1.5)
    for a, b in zip(clean, glitched):
        if a.encoders is None:
            continue
        offset = np.zeros(4, dtype=np.int64)
        if a.encoders.stamp == 0.5:
            offset[2] = 10000               # that message only
        if a.encoders.stamp >= 1.0:          # first reading at or after 0.98 s, and on
            offset[0] = -5000
        np.testing.assert_array_equal(b.encoders.ticks.astype(np.int64) - a.encoders.ticks,
                                      offset)
    sim = Simulator(config)
    assert sim.inject_encoder_glitch(1, 777).accepted
    assert not sim.inject_encoder_glitch(7, 1).accepted
    first, second = [o.encoders.ticks for o in sim.run_until(0.1) if o.encoders is not None]
    assert (first[1], second[1]) == (777, 0)


def test_encoder_dropouts_and_run_time_fault_changes():
    faults = FaultConfig(encoder_dropouts=((0.5, 1.0),))
    sim = Simulator(replace(SimConfig(), faults=faults))
    outputs = list(sim.run_until(1.2))
    stamps = [o.encoders.stamp for o in outputs if o.encoders is not None]
    assert 0.45 in stamps and 1.05 in stamps and not [s for s in stamps if 0.5 <= s <= 1.0]
    sim.update_faults(nan_fraction=1.0)
    assert sim.faults.nan_fraction == 1.0
    scans = [o.scan for o in sim.run_until(1.6) if o.scan is not None]
    assert scans and all(np.all(np.isnan(s.ranges)) for s in scans)
    with pytest.raises(ConfigError, match='spurious_max_range'):
        sim.update_faults(spurious_fraction=0.1, spurious_max_range=10.0)
    # Events set at run time in the past are ignored; future ones fire.
    sim.set_faults(FaultConfig(kicks=(Kick(0.5, dx=1.0), Kick(2.0, dy=1.0))))
    before = sim.pose
    list(sim.run_until(2.0))
    assert sim.pose[1] - before[1] == pytest.approx(1.0, abs=1e-9)
    assert sim.pose[0] == pytest.approx(before[0], abs=1e-9)
