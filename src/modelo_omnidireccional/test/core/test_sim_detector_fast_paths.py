"""The simulator's and the detector's fast paths give exactly what the plain forms give.

The rule: a fast path that changes results is a bug. Each fast path here is checked
bit for bit against the straightforward formulation it replaced (the dense ray cast, the
array motor and slip formulas, the one-array-per-axis Gauss-Newton fit), on seeded inputs
that include the edge cases (origin inside or on a circle, tangent beams, full and multiple
turns, saturated and stale commands, degenerate clusters). Closed-form behaviour of the
same code is covered by test_lidar.py, test_simulator.py and test_detector.py."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core import detector as detector_module
from modelo_omnidireccional.core.detector import DetectorConfig, PostDetector
from modelo_omnidireccional.core.kinematics import MecanumGeometry, forward_kinematics
from modelo_omnidireccional.sim import (LidarConfig, MotorConfig, Simulator,
                                                   SlipConfig, WheelMotors, cast_rays,
                                                   measured_ranges)
from modelo_omnidireccional.sim import lidar as lidar_module
from modelo_omnidireccional.sim.simulator import _forward_values
from modelo_omnidireccional.sim.slip import SlipModel


def dense_cast(monkeypatch, *args, **kwargs):
    """cast_rays with the beam windowing switched off: every beam against every circle."""
    with monkeypatch.context() as patch:
        patch.setattr(lidar_module, '_WINDOWED_MIN_BEAMS', 10 ** 12)
        return cast_rays(*args, **kwargs)


def random_scene(rng, trial):
    m = int(rng.integers(1, 40))
    circles = np.column_stack([rng.uniform(-6.0, 6.0, (m, 2)), 10 ** rng.uniform(-6, 0.3, m)])
    if trial % 5 == 0:   # the origin on, just inside, just outside or well inside a circle
        k = int(rng.integers(m))
        scale = rng.choice([1.0, 1.0 - 1e-12, 1.0 + 1e-12, 0.5, 1.0 + 1e-3])
        heading = rng.uniform(-math.pi, math.pi)
        origin = circles[k, :2] + circles[k, 2] * scale * np.array([math.cos(heading),
                                                                    math.sin(heading)])
    else:
        origin = rng.uniform(-6.0, 6.0, 2)
    n = int(rng.choice([32, 100, 683, 2880]))
    fov = rng.choice([math.radians(240.0), 2.0 * math.pi, 0.3, 4.0 * math.pi])
    angles = rng.uniform(-10.0, 10.0) - fov / 2.0 + fov / (n - 1) * np.arange(n)
    if trial % 7 == 0:   # one beam exactly along a tangent (off the even spacing)
        k = int(rng.integers(m))
        towards = circles[k, :2] - origin
        distance = math.hypot(*towards)
        if distance > circles[k, 2]:
            angles[n // 2] = math.atan2(towards[1], towards[0]) \
                + math.asin(circles[k, 2] / distance)
    segments = rng.uniform(-6.0, 6.0, (int(rng.integers(0, 3)), 4))
    max_range = float(rng.choice([math.inf, 5.6, 2.0]))
    return origin, angles, circles, (segments if len(segments) else None), max_range


def test_windowed_cast_equals_the_dense_cast_bit_for_bit(monkeypatch):
    rng = np.random.default_rng(2024)
    windowed = 0
    for trial in range(400):
        origin, angles, circles, segments, max_range = random_scene(rng, trial)
        ocx, ocy = origin[0] - circles[:, 0], origin[1] - circles[:, 1]
        outside = ocx * ocx + ocy * ocy - circles[:, 2] ** 2
        windowed += lidar_module._circle_candidates(angles, ocx, ocy, circles[:, 2],
                                                    outside) is not None
        fast = cast_rays(origin, angles, circles, segments, max_range, return_hits=True)
        dense = dense_cast(monkeypatch, origin, angles, circles, segments, max_range,
                           return_hits=True)
        np.testing.assert_array_equal(fast[0], dense[0], err_msg=f'trial {trial}')
        np.testing.assert_array_equal(fast[1], dense[1], err_msg=f'trial {trial}')
    assert windowed >= 300   # the windowed path is the one under test, not the fallback


def test_uneven_or_few_angles_take_the_dense_path(monkeypatch):
    rng = np.random.default_rng(7)
    circles = np.column_stack([rng.uniform(-3.0, 3.0, (16, 2)), np.full(16, 0.05)])
    ocx, ocy = -circles[:, 0], -circles[:, 1]
    outside = ocx * ocx + ocy * ocy - circles[:, 2] ** 2
    shuffled = rng.uniform(-math.pi, math.pi, 683)
    for angles in (shuffled, np.linspace(-1.0, 1.0, 10), np.linspace(1.0, -1.0, 683),
                   np.full(683, math.nan)):
        assert lidar_module._circle_candidates(angles, ocx, ocy, circles[:, 2], outside) is None
        np.testing.assert_array_equal(cast_rays((0.0, 0.0), angles, circles),
                                      dense_cast(monkeypatch, (0.0, 0.0), angles, circles))


def test_simulated_scans_equal_the_dense_cast(monkeypatch):
    sim = Simulator()
    sim.set_wheel_commands([4.0, -3.0, 5.0, 2.0], stamp=0.0)
    for step in range(400):
        sim.step()
        if step % 40 == 0:
            fast = sim.true_ranges()
            with monkeypatch.context() as patch:
                patch.setattr(lidar_module, '_WINDOWED_MIN_BEAMS', 10 ** 12)
                dense = sim.true_ranges()
            assert np.isfinite(fast).sum() > 20   # posts in view
            np.testing.assert_array_equal(fast, dense)


def array_motor_step(speeds, angles, commands, stamps, now, config, dt):
    """The motor step as array formulas (motors.py's docstring), the reference."""
    tau = config.time_constant
    gain = 1.0 if tau == 0.0 else -math.expm1(-dt / tau)
    fresh = (now - stamps) <= config.command_timeout
    targets = np.maximum(np.minimum(np.where(fresh, commands, 0.0), config.max_speed),
                         -config.max_speed)
    most = config.max_acceleration * dt
    change = np.maximum(np.minimum((targets - speeds) * gain, most), -most)
    new_speeds = speeds + change
    increments = 0.5 * (speeds + new_speeds) * dt
    return new_speeds, angles + increments, increments


@pytest.mark.parametrize('config', [MotorConfig(), MotorConfig(max_acceleration=math.inf),
                                    MotorConfig(time_constant=0.0, command_timeout=math.inf)])
def test_scalar_motor_step_equals_the_array_formulas(config):
    rng = np.random.default_rng(11)
    dt = 1.0 / 200.0
    motors = WheelMotors(config, dt)
    speeds, angles = np.zeros(4), np.zeros(4)
    commands, stamps = np.zeros(4), np.full(4, -math.inf)
    for step in range(600):
        now = step * dt
        if step % 7 == 0:   # commands beyond the speed limit, and some left to go stale
            wheel = int(rng.integers(4))
            value = float(rng.uniform(-15.0, 15.0))
            motors.set_command(wheel, value, now)
            commands[wheel], stamps[wheel] = value, now
        if step % 150 == 0:
            values = rng.uniform(-15.0, 15.0, 4)
            motors.set_command(slice(None), values, now)
            commands[:], stamps[:] = values, now
        np.testing.assert_array_equal(motors.targets(now), np.maximum(np.minimum(
            np.where(now - stamps <= config.command_timeout, commands, 0.0),
            config.max_speed), -config.max_speed))
        increments = motors.step(now)
        speeds, angles, expected = array_motor_step(speeds, angles, commands, stamps, now,
                                                    config, dt)
        np.testing.assert_array_equal(increments, expected)
        np.testing.assert_array_equal(motors.speeds, speeds)
        np.testing.assert_array_equal(motors.angles, angles)
    np.testing.assert_array_equal(motors.commands, commands)
    np.testing.assert_array_equal(motors.command_stamps, stamps)


def test_motor_state_arrays_are_copies():
    motors = WheelMotors(MotorConfig(), 0.005)
    motors.set_command(slice(None), [1.0, 2.0, 3.0, 4.0], 0.0)
    motors.step(0.0)
    speeds = motors.speeds
    speeds[:] = 99.0
    assert np.all(motors.speeds < 99.0)


def test_scalar_forward_kinematics_and_slip_match_the_array_forms():
    geometry = MecanumGeometry()
    rows = tuple(tuple(row) for row in geometry.forward_matrix.tolist())
    model = SlipModel(SlipConfig(), 0.005)
    rng = np.random.default_rng(5)
    for wheels in rng.standard_normal((2000, 4)) * rng.choice([1e-3, 1.0, 10.0], (2000, 1)):
        fast = np.array(_forward_values(rows, wheels.tolist()))
        # Equal to the matrix product up to the order of the four-term sum.
        np.testing.assert_allclose(fast, forward_kinematics(geometry, wheels), rtol=1e-15,
                                   atol=1e-18)
        normals = rng.standard_normal(3)
        for moving in (True, False):
            np.testing.assert_array_equal(
                model.increment_values(fast.tolist(), moving, normals.tolist()),
                model.increments(fast, moving, normals))


def reference_fit(px, py, starts, counts, centroid_x, centroid_y, radius, iterations,
                  range_std):
    """The fixed-radius Gauss-Newton fit written one array per axis (the form the detector's
    buffered version replaced): centres, shift, RMS, degenerate flags, covariance."""
    total = int(counts.sum())
    offsets = np.cumsum(counts) - counts
    index = np.arange(total) + np.repeat(starts - offsets, counts)
    cluster = np.repeat(np.arange(counts.size), counts)
    x, y = px[index], py[index]
    norm = np.maximum(np.hypot(centroid_x, centroid_y), 1e-12)
    seed_x, seed_y = centroid_x * (1.0 + radius / norm), centroid_y * (1.0 + radius / norm)
    cx, cy = seed_x.copy(), seed_y.copy()
    iteration, converged = 0, False
    while True:
        dx, dy = x - cx[cluster], y - cy[cluster]
        rho = np.maximum(np.hypot(dx, dy), 1e-12)
        jx, jy = -dx / rho, -dy / rho
        residual = rho - radius
        a, b, gx, gy = np.add.reduceat(np.stack((jx * jx, jx * jy, jx * residual,
                                                 jy * residual)), offsets, axis=1)
        c = counts - a
        det = a * c - b * b
        degenerate = det <= 1e-9 * counts.astype(float) ** 2
        if converged or iteration == iterations:
            break
        safe = np.where(degenerate, 1.0, det)
        step_x = np.where(degenerate, 0.0, -(c * gx - b * gy) / safe)
        step_y = np.where(degenerate, 0.0, -(a * gy - b * gx) / safe)
        cx, cy = cx + step_x, cy + step_y
        converged = float(np.max(np.abs(step_x) + np.abs(step_y))) < 1e-10
        iteration += 1
    safe = np.where(degenerate, 1.0, det)
    inv = np.empty((counts.size, 2, 2))
    inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1] = c / safe, -b / safe, a / safe
    inv[:, 1, 0] = inv[:, 0, 1]
    cos_incidence = -(x * jx + y * jy) / np.maximum(np.hypot(x, y), 1e-12)
    w = (range_std * cos_incidence) ** 2
    m = np.add.reduceat(np.stack((w * jx * jx, w * jx * jy, w * jy * jy, w, residual ** 2),
                                 axis=1), offsets, axis=0)
    meat = np.empty((counts.size, 2, 2))
    meat[:, 0, 0], meat[:, 0, 1], meat[:, 1, 1] = m[:, 0], m[:, 1], m[:, 2]
    meat[:, 1, 0] = meat[:, 0, 1]
    cov = inv @ meat @ inv
    predicted = np.maximum(m[:, 3] / counts, 1e-30)
    observed = m[:, 4] / np.maximum(counts - 2, 1)
    cov *= np.maximum(1.0, observed / predicted)[:, None, None]
    return (cx, cy, np.hypot(cx - seed_x, cy - seed_y), np.sqrt(m[:, 4] / counts), degenerate,
            cov)


def test_buffered_circle_fit_equals_the_per_axis_form_bit_for_bit():
    rng = np.random.default_rng(3)
    degenerate_seen = 0
    for trial in range(150):
        k = int(rng.integers(1, 9))
        counts = rng.integers(3, 20, k)
        starts = np.cumsum(rng.integers(0, 5, k) + np.concatenate([[0], counts[:-1]]))
        n = int(starts[-1] + counts[-1] + 3)
        px, py = rng.normal(0.0, 1.0, n), rng.normal(0.0, 1.0, n)
        for start, count in zip(starts, counts):
            part = slice(start, start + count)
            centre = rng.uniform(0.5, 4.0, 2)
            shape = trial % 4
            if shape == 0:     # noisy front arc of a post
                phi = math.atan2(-centre[1], -centre[0]) + rng.uniform(-1.2, 1.2, count)
                px[part] = centre[0] + 0.05 * np.cos(phi) + rng.normal(0.0, 0.01, count)
                py[part] = centre[1] + 0.05 * np.sin(phi)
            elif shape == 1:   # one repeated point: all normals parallel (degenerate)
                px[part], py[part] = centre
            elif shape == 2:   # far side arc (concave towards the sensor)
                phi = math.atan2(centre[1], centre[0]) + rng.uniform(-1.5, 1.5, count)
                px[part] = centre[0] + 0.05 * np.cos(phi)
                py[part] = centre[1] + 0.05 * np.sin(phi)
            else:              # a short straight piece
                t = rng.uniform(-0.05, 0.05, count)
                px[part], py[part] = centre[0] + t, centre[1] + 0.3 * t
        centroid_x = np.array([px[s:s + c].mean() for s, c in zip(starts, counts)])
        centroid_y = np.array([py[s:s + c].mean() for s, c in zip(starts, counts)])
        iterations = int(rng.choice([1, 3, 8, 20]))
        fit = detector_module._fit_fixed_radius(np.stack((px, py)), starts, counts, centroid_x,
                                                centroid_y, 0.05, iterations, 0.01)
        expected = reference_fit(px, py, starts, counts, centroid_x, centroid_y, 0.05,
                                 iterations, 0.01)
        for got, want in zip((fit.cx, fit.cy, fit.shift, fit.residual_rms, fit.degenerate,
                              fit.covariance), expected):
            np.testing.assert_array_equal(got, want, err_msg=f'trial {trial}')
        degenerate_seen += int(fit.degenerate.sum())
    assert degenerate_seen > 0   # the degenerate branch ran


def test_detections_hold_read_only_covariances_and_the_beam_cache_never_leaks():
    lidar = LidarConfig()
    rng = np.random.default_rng(9)
    posts = np.array([[1.5, 0.3, 0.05], [2.5, -1.0, 0.05], [0.8, 1.2, 0.05]])
    scans = []
    for angle_min, beams in ((lidar.angle_min, 683), (-math.pi, 1440), (lidar.angle_min, 683)):
        increment = (2.0 * math.pi / beams) if beams == 1440 else lidar.angle_increment
        true = cast_rays((0.2736, 0.0), angle_min + increment * np.arange(beams), posts,
                         max_range=lidar.range_max)
        ranges = measured_ranges(true, lidar, rng.standard_normal(beams)).astype(np.float32)
        scans.append((ranges, angle_min, increment, lidar.range_min, lidar.range_max))
    shared = PostDetector(DetectorConfig())
    for scan in scans:   # the same detector across scanners, against a fresh one each time
        got, fresh = shared.detect(*scan), PostDetector(DetectorConfig()).detect(*scan)
        assert len(got.detections) == len(fresh.detections) == 3
        for a, b in zip(got.detections, fresh.detections):
            assert (a.range, a.bearing, a.x, a.y, a.residual_rms) == \
                (b.range, b.bearing, b.x, b.y, b.residual_rms)
            np.testing.assert_array_equal(a.covariance, b.covariance)
            assert a.covariance.shape == (2, 2) and not a.covariance.flags.writeable
            with pytest.raises(ValueError):
                a.covariance[0, 0] = 1.0


@pytest.mark.parametrize('speeds, stamp', [
    ([4.0, -3.0, 5.0, 2.0], None), ([4.0, -3.0, 5.0, 2.0], 0.25), ([4.0, -3.0, 5.0, 2.0], -1.0),
    ([1.0, math.nan, 0.0, 0.0], None), ([1.0, 2.0, math.inf, 0.0], 0.1),
    ([1.0, 2.0, 3.0, 4.0], math.inf), ([1.0, 2.0, 3.0, 4.0], math.nan)])
def test_float_array_wheel_commands_act_like_the_general_path(speeds, stamp):
    # set_wheel_commands takes float arrays in scalars; lists take the general path.
    results = []
    for dtype in (np.float64, np.float32, None):
        sim = Simulator()
        for _ in range(500):   # sim time 0.5 s: a stamp in the past is stale
            sim.step()
        sim.set_wheel_commands([0.5, 0.5, 0.5, 0.5], stamp=0.4)
        given = list(speeds) if dtype is None else np.array(speeds, dtype=dtype)
        result = sim.set_wheel_commands(given, stamp=stamp)
        for _ in range(3):
            sim.step()
        results.append((result, sim._motors.commands.tolist(),
                        sim._motors.command_stamps.tolist(), sim.wheel_speeds.tolist()))
    assert results[0] == results[1] == results[2]
    accepted = all(math.isfinite(v) for v in speeds) and (stamp is None or math.isfinite(stamp))
    assert results[0][0].accepted == accepted
