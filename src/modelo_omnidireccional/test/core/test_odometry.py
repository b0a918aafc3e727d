"""Wheel odometry (core/odometry.py) against closed forms, an ODE reference and seeded statistics.

Most motion tests drive whole ticks per step, so the wheel angles are exact and the pose can be
checked against sin/cos closed forms to 1e-9; the quantisation tests floor continuous angles.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.kinematics import MecanumGeometry, inverse_kinematics
from modelo_omnidireccional.core.odometry import OdometryConfig, WheelOdometry

from ..oracles import integrate, integrate_euler, integrate_exact, step_jacobians, tick_delta

R, L, TICKS = 0.05, 0.35, 500          # the course platform, written out (not read from code)
RAD_PER_TICK = 2.0 * math.pi / TICKS
DT = 0.05                              # [s] the scene's 20 Hz encoder stamps
NO_SLIP = OdometryConfig(slip_std_per_sqrt_m=(0.0, 0.0, 0.0))


def body_delta_of_ticks(fl, fr, rl, rr):
    """The seed's T+ on tick increments: (dx [m], dy [m], dtheta [rad])."""
    k = R * RAD_PER_TICK / 4.0
    return np.array([k * (fl + fr + rl + rr), k * (-fl + fr + rl - rr),
                     k / L * (-fl + fr - rl + rr)])


def arc_pose(start, twist, t):
    """Closed form of a constant body twist (vx, vy, wz) held for t seconds from start."""
    x0, y0, th0 = start
    vx, vy, wz = twist
    if wz == 0.0:
        bx, by = vx * t, vy * t
    else:
        bx = (vx * math.sin(wz * t) - vy * (1.0 - math.cos(wz * t))) / wz
        by = (vx * (1.0 - math.cos(wz * t)) + vy * math.sin(wz * t)) / wz
    c, s = math.cos(th0), math.sin(th0)
    return np.array([x0 + c * bx - s * by, y0 + s * bx + c * by, th0 + wz * t])


def angle_error(a, b):
    return abs((a - b + math.pi) % (2.0 * math.pi) - math.pi)


def assert_pose_close(pose, expected, atol):
    assert abs(pose[0] - expected[0]) <= atol and abs(pose[1] - expected[1]) <= atol, \
        f'{pose} != {expected}'
    assert angle_error(pose[2], expected[2]) <= atol, f'{pose} != {expected}'


def drive(odometry, ticks_per_step, steps, start_counts=(0, 0, 0, 0), t0=0.0, dt=DT,
          initialise=True):
    """Feed `steps` readings of constant increments; returns the list of updates."""
    counts = np.array(start_counts, dtype=np.int64)
    updates = []
    if initialise:
        updates.append(odometry.update(wrap_int32(counts), t0))
    for k in range(1, steps + 1):
        updates.append(odometry.update(wrap_int32(counts + k * np.asarray(ticks_per_step)),
                                       t0 + k * dt))
    return updates


def wrap_int32(values):
    return ((np.asarray(values, dtype=np.int64) + 2 ** 31) % 2 ** 32) - 2 ** 31


# ------------------------------------------------------------------ tick_delta

def test_tick_delta_across_the_int32_wrap():
    assert tick_delta(2 ** 31 - 10, -2 ** 31 + 5) == 15
    assert tick_delta(-2 ** 31 + 5, 2 ** 31 - 10) == -15
    assert tick_delta(-3, 4) == 7
    np.testing.assert_array_equal(
        tick_delta([2 ** 31 - 1, 0, -2 ** 31, 100], [-2 ** 31, -1, 2 ** 31 - 1, 100]),
        [1, -1, -1, 0])


def test_tick_delta_recovers_any_increment_below_2_pow_31():
    rng = np.random.default_rng(11)
    prev = rng.integers(-2 ** 31, 2 ** 31, size=(1000, 4))
    delta = rng.integers(-2 ** 31 + 1, 2 ** 31, size=(1000, 4))
    np.testing.assert_array_equal(tick_delta(prev, wrap_int32(prev + delta)), delta)


# ------------------------------------------------------------------ integration steps

def test_exact_step_matches_an_ode_reference_for_any_step_length():
    rng = np.random.default_rng(12)
    for _ in range(20):
        start = rng.uniform([-3, -3, -math.pi], [3, 3, math.pi])
        twist = rng.uniform([-1, -1, -3], [1, 1, 3])
        t = rng.uniform(0.01, 5.0)

        def rates(_, p):
            c, s = math.cos(p[2]), math.sin(p[2])
            return [c * twist[0] - s * twist[1], s * twist[0] + c * twist[1], twist[2]]
        ref = solve_ivp(rates, (0.0, t), start, rtol=1e-12, atol=1e-12).y[:, -1]
        assert_pose_close(integrate_exact(start, twist * t), ref, atol=1e-9)
        assert_pose_close(integrate_exact(start, twist * t), arc_pose(start, twist, t), 1e-12)


def test_euler_step_is_the_seeds_formula_and_equals_exact_without_rotation():
    pose, delta = np.array([1.0, -2.0, 0.7]), np.array([0.3, -0.1, 0.2])
    c, s = math.cos(0.7), math.sin(0.7)
    np.testing.assert_allclose(integrate_euler(pose, delta),
                               [1.0 + c * 0.3 + s * 0.1, -2.0 + s * 0.3 - c * 0.1, 0.9], atol=1e-15)
    straight = np.array([0.3, -0.1, 0.0])
    np.testing.assert_allclose(integrate_exact(pose, straight), integrate_euler(pose, straight),
                               atol=1e-15)


def test_steps_wrap_heading_and_vectorise():
    assert integrate_exact([0, 0, 3.0], [0, 0, 0.5])[2] == pytest.approx(3.5 - 2 * math.pi)
    assert integrate_euler([0, 0, -3.0], [0, 0, -0.5])[2] == pytest.approx(2 * math.pi - 3.5)
    rng = np.random.default_rng(13)
    poses, deltas = rng.normal(size=(50, 3)), rng.normal(size=(50, 3)) * 0.3
    deltas[0, 2] = 0.0
    for step in (integrate_exact, integrate_euler):
        batch = step(poses, deltas)
        for pose, delta, row in zip(poses, deltas, batch):
            np.testing.assert_allclose(row, step(pose, delta), atol=1e-14)


@pytest.mark.parametrize('integration', ['exact', 'euler'])
@pytest.mark.parametrize('dtheta', [0.0, 1e-7, -4e-4, 2e-3, 0.4, -2.5])
def test_step_jacobians_match_central_differences(integration, dtheta):
    pose, delta = np.array([0.4, -1.2, 2.9]), np.array([0.12, -0.07, dtheta])
    F, G = step_jacobians(pose, delta, integration)
    h = 1e-6

    def diff(fn, x):
        columns = []
        for e in np.eye(3):
            d = fn(x + h * e) - fn(x - h * e)
            d[2] = (d[2] + math.pi) % (2 * math.pi) - math.pi   # heading may wrap
            columns.append(d / (2 * h))
        return np.column_stack(columns)
    # Central differences are accurate to ~h^2 * third derivative + rounding/h ~ 1e-10.
    np.testing.assert_allclose(F, diff(lambda p: integrate(p, delta, integration), pose), atol=1e-8)
    np.testing.assert_allclose(G, diff(lambda d: integrate(pose, d, integration), delta), atol=1e-8)


# ------------------------------------------------------------------ configuration

def test_config_defaults_and_normalisation():
    config = OdometryConfig()
    assert config.integration == 'exact'
    assert config.max_plausible_wheel_speed == pytest.approx(31.2)
    assert config.geometry == MecanumGeometry()
    from_yaml = OdometryConfig(slip_std_per_sqrt_m=[0.1, 0, 0.2], body_scale=[1, 0.9, 1.1])
    assert from_yaml.slip_std_per_sqrt_m == (0.1, 0.0, 0.2)
    assert from_yaml.body_scale == (1.0, 0.9, 1.1)


@pytest.mark.parametrize('field, value', [
    ('integration', 'rk4'), ('max_plausible_wheel_speed', 0.0),
    ('max_plausible_wheel_speed', float('nan')), ('min_dt', -1e-3),
    ('slip_std_per_sqrt_m', (0.1, -0.1, 0.1)), ('slip_std_per_sqrt_m', (0.1, 0.1)),
    ('slip_std_per_sqrt_m', 0.1), ('body_scale', (1.0, 0.0, 1.0)),
    ('body_scale', (1.0, float('inf'), 1.0)), ('geometry', (0.05, 0.175, 0.175, 500)),
])
def test_invalid_config_is_refused_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        OdometryConfig(**{field: value})


# ------------------------------------------------------------------ closed-form motions

@pytest.mark.parametrize('integration', ['exact', 'euler'])
@pytest.mark.parametrize('ticks, twist_per_tick', [
    ((20, 20, 20, 20), (R * RAD_PER_TICK, 0.0, 0.0)),            # straight along x
    ((-20, 20, 20, -20), (0.0, R * RAD_PER_TICK, 0.0)),          # strafe along +y
    ((-20, 20, -20, 20), (0.0, 0.0, R * RAD_PER_TICK / L)),      # rotation in place, CCW
])
def test_straight_strafe_and_rotation_closed_forms(integration, ticks, twist_per_tick):
    start = (0.5, -1.0, 0.9)
    odometry = WheelOdometry(OdometryConfig(integration=integration), initial_pose=start)
    steps = 100
    updates = drive(odometry, ticks, steps)
    per_step = 20 * np.array(twist_per_tick)
    # Straight lines and pure rotation are exact for both steps.
    assert_pose_close(odometry.pose, arc_pose(start, per_step / DT, steps * DT), atol=1e-9)
    np.testing.assert_allclose(updates[-1].body_delta, per_step, atol=1e-15)
    np.testing.assert_allclose(updates[-1].twist, per_step / DT, rtol=1e-9)
    assert all(u.accepted and abs(u.slip_residual) < 1e-12 for u in updates)


def test_constant_twist_arc_closed_form_and_full_circle():
    # Whole ticks, FL + FR = RL + RR (no slip): a constant twist with vx, vy and wz.
    ticks = (10, 30, 24, 16)
    per_step = body_delta_of_ticks(*ticks)
    start = (1.0, 2.0, -0.4)
    odometry = WheelOdometry(initial_pose=start)
    for steps in (1, 7, 100, 1000):
        odometry.reset(start, keep_reference=False)
        drive(odometry, ticks, steps)
        assert_pose_close(odometry.pose, arc_pose(start, per_step / DT, steps * DT), atol=1e-9)
    # Back to the start after one turn: choose increments giving exactly 2 pi in N steps.
    # dtheta per step = R * RAD_PER_TICK * (q - p) / (2 L) with FL=RL=p, FR=RR=q: p=10, q=24
    # gives 2 pi * 0.05 * 14 / (2 * 0.35 * 500) = 2 pi / 500 rad, so 500 steps is one turn.
    odometry.reset(start, keep_reference=False)
    drive(odometry, (10, 24, 10, 24), 500)
    assert_pose_close(odometry.pose, start, atol=1e-9)


def test_exact_is_the_right_default_euler_converges_at_first_order():
    """Same circle, sampled at 1x, 2x, 4x, 8x the step: exact stays exact, Euler's error is
    proportional to the step (first order) and always larger."""
    base = np.array([10, 30, 24, 16])
    total_steps = 160
    start = (0.0, 0.0, 0.3)
    truth = arc_pose(start, body_delta_of_ticks(*base) / DT, total_steps * DT)
    errors = {}
    for integration in ('exact', 'euler'):
        for stride in (1, 2, 4, 8):
            odometry = WheelOdometry(OdometryConfig(integration=integration), initial_pose=start)
            drive(odometry, base * stride, total_steps // stride, dt=DT * stride)
            errors[integration, stride] = np.linalg.norm(odometry.pose[:2] - truth[:2])
    for stride in (1, 2, 4, 8):
        assert errors['exact', stride] < 1e-9
        assert errors['euler', stride] > 1e3 * errors['exact', stride]
    for stride in (1, 2, 4):
        assert 1.8 < errors['euler', 2 * stride] / errors['euler', stride] < 2.2
    # And it converges: at 20 Hz and 0.25 m/s over 8 s the Euler error is still ~mm.
    assert errors['euler', 1] < 0.02


def test_body_scale_calibrates_the_displacement():
    config = OdometryConfig(body_scale=(0.98, 0.90, 1.10))
    odometry = WheelOdometry(config)
    drive(odometry, (20, 20, 20, 20), 50)
    assert odometry.pose[0] == pytest.approx(0.98 * 50 * 20 * R * RAD_PER_TICK, abs=1e-12)
    odometry = WheelOdometry(config)
    drive(odometry, (-20, 20, -20, 20), 50)
    assert odometry.pose[2] == pytest.approx(1.10 * 50 * 20 * R * RAD_PER_TICK / L, abs=1e-12)


# ------------------------------------------------------------------ quantisation

def quantised_run(odometry, twists, seed, steps_per_twist=20):
    """Floor the continuous wheel angles of piecewise-constant twists (random sub-tick start);
    returns (odometry poses, reference poses integrated from the true angles)."""
    rng = np.random.default_rng(seed)
    geometry = MecanumGeometry()
    angles = rng.uniform(0.0, 1.0, 4) * RAD_PER_TICK
    truth = np.array(odometry.pose)
    odometry.update(np.floor(angles / RAD_PER_TICK).astype(np.int64), 0.0)
    poses, truths, k = [], [], 0
    for twist in twists:
        increment = inverse_kinematics(geometry, twist) * DT
        for _ in range(steps_per_twist):
            k += 1
            angles = angles + increment
            truth = integrate_exact(truth, geometry.forward_matrix @ increment)
            update = odometry.update(np.floor(angles / RAD_PER_TICK).astype(np.int64), k * DT)
            assert update.accepted
            poses.append(update.pose)
            truths.append(truth)
    return np.array(poses), np.array(truths)


def test_quantisation_error_does_not_accumulate():
    """Heading is linear in the counts: its error stays below one tick per wheel,
    r * rad_per_tick / L, over any path length (2000 readings here)."""
    rng = np.random.default_rng(21)
    twists = rng.uniform([-0.3, -0.3, -1.0], [0.3, 0.3, 1.0], size=(100, 3))
    odometry = WheelOdometry(NO_SLIP)
    poses, truths = quantised_run(odometry, twists, seed=22)
    bound = R * RAD_PER_TICK / L
    heading_errors = [angle_error(p, t) for p, t in zip(poses[:, 2], truths[:, 2])]
    assert max(heading_errors) < bound
    # The reported heading variance is the same closed form all along: two readings'
    # quantisation (first and latest), 4 wheels, (r / 4L)^2 rad_per_tick^2 / 12 each.
    expected = 2 * 4 * (R / (4 * L)) ** 2 * RAD_PER_TICK ** 2 / 12
    assert odometry.covariance[2, 2] == pytest.approx(expected, rel=1e-9)
    # Position error stays at the quantisation scale (mm), not growing with the 19 m path.
    assert np.max(np.linalg.norm(poses[:, :2] - truths[:, :2], axis=1)) < 0.01


def test_quantisation_covariance_matches_seeded_monte_carlo():
    rng = np.random.default_rng(23)
    runs, errors, covariances = 300, [], []
    for run in range(runs):
        twist = np.array([0.3, 0.1, 0.5]) * (1.0 + 0.2 * rng.uniform(-1, 1, 3))
        odometry = WheelOdometry(NO_SLIP)
        poses, truths = quantised_run(odometry, [twist], seed=1000 + run, steps_per_twist=60)
        error = poses[-1] - truths[-1]
        error[2] = (error[2] + math.pi) % (2 * math.pi) - math.pi
        errors.append(error)
        covariances.append(odometry.covariance)
    sample = np.cov(np.array(errors).T)
    predicted = np.mean(covariances, axis=0)
    # 300 samples: a variance estimate is within ~3 * sqrt(2/300) = 25 % (3 sigma, Gaussian;
    # quantisation errors are flatter-tailed, so tighter). An accumulating model would
    # predict ~30x the heading variance after 60 readings.
    np.testing.assert_allclose(np.diag(sample), np.diag(predicted), rtol=0.25)


def test_stationary_covariance_is_constant_quantisation_only():
    start = (0.0, 0.0, 1.3)
    odometry = WheelOdometry(initial_pose=start)
    updates = drive(odometry, (0, 0, 0, 0), 1000)
    q = RAD_PER_TICK ** 2 / 12
    expected = 2 * q * np.diag([R ** 2 / 4, R ** 2 / 4, R ** 2 / (4 * L ** 2)])
    np.testing.assert_allclose(updates[1].covariance, expected, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(updates[-1].covariance, expected, rtol=1e-9, atol=1e-20)
    assert_pose_close(odometry.pose, start, atol=0.0)
    np.testing.assert_allclose(updates[-1].twist_covariance, expected / DT ** 2, rtol=1e-6,
                               atol=1e-18)


# ------------------------------------------------------------------ covariance with slip

@pytest.mark.parametrize('integration', ['exact', 'euler'])
def test_straight_line_covariance_closed_form(integration):
    """Along x: var_x = sx^2 D; heading variance grows as syaw^2 D and its lever arm gives
    y the cubic term (discrete sums: exact's heading acts from mid-step, Euler's from the
    start). Quantisation is ~1e-7 m^2 here, hence rtol 1e-4."""
    sx, sy, syaw = 0.1, 0.05, 0.2
    config = OdometryConfig(integration=integration, slip_std_per_sqrt_m=(sx, sy, syaw))
    odometry = WheelOdometry(config)
    n, k = 200, 20
    updates = drive(odometry, (k, k, k, k), n)
    ds = k * R * RAD_PER_TICK
    D = n * ds
    if integration == 'exact':
        lever = ds ** 3 * n * (4 * n * n - 1) / 12          # sum_{m<n} (m + 1/2)^2 ds^3
        cross = ds ** 2 * n * n / 2                          # sum_{m<n} (m + 1/2) ds^2
    else:
        lever = ds ** 3 * (n - 1) * n * (2 * n - 1) / 6      # sum_{m<n} m^2 ds^3
        cross = ds ** 2 * n * (n - 1) / 2
    P = odometry.covariance
    assert P[0, 0] == pytest.approx(sx ** 2 * D, rel=1e-4)
    assert P[1, 1] == pytest.approx(sy ** 2 * D + syaw ** 2 * lever, rel=1e-4)
    assert P[2, 2] == pytest.approx(syaw ** 2 * D, rel=1e-4)
    assert P[1, 2] == pytest.approx(syaw ** 2 * cross, rel=1e-4)
    assert abs(P[0, 1]) < 1e-6 * P[0, 0] and abs(P[0, 2]) < 1e-6 * P[0, 0]
    # Twist covariance of one step: slip over ds plus two readings' quantisation, / dt^2.
    q = RAD_PER_TICK ** 2 / 12
    twist_cov = (np.diag([sx ** 2, sy ** 2, syaw ** 2]) * ds
                 + 2 * q * np.diag([R ** 2 / 4, R ** 2 / 4, R ** 2 / (4 * L ** 2)])) / DT ** 2
    np.testing.assert_allclose(updates[-1].twist_covariance, twist_cov, rtol=1e-9, atol=1e-18)


def test_turning_on_the_spot_grows_heading_uncertainty_with_wheel_travel():
    syaw = 0.044
    odometry = WheelOdometry(OdometryConfig(slip_std_per_sqrt_m=(0.0, 0.0, syaw)))
    drive(odometry, (-20, 20, -20, 20), 100)
    rolled = 100 * 20 * R * RAD_PER_TICK                    # metres each wheel rolled
    quantisation = 2 * 4 * (R / (4 * L)) ** 2 * RAD_PER_TICK ** 2 / 12
    assert odometry.covariance[2, 2] == pytest.approx(syaw ** 2 * rolled + quantisation, rel=1e-9)


def test_covariance_grows_and_stays_symmetric_positive_definite_on_a_long_path():
    rng = np.random.default_rng(31)
    geometry = MecanumGeometry()
    odometry = WheelOdometry()
    angles = np.zeros(4)
    odometry.update([0, 0, 0, 0], 0.0)
    previous_heading_var, previous_det, travelled, position_var = 0.0, 0.0, 0.0, []
    for k in range(1, 3001):
        if k % 40 == 1:
            twist = rng.uniform([-0.4, -0.4, -1.5], [0.4, 0.4, 1.5])
        increment = inverse_kinematics(geometry, twist) * DT
        angles += increment
        update = odometry.update(np.round(angles / RAD_PER_TICK).astype(np.int64), k * DT)
        assert update.accepted
        P = update.covariance
        np.testing.assert_array_equal(P, P.T)
        assert np.min(np.linalg.eigvalsh(P)) > 0.0
        # The trace may shrink (a shear F of correlated x/y/theta can narrow the position
        # ellipse), but heading variance only adds up, and det F = 1 means the volume of
        # the ellipsoid never shrinks while slip noise is added at every step.
        assert P[2, 2] >= previous_heading_var
        assert np.linalg.det(P) >= previous_det
        previous_heading_var, previous_det = P[2, 2], np.linalg.det(P)
        position_var.append(P[0, 0] + P[1, 1])
        Q = update.twist_covariance
        np.testing.assert_array_equal(Q, Q.T)
        assert np.min(np.linalg.eigvalsh(Q)) > 0.0
        travelled += R * np.sum(np.abs(increment)) / 4
    assert position_var[-1] > 10 * position_var[299]     # 10x the path, more than 10x
    # Heading variance is the integral of the per-metre slip plus bounded quantisation.
    expected_heading = 0.044 ** 2 * travelled
    assert odometry.covariance[2, 2] == pytest.approx(expected_heading, rel=0.01)


# ------------------------------------------------------------------ the reading protocol

def test_first_reading_only_initialises():
    odometry = WheelOdometry(initial_pose=(1.0, 2.0, 0.5))
    assert not odometry.initialised
    first = odometry.update([2 ** 31 - 1, -2 ** 31, 123456, -98765], 10.0)
    assert first.accepted and first.initialised and first.reason == ''
    assert odometry.initialised and odometry.stamp == 10.0
    np.testing.assert_array_equal(first.pose, [1.0, 2.0, 0.5])
    np.testing.assert_array_equal(first.covariance, np.zeros((3, 3)))
    np.testing.assert_array_equal(first.twist, np.zeros(3))
    second = odometry.update([2 ** 31 - 1, -2 ** 31, 123456, -98765], 10.05)
    assert second.accepted and not second.initialised
    np.testing.assert_allclose(second.pose, [1.0, 2.0, 0.5], atol=0)


@pytest.mark.parametrize('start', [2 ** 31 - 50, -2 ** 31 + 50])
def test_motion_across_the_int32_wrap_matches_motion_away_from_it(start):
    ticks = (10, 30, 24, 16) if start > 0 else (-10, -30, -24, -16)
    wrapped, plain = WheelOdometry(), WheelOdometry()
    updates = drive(wrapped, ticks, 20, start_counts=(start,) * 4)
    drive(plain, ticks, 20)
    assert all(u.accepted for u in updates)
    np.testing.assert_allclose(wrapped.pose, plain.pose, atol=1e-15)


def test_non_positive_dt_is_skipped_and_the_reference_kept():
    odometry, clean = WheelOdometry(), WheelOdometry()
    for o in (odometry, clean):
        o.update([0, 0, 0, 0], 0.0)
        o.update([20, 20, 20, 20], 0.05)
    duplicate = odometry.update([25, 25, 25, 25], 0.05)
    older = odometry.update([5, 5, 5, 5], 0.01)
    too_close = odometry.update([21, 21, 21, 21], 0.05 + 1e-5)
    for rejected in (duplicate, older, too_close):
        assert not rejected.accepted and rejected.reason
        np.testing.assert_array_equal(rejected.pose, clean.pose)
        np.testing.assert_array_equal(rejected.body_delta, np.zeros(3))
    assert 'dt' in duplicate.reason and 'min_dt' in too_close.reason
    good, reference = odometry.update([40, 40, 40, 40], 0.10), clean.update([40, 40, 40, 40], 0.10)
    assert good.accepted and good.dt == pytest.approx(0.05)
    np.testing.assert_array_equal(good.pose, reference.pose)
    np.testing.assert_array_equal(good.covariance, reference.covariance)


@pytest.mark.parametrize('bad, why', [
    ([1, 2, 3], '4 ticks'), ([1, 2, 3, 4, 5], '4 ticks'), ([], '4 ticks'),
    ([[1, 2], [3, 4]], '4 ticks'), (None, '4 ticks'),
    ([1.5, 2, 3, 4], 'whole'), ([float('nan'), 0, 0, 0], 'finite'),
    ([float('inf'), 0, 0, 0], 'finite'), (['a', 'b', 'c', 'd'], 'integers'),
    ([True, False, True, True], 'integers'), ([2 ** 31, 0, 0, 0], 'int32'),
    ([-2 ** 31 - 1, 0, 0, 0], 'int32'), ([2 ** 70, 0, 0, 0], 'int32'),
])
def test_malformed_ticks_are_rejected_and_the_next_good_reading_is_normal(bad, why):
    odometry, clean = WheelOdometry(), WheelOdometry()
    drive(odometry, (10, 30, 24, 16), 5)
    drive(clean, (10, 30, 24, 16), 5)
    before = odometry.pose
    result = odometry.update(bad, 0.3)
    assert not result.accepted and why in result.reason
    np.testing.assert_array_equal(result.pose, before)
    np.testing.assert_array_equal(odometry.pose, before)
    good = odometry.update([60, 180, 144, 96], 0.3)
    assert good.accepted
    np.testing.assert_array_equal(good.pose, clean.update([60, 180, 144, 96], 0.3).pose)


def test_float_ticks_that_are_whole_numbers_are_accepted():
    odometry = WheelOdometry()
    odometry.update(np.zeros(4), 0.0)
    assert odometry.update(np.array([20.0, 20.0, 20.0, 20.0]), 0.05).accepted
    assert odometry.update(np.array([40, 40, 40, 40], dtype=np.int32), 0.10).accepted
    assert odometry.pose[0] == pytest.approx(40 * R * RAD_PER_TICK, abs=1e-15)


@pytest.mark.parametrize('stamp', [float('nan'), float('inf'), None, 'now', True])
def test_bad_stamps_are_rejected(stamp):
    odometry = WheelOdometry()
    odometry.update([0, 0, 0, 0], 0.0)
    result = odometry.update([20, 20, 20, 20], stamp)
    assert not result.accepted and 'stamp' in result.reason
    assert odometry.update([20, 20, 20, 20], 0.05).pose[0] == pytest.approx(20 * R * RAD_PER_TICK)


def test_a_one_reading_glitch_of_2_pow_31_ticks_never_moves_the_pose_and_loses_nothing():
    odometry, clean = WheelOdometry(), WheelOdometry()
    drive(odometry, (20, 20, 20, 20), 10)
    drive(clean, (20, 20, 20, 20), 10)
    before = odometry.pose
    glitch = odometry.update(wrap_int32(np.array([220, 220, 220, 220]) + 2 ** 31), 0.55)
    assert not glitch.accepted and 'implausible' in glitch.reason
    np.testing.assert_array_equal(glitch.pose, before)
    np.testing.assert_array_equal(glitch.body_delta, np.zeros(3))
    assert abs(glitch.wheel_angle_deltas[0]) == pytest.approx(2 ** 31 * RAD_PER_TICK)
    # The spike is gone at the next reading: integrated from the last good one, over 0.1 s.
    after = odometry.update([240, 240, 240, 240], 0.60)
    assert after.accepted and not after.rebased and after.dt == pytest.approx(0.10)
    clean.update([220, 220, 220, 220], 0.55)
    np.testing.assert_allclose(after.pose, clean.update([240, 240, 240, 240], 0.60).pose,
                               atol=1e-15)


def test_a_counter_reset_is_rejected_once_then_odometry_rebases():
    odometry = WheelOdometry()
    drive(odometry, (20, 20, 20, 20), 10)
    before = odometry.pose
    reset = odometry.update([0, 0, 0, 0], 0.55)        # e.g. the simulator restarted
    assert not reset.accepted and 'implausible' in reset.reason
    after = odometry.update([20, 20, 20, 20], 0.60)
    assert after.accepted and after.rebased and after.dt == pytest.approx(0.05)
    # Only the motion after the reset is added; the interval of the jump is lost.
    assert after.pose[0] - before[0] == pytest.approx(20 * R * RAD_PER_TICK, abs=1e-15)
    assert odometry.update([40, 40, 40, 40], 0.65).accepted


def test_an_ambiguous_jump_takes_the_explanation_with_the_slower_wheels():
    # 130 ticks in 50 ms (32.4 rad/s) is rejected. The next reading, 10, is plausible both as
    # 10 ticks in 0.1 s from the reference (1.1 rad/s) and as -120 ticks in 50 ms from the
    # rejected reading (29.9 rad/s): the spike explanation is the slower one.
    odometry = WheelOdometry()
    odometry.update([0, 0, 0, 0], 0.0)
    assert not odometry.update([130, 130, 130, 130], 0.05).accepted
    after = odometry.update([10, 10, 10, 10], 0.10)
    assert after.accepted and not after.rebased
    assert after.pose[0] == pytest.approx(10 * R * RAD_PER_TICK, abs=1e-15)


def test_plausibility_allows_real_speeds_and_one_tick_of_quantisation():
    limit = OdometryConfig().max_plausible_wheel_speed
    odometry = WheelOdometry()
    odometry.update([0, 0, 0, 0], 0.0)
    # The motor limit (10.4 rad/s = 41.4 ticks per 50 ms) is plausible, even after a 1 s gap.
    assert odometry.update([41, 41, 41, 41], 0.05).accepted
    assert odometry.update([41 + 828, 41, 41, 41], 1.05).accepted
    # Two ticks in 0.5 ms is at least one tick of true motion: 25 rad/s, plausible.
    assert odometry.update([871, 41, 41, 41], 1.0505).accepted
    # Four ticks in 0.5 ms is at least 3 ticks: 75 rad/s, not.
    result = odometry.update([871, 41, 45, 41], 1.051)
    assert not result.accepted and 'rear_left' in result.reason and f'{limit:g}' in result.reason


def test_slip_residual_is_near_zero_without_slip_and_measures_a_slipping_wheel():
    odometry = WheelOdometry(NO_SLIP)
    rng = np.random.default_rng(41)
    twists = rng.uniform([-0.3, -0.3, -1.0], [0.3, 0.3, 1.0], size=(20, 3))
    geometry = MecanumGeometry()
    angles = np.zeros(4)
    odometry.update([0, 0, 0, 0], 0.0)
    residuals = []
    for k, twist in enumerate(np.repeat(twists, 10, axis=0), start=1):
        angles += inverse_kinematics(geometry, twist) * DT
        residuals.append(odometry.update(np.floor(angles / RAD_PER_TICK).astype(int), k * DT)
                         .slip_residual)
    # Quantisation alone: each increment is off by < 1 tick, so |residual| < 4 ticks, and its
    # standard deviation is sqrt(4 * 2/12) ticks.
    assert np.max(np.abs(residuals)) < 4 * RAD_PER_TICK
    assert np.std(residuals) < 1.5 * odometry.slip_residual_quantisation_std
    assert odometry.slip_residual_quantisation_std == pytest.approx(
        math.sqrt(8 / 12) * RAD_PER_TICK)
    # The rear-right wheel spins 30 ticks more than the body moves.
    counts = np.floor(angles / RAD_PER_TICK).astype(int)
    slipping = odometry.update(counts + [20, 20, 20, 50], (len(residuals) + 1) * DT)
    assert slipping.slip_residual == pytest.approx(-30 * RAD_PER_TICK)


def test_reset_sets_pose_and_covariance_and_can_keep_the_reference():
    odometry = WheelOdometry()
    drive(odometry, (20, 20, 20, 20), 5)
    odometry.reset((1.0, 1.0, math.pi / 2), covariance=np.diag([0.01, 0.02, 0.03]))
    np.testing.assert_array_equal(odometry.pose, [1.0, 1.0, math.pi / 2])
    np.testing.assert_array_equal(odometry.covariance, np.diag([0.01, 0.02, 0.03]))
    update = odometry.update([120, 120, 120, 120], 0.30)     # integrates from the kept reference
    assert update.accepted and not update.initialised
    assert_pose_close(update.pose, (1.0, 1.0 + 20 * R * RAD_PER_TICK, math.pi / 2), atol=1e-12)
    odometry.reset(keep_reference=False)
    assert odometry.update([999, 0, 0, 0], 0.35).initialised
    asymmetric = [[0, 1, 0], [0, 0, 0], [0, 0, 0]]
    for pose, covariance in [((0, 0), None), ((0, 0, float('nan')), None), (('a', 0, 0), None),
                             ((0, 0, 0), -np.eye(3)), ((0, 0, 0), asymmetric)]:
        with pytest.raises(ConfigError):
            odometry.reset(pose, covariance)


def test_state_never_becomes_nan_under_seeded_garbage():
    rng = np.random.default_rng(51)
    odometry = WheelOdometry()
    counts, stamp = np.zeros(4, dtype=np.int64), 0.0
    choices = [
        lambda: (wrap_int32(counts + rng.integers(-40, 41, 4)), stamp + rng.uniform(0.0, 1.0)),
        lambda: (rng.integers(-2 ** 31, 2 ** 31, 4), stamp + 0.05),
        lambda: (counts, stamp - rng.uniform(0.0, 0.1)),
        lambda: ([float('nan')] * 4, stamp + 0.05),
        lambda: (counts[:3], stamp + 0.05),
        lambda: (counts, float('inf')),
    ]
    for _ in range(2000):
        ticks, when = choices[rng.choice(len(choices), p=[0.7, 0.1, 0.05, 0.05, 0.05, 0.05])]()
        result = odometry.update(ticks, when)
        if result.accepted:
            counts, stamp = wrap_int32(ticks), when
        for value in (result.pose, result.covariance, result.twist, result.twist_covariance):
            assert np.all(np.isfinite(value))
        assert np.min(np.linalg.eigvalsh(result.covariance)) >= -1e-12
