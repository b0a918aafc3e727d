"""Tests of the landmark EKF (core/ekf/) and its time handling (core/ekf/timeline.py)."""
import dataclasses
import inspect
import math

import numpy as np
import pytest
from scipy.stats import chi2

from modelo_omnidireccional.core.ekf import (
    ACCEPTED, AMBIGUOUS_POST, INVALID, REJECTED, EkfConfig, LandmarkEkf, body_to_map_noise,
    chi2_threshold_2dof, measurement_jacobian, measurement_model, motion_jacobian, motion_model,
    scaled_motion_jacobian, scaled_motion_model)
from modelo_omnidireccional.core import ekf as ekf_module
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import compose, rotation, wrap_angle
from modelo_omnidireccional.core.ekf.timeline import EkfLocalizer
from modelo_omnidireccional.core.ekf.models import invariant_pose_covariance

from ..oracles import integrate_exact, positive_definite_cholesky

START = (-2.0, 2.0, math.pi / 2)   # the scene's start pose (map -> odom)
THREE_STATES = dict(estimate_odometry_scale=False)   # the filter on (x, y, theta) only
# The seed's R: wide enough for the hand-made detections of the logic tests below to gate.
SEED_R = dict(range_std=0.1, bearing_std=math.radians(5.0))


def seeded_posts(rng, n=16, half_side=4.0):
    return rng.uniform(-half_side, half_side, size=(n, 2))


def exact_detection(pose, post):
    return measurement_model(pose, post)


# --- configuration --------------------------------------------------------------------------


def central_difference_jacobian(f, x, eps):
    """d f / d x by central differences; output row 2 is a yaw, wrapped."""
    columns = []
    for j in range(x.size):
        step = np.zeros(x.size)
        step[j] = eps
        diff = f(x + step) - f(x - step)
        diff[2] = wrap_angle(diff[2])
        columns.append(diff / (2 * eps))
    return np.stack(columns, axis=1)

def test_config_defaults_and_seed_preset():
    seed = EkfConfig.seed()
    assert (seed.motion_model, seed.process_noise, seed.association, seed.scan_timing) == (
        'velocity', 'per_step', 'l1', 'arrival')
    np.testing.assert_allclose(np.diag(seed.step_covariance),
                               [0.05 ** 2, 0.05 ** 2, math.radians(2.0) ** 2])
    np.testing.assert_allclose(np.diag(seed.measurement_covariance),
                               [0.1 ** 2, math.radians(5.0) ** 2])
    np.testing.assert_allclose(seed.initial_covariance_diagonal, [0.01] * 3)
    assert not seed.estimate_odometry_scale and seed.state_dimension == 3
    default = EkfConfig()
    assert (default.process_noise, default.association, default.gate_probability) == (
        'per_second', 'joint', 0.99)
    assert default.estimate_odometry_scale and default.state_dimension == 6


def test_seed_does_not_follow_the_defaults():
    """seed() sets every field itself: its value is the same whatever the defaults are."""
    seed = EkfConfig.seed()
    expected = dict(motion_model='velocity', process_noise='per_step',
                    step_noise_std=(0.05, 0.05, math.radians(2.0)), estimate_odometry_scale=False,
                    measurement_noise='config', range_std=0.1, bearing_std=math.radians(5.0),
                    association='l1', initial_covariance_diagonal=(0.01, 0.01, 0.01),
                    scan_timing='arrival')
    for name, value in expected.items():
        assert getattr(seed, name) == value, name
    # Every field is set by seed() itself, so no change of a default can reach it.
    source = inspect.getsource(EkfConfig.seed)
    missing = [f.name for f in dataclasses.fields(EkfConfig) if f'{f.name}=' not in source]
    assert not missing, missing


@pytest.mark.parametrize('field, value', [
    ('gate_probability', 1.0), ('gate_probability', 0.0), ('range_std', -0.1),
    ('bearing_std', float('nan')), ('noise_density', (0.1, 0.1)),
    ('noise_per_distance', (0, -1, 0)),
    ('association', 'nearest'), ('process_noise', 'per_hour'), ('motion_model', 'magic'),
    ('initial_covariance_diagonal', (0.0, 0.01, 0.01)), ('buffer_duration', 0.0),
    ('ambiguity_margin', -1.0), ('measurement_noise', 'sensor'), ('scan_timing', 'never'),
    ('estimate_odometry_scale', 'yes'), ('initial_scale_std', (0.1, 0.0, 0.1)),
    ('scale_noise_density', (0.001, float('nan'), 0.001))])
def test_config_rejects_invalid_values_naming_the_field(field, value):
    with pytest.raises(ConfigError) as error:
        EkfConfig(**{field: value})
    message = str(error.value)
    assert field in message and '\n' not in message


def test_config_from_mapping_rejects_unknown_keys():
    assert EkfConfig.from_mapping({'gate_probability': 0.95}).gate_probability == 0.95
    with pytest.raises(ConfigError, match='gate_prob'):
        EkfConfig.from_mapping({'gate_prob': 0.95})


def test_gate_threshold_is_the_chi2_quantile():
    for p in (0.5, 0.9, 0.95, 0.99, 0.999):
        assert chi2_threshold_2dof(p) == pytest.approx(chi2.ppf(p, 2), rel=1e-12)
    assert EkfConfig(gate_probability=0.99).gate_threshold == pytest.approx(9.2103404, rel=1e-7)


# --- models ---------------------------------------------------------------------------------

def test_motion_jacobian_matches_central_differences():
    rng = np.random.default_rng(1)
    eps = 1e-6
    for _ in range(50):
        x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi)])
        delta = rng.normal(0.0, [0.2, 0.2, 0.3])
        numeric = central_difference_jacobian(lambda v: motion_model(v, delta), x, eps)
        np.testing.assert_allclose(motion_jacobian(x, delta), numeric, atol=1e-8)


def test_scaled_motion_jacobian_matches_central_differences():
    """F (6x6) of the scale-augmented model, scales included, against finite differences."""
    rng = np.random.default_rng(11)
    eps = 1e-6
    for _ in range(50):
        x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi),
                      *rng.uniform(0.7, 1.3, 3)])
        delta = rng.normal(0.0, [0.2, 0.2, 0.3])
        numeric = central_difference_jacobian(lambda v: scaled_motion_model(v, delta), x, eps)
        np.testing.assert_allclose(scaled_motion_jacobian(x, delta), numeric, atol=1e-8)


def test_scaled_motion_is_the_pose_composed_with_the_scaled_increment():
    x = np.array([1.0, -0.5, 0.7, 0.98, 0.90, 1.10])
    delta = np.array([0.02, -0.01, 0.03])
    c, s = math.cos(0.7), math.sin(0.7)
    expected = [1.0 + 0.98 * 0.02 * c + 0.90 * 0.01 * s, -0.5 + 0.98 * 0.02 * s - 0.90 * 0.01 * c,
                0.7 + 1.10 * 0.03, 0.98, 0.90, 1.10]
    np.testing.assert_allclose(scaled_motion_model(x, delta), expected, atol=1e-15)
    # Unit scales: exactly the three-state model.
    unit = np.array([1.0, -0.5, 0.7, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(scaled_motion_model(unit, delta)[:3], motion_model(unit, delta))
    np.testing.assert_array_equal(scaled_motion_jacobian(unit, delta)[:3, :3],
                                  motion_jacobian(unit, delta))


def test_closed_form_single_predict_with_scales():
    """Heading 0, scales and pose uncorrelated: P' = F P F^T + Q written out by hand."""
    sigma_pose, sigma_scale = 0.01, 0.1
    config = EkfConfig(noise_density=(0.01, 0.006, 0.02), noise_per_distance=(0.0, 0.0, 0.0),
                       initial_covariance_diagonal=(sigma_pose,) * 3,
                       initial_scale_std=(sigma_scale,) * 3,
                       scale_noise_density=(0.001, 0.002, 0.003))
    ekf = LandmarkEkf(config, (1.0, 2.0, 0.0))
    dx, dy, dth, dt = 0.02, -0.01, 0.03, 0.05
    assert ekf.predict((dx, dy, dth), dt).accepted
    np.testing.assert_allclose(ekf.x, [1.0 + dx, 2.0 + dy, dth, 1.0, 1.0, 1.0], atol=1e-15)
    v2 = sigma_scale ** 2
    q = np.square(config.noise_density) * dt
    # With theta = 0 and s = 1: x' = x + s_x dx - theta dy ..., so
    # var x' = Pxx + dy^2 Ptt + dx^2 v2 + qx, cov(x', y') = -dy dx Ptt, var th' = Ptt + dth^2 v2 + qt
    expected = np.zeros((6, 6))
    expected[0, 0] = sigma_pose + dy * dy * sigma_pose + dx * dx * v2 + q[0]
    expected[1, 1] = sigma_pose + dx * dx * sigma_pose + dy * dy * v2 + q[1]
    expected[0, 1] = expected[1, 0] = -dy * dx * sigma_pose
    expected[0, 2] = expected[2, 0] = -dy * sigma_pose
    expected[1, 2] = expected[2, 1] = dx * sigma_pose
    expected[2, 2] = sigma_pose + dth * dth * v2 + q[2]
    expected[0, 3] = expected[3, 0] = dx * v2
    expected[1, 4] = expected[4, 1] = dy * v2
    expected[2, 5] = expected[5, 2] = dth * v2
    for i, density in enumerate(config.scale_noise_density):
        expected[3 + i, 3 + i] = v2 + density ** 2 * dt
    np.testing.assert_allclose(ekf.P, expected, atol=1e-15)
    np.testing.assert_array_equal(ekf.pose_covariance, ekf.P[:3, :3])


def test_landmark_update_with_scales_pads_h_and_moves_the_scales_only_through_correlation():
    """H is zero on the scales; the same detection moves the pose exactly as the three-state
    filter does when the pose and the scales are uncorrelated, and the scales not at all;
    after a prediction they are correlated and the update corrects them too."""
    posts = [[2.0, 0.5]]
    z = (2.1, 0.3)
    six = LandmarkEkf(EkfConfig(), (0.0, 0.0, 0.0), posts=posts)
    three = LandmarkEkf(EkfConfig(**THREE_STATES), (0.0, 0.0, 0.0), posts=posts)
    assert six.update(z, 0).accepted and three.update(z, 0).accepted
    np.testing.assert_array_equal(six.H[:, 3:], 0.0)
    np.testing.assert_allclose(six.x[:3], three.x, atol=1e-15)
    np.testing.assert_allclose(six.P[:3, :3], three.P, atol=1e-15)
    np.testing.assert_array_equal(six.x[3:], 1.0)
    assert six.nis == pytest.approx(three.nis, rel=1e-12)
    # Driving forward correlates x with s_x: a post closer than predicted lowers s_x.
    ekf = LandmarkEkf(EkfConfig(), (0.0, 0.0, 0.0), posts=[[3.0, 0.0]])
    for _ in range(20):
        ekf.predict((0.05, 0.0, 0.0), 0.05)            # odometry says 1 m
    assert ekf.P[0, 3] > 0.0
    truth = (0.9, 0.0, 0.0)                            # the body went 0.9 m
    assert ekf.update(measurement_model(truth, (3.0, 0.0)), 0).accepted
    assert ekf.scales[0] < 0.99 and ekf.x[0] < 0.99
    assert np.linalg.eigvalsh(ekf.P).min() > 0.0 and np.array_equal(ekf.P, ekf.P.T)


def test_motion_model_is_the_seed_euler_step_and_the_se2_composition():
    x, twist, dt = np.array([1.0, -0.5, 0.7]), np.array([0.3, -0.2, 0.4]), 0.05
    vx, vy, w = twist
    c, s = math.cos(x[2]), math.sin(x[2])
    seed = x + np.array([(vx * c - vy * s) * dt, (vx * s + vy * c) * dt, w * dt])
    np.testing.assert_allclose(motion_model(x, twist * dt), seed, atol=1e-15)
    np.testing.assert_allclose(motion_model(x, twist * dt), compose(x, twist * dt), atol=1e-15)
    F_seed = np.array([[1, 0, (-vx * s - vy * c) * dt], [0, 1, (vx * c - vy * s) * dt], [0, 0, 1]])
    np.testing.assert_allclose(motion_jacobian(x, twist * dt), F_seed, atol=1e-15)


def test_measurement_jacobian_matches_central_differences():
    rng = np.random.default_rng(2)
    eps = 1e-6
    for _ in range(50):
        x = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
        direction = rng.uniform(-math.pi, math.pi)
        post = x[:2] + rng.uniform(0.5, 4.0) * np.array([math.cos(direction), math.sin(direction)])
        numeric = np.empty((2, 3))
        for j in range(3):
            step = np.zeros(3)
            step[j] = eps
            diff = measurement_model(x + step, post) - measurement_model(x - step, post)
            diff[1] = wrap_angle(diff[1])
            numeric[:, j] = diff / (2 * eps)
        np.testing.assert_allclose(measurement_jacobian(x, post), numeric, atol=1e-7)


def test_process_noise_is_designed_in_the_body_frame():
    theta = 0.8
    body = (0.04, 0.01, 0.002)
    G = np.eye(3)
    G[:2, :2] = rotation(theta)
    np.testing.assert_allclose(body_to_map_noise(theta, body), G @ np.diag(body) @ G.T, atol=1e-15)
    config = EkfConfig()
    q, k = np.array(config.noise_density), np.array(config.noise_per_distance)
    delta, dt = np.array([0.02, -0.01, 0.03]), 0.05
    expected = G @ np.diag(q ** 2 * dt + k ** 2 * np.abs(delta)) @ G.T
    np.testing.assert_allclose(config.process_covariance(theta, delta, dt), expected, atol=1e-15)


def test_partial_steps_add_the_per_step_noise_once():
    """Predicting to a scan stamp between odometry messages (count_as_step=False) adds no
    per-step Q: the seed's Q stays once per odometry message. per_second ignores the flag."""
    delta, dt = np.array([0.01, 0.0, 0.02]), 0.03
    for config, expect_q in ((EkfConfig.seed(), False), (EkfConfig(**THREE_STATES), True)):
        ekf = LandmarkEkf(config, START)
        P0 = ekf.P.copy()
        F = motion_jacobian(ekf.x, delta)
        ekf.predict(delta, dt, count_as_step=False)
        Q = config.process_covariance(START[2], delta, dt) if expect_q else np.zeros((3, 3))
        np.testing.assert_allclose(ekf.P, F @ P0 @ F.T + Q, atol=1e-15)
    ekf = LandmarkEkf(EkfConfig.seed(), START)
    ekf.predict(delta, dt)
    np.testing.assert_allclose(ekf.Q, EkfConfig.seed().step_covariance)


def test_per_second_noise_does_not_depend_on_the_odometry_rate():
    """1 s of the same motion predicted at 10 Hz and at 100 Hz: the per-second model gives
    nearly the same covariance (differences only from the F coupling), the seed's per-step
    model ten times more."""
    twist = np.array([0.3, 0.1, 0.2])

    def covariance_after_one_second(config, rate):
        ekf = LandmarkEkf(config, START)
        for _ in range(rate):
            ekf.predict_velocity(twist, 1.0 / rate)
        return ekf.P - config.initial_covariance

    per_second = [covariance_after_one_second(EkfConfig(), rate) for rate in (10, 100)]
    assert np.trace(per_second[0]) == pytest.approx(np.trace(per_second[1]), rel=0.03)
    per_step = [covariance_after_one_second(EkfConfig.seed(), rate) for rate in (10, 100)]
    assert np.trace(per_step[1]) > 8.0 * np.trace(per_step[0])


# --- single updates -------------------------------------------------------------------------

def test_closed_form_update_with_one_post_straight_ahead():
    """The textbook (additive) EKF update, invariant_update off."""
    sigma2, d = 0.04, 2.0
    config = EkfConfig(range_std=0.1, bearing_std=0.05, invariant_update=False, **THREE_STATES)
    r2, b2 = 0.1 ** 2, 0.05 ** 2
    ekf = LandmarkEkf(config, (0.0, 0.0, 0.0), initial_covariance=sigma2 * np.eye(3),
                      posts=[[d, 0.0]])
    dr, db = 0.05, 0.02
    result = ekf.update((d + dr, db), 0)
    assert result.accepted
    # H = [[-1, 0, 0], [0, -1/d, -1]]: S is diagonal.
    s0, s1 = sigma2 + r2, sigma2 / d ** 2 + sigma2 + b2
    np.testing.assert_allclose(ekf.S, np.diag([s0, s1]), atol=1e-15)
    K = sigma2 * np.array([[-1 / s0, 0], [0, -1 / (d * s1)], [0, -1 / s1]])
    np.testing.assert_allclose(ekf.K, K, atol=1e-15)
    x_post = [-sigma2 * dr / s0, -sigma2 * db / (d * s1), -sigma2 * db / s1]
    np.testing.assert_allclose(ekf.x, x_post, atol=1e-15)
    s4 = sigma2 ** 2
    P = np.array([[sigma2 - s4 / s0, 0, 0],
                  [0, sigma2 - s4 / (d ** 2 * s1), -s4 / (d * s1)],
                  [0, -s4 / (d * s1), sigma2 - s4 / s1]])
    np.testing.assert_allclose(ekf.P, P, atol=1e-15)
    assert result.nis == pytest.approx(dr ** 2 / s0 + db ** 2 / s1, rel=1e-12)
    np.testing.assert_allclose(ekf.x_post, ekf.x)
    np.testing.assert_allclose(ekf.P_prior, sigma2 * np.eye(3))


def test_bearing_innovation_wraps_across_pi():
    # Post straight behind: predicted bearing +pi; detections just either side of +-pi.
    ekf = LandmarkEkf(EkfConfig(), (0.0, 0.0, 0.0), posts=[[-2.0, 0.0]])
    for measured, expected in ((-math.pi + 0.01, 0.01), (math.pi - 0.01, -0.01)):
        ekf.reset((0.0, 0.0, 0.0))
        result = ekf.update_landmark((2.0, measured))
        assert result.accepted
        assert result.innovation[1] == pytest.approx(expected, abs=1e-12)
        assert abs(wrap_angle(ekf.x[2])) < 0.01 and abs(ekf.x[1]) < 0.01
    # And the heading estimate itself stays in (-pi, pi] when an update crosses it.
    ekf.reset((0.0, 0.0, math.pi - 0.001))
    ekf.update((2.0, -math.pi + 0.05), (-2.0, 0.0))
    assert -math.pi < ekf.x[2] <= math.pi


def test_joseph_form_keeps_the_covariance_symmetric_positive_definite():
    """A vague prior and very accurate detections, hundreds of updates: the short form
    (I-KH)P loses definiteness here at once; the filter's covariance stays symmetric PD."""
    rng = np.random.default_rng(3)
    posts = np.array([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.5]])
    config = EkfConfig(range_std=1e-5, bearing_std=1e-6, association='l1')
    ekf = LandmarkEkf(config, (0.1, -0.2, 0.3), initial_covariance=np.diag([1e4, 1e4, 10.0]),
                      posts=posts)
    P_short = ekf.P[:3, :3].copy()   # the reference short form, on the pose block
    short_form_failed = False
    for i in range(300):
        post = posts[i % 3]
        z = measurement_model(ekf.x, post) + rng.normal(0, [1e-5, 1e-6])
        H = measurement_jacobian(ekf.x, post)
        K_short = P_short @ H.T @ np.linalg.inv(H @ P_short @ H.T + config.measurement_covariance)
        P_short = (np.eye(3) - K_short @ H) @ P_short
        short_form_failed |= bool(np.linalg.eigvalsh(0.5 * (P_short + P_short.T)).min() <= 0.0)
        assert ekf.update(z, i % 3).accepted
        assert np.array_equal(ekf.P, ekf.P.T)
        assert np.linalg.eigvalsh(ekf.P).min() > 0.0
    assert short_form_failed   # the scenario is a real stress for the covariance update


@pytest.mark.parametrize('size', [3, 6])
def test_positive_definite_check_agrees_with_numpy_cholesky(size):
    """The filter's own PD test (Sylvester on 3x3, written-out elimination on 6x6) against
    np.linalg.cholesky on seeded symmetric matrices: plain ones, ones with an eigenvalue set
    to -1e-3, -1e-10 or 1e-8 (near-singular; entries are ~1 to 10) and ones with a NaN or an
    inf in a symmetric pair of entries. Eigenvalues within round-off of zero (~1e-14 here) are
    left out: there the data do not decide the sign, and the 3x3 determinant and Cholesky
    differ now and then."""
    rng = np.random.default_rng(11)
    kinds = {'pd': 0, 'not pd': 0, 'non-finite': 0}
    for trial in range(3000):
        A = rng.normal(size=(size, size))
        P = A @ A.T
        if trial % 3 == 0:
            w, V = np.linalg.eigh(P)
            w[rng.integers(size)] = rng.choice([-1e-3, -1e-10, 1e-8])
            P = V @ np.diag(w) @ V.T
        P = 0.5 * (P + P.T)
        if trial % 7 == 0:
            i, j = rng.integers(size, size=2)
            P[i, j] = P[j, i] = rng.choice([np.nan, np.inf, -np.inf])
        expected = positive_definite_cholesky(P)   # np.linalg.cholesky
        kinds['non-finite' if not np.isfinite(P).all() else 'pd' if expected else 'not pd'] += 1
        assert ekf_module.positive_definite(P) == expected, (trial, P)
    assert min(kinds.values()) > 300   # every kind was exercised


def test_covariance_grows_without_landmarks_and_an_update_shrinks_it():
    for config in (EkfConfig(), EkfConfig.seed()):
        ekf = LandmarkEkf(config, START, posts=[[0.0, 3.0]])
        traces = [np.trace(ekf.P)]
        for _ in range(100):
            assert ekf.predict_velocity((0.2, 0.1, 0.3), 0.05).accepted
            traces.append(np.trace(ekf.P))
        assert np.all(np.diff(traces) > 0.0)
        prior = ekf.P.copy()
        z = measurement_model(ekf.x, (0.0, 3.0))
        assert ekf.update_landmark(z).accepted
        assert np.trace(ekf.P) < np.trace(prior)
        assert np.linalg.eigvalsh(prior - ekf.P).min() > -1e-15   # P_post <= P_prior


# --- data association -----------------------------------------------------------------------

def test_far_outlier_is_rejected_and_state_untouched():
    ekf = LandmarkEkf(EkfConfig(), (0.0, 0.0, 0.0), posts=[[2.0, 0.0], [0.0, 2.0]])
    x, P = ekf.x.copy(), ekf.P.copy()
    result = ekf.update_landmark((5.0, -2.0))
    assert result.status == REJECTED and result.reason
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, P)
    # Inside the gate it is accepted.
    assert ekf.update_landmark((2.05, 0.02)).status == ACCEPTED


def test_gate_follows_the_mahalanobis_distance():
    # Post straight ahead, diagonal P, no bearing error: d2 = dr^2 / (P_xx + R_rr) exactly.
    ekf = LandmarkEkf(EkfConfig(), (0.0, 0.0, 0.0), posts=[[2.0, 0.0]])
    s_range = ekf.P[0, 0] + EkfConfig().range_std ** 2
    gate = EkfConfig().gate_threshold
    inside = math.sqrt(gate * s_range) * 0.99
    outside = math.sqrt(gate * s_range) * 1.01
    assert ekf.associate((2.0 + inside, 0.0)).status == ACCEPTED
    assert ekf.associate((2.0 + outside, 0.0)).status == REJECTED


def test_two_equally_compatible_posts_are_ambiguous():
    ekf = LandmarkEkf(EkfConfig(), (0.0, 0.0, 0.0), posts=[[2.0, 0.05], [2.0, -0.05]])
    result = ekf.update_landmark((math.hypot(2.0, 0.05), 0.0))
    assert result.status == AMBIGUOUS_POST and '0' in result.reason and '1' in result.reason
    np.testing.assert_array_equal(ekf.pose, (0.0, 0.0, 0.0))
    # A clearly worse runner-up is not ambiguous.
    ekf.set_posts([[2.0, 0.0], [2.0, -1.5]])
    assert ekf.update_landmark((2.0, 0.0)).status == ACCEPTED


def test_a_post_matched_twice_in_one_scan_is_ambiguous():
    detections = [(2.0, 0.0), (2.01, 0.01), (2.5, math.pi / 2)]
    posts = [[2.0, 0.0], [0.0, 2.5]]
    ekf = LandmarkEkf(EkfConfig(association='mahalanobis', **SEED_R), (0.0, 0.0, 0.0),
                      posts=posts)
    results = ekf.update_scan(detections)
    assert [r.status for r in results] == [ACCEPTED, AMBIGUOUS_POST, ACCEPTED]
    assert [r.post for r in results] == [0, 0, 1]
    # Joint association: one post makes one detection, so the second one near post 0 is
    # clutter; the better fit (the first) is the post.
    joint = LandmarkEkf(EkfConfig(**SEED_R), (0.0, 0.0, 0.0), posts=posts)
    results = joint.update_scan(detections)
    assert [r.status for r in results] == [ACCEPTED, REJECTED, ACCEPTED]
    assert [r.post for r in results] == [0, 0, 1]
    # The seed (L1) applies every detection on its own.
    seed = LandmarkEkf(EkfConfig.seed(), (0.0, 0.0, 0.0), posts=[[2.0, 0.0], [0.0, 2.5]])
    assert [r.status for r in seed.update_scan(detections)] == [ACCEPTED] * 3


def _brute_force(ekf, z, R):
    """Every post's squared Mahalanobis distance and L1 score, with np.linalg (reference)."""
    d2, l1 = [], []
    for post in ekf.posts:
        y = np.array(z) - measurement_model(ekf.x, post)
        y[1] = wrap_angle(y[1])
        H = measurement_jacobian(ekf.x, post)
        S = H @ ekf.P[:3, :3] @ H.T + R    # H is zero on any scale states
        d2.append(float(y @ np.linalg.solve(S, y)))
        l1.append(abs(y[0]) + abs(y[1]))
    return np.array(d2), np.array(l1)


def test_association_matches_a_brute_force_reference():
    """The prefiltered association gives the same decision as evaluating every post."""
    rng = np.random.default_rng(4)
    config = EkfConfig(measurement_noise='detector')   # a correlated R per detection
    gate, margin = config.gate_threshold, config.ambiguity_margin
    counts = {ACCEPTED: 0, REJECTED: 0, AMBIGUOUS_POST: 0}
    for trial in range(400):
        posts = seeded_posts(rng)
        pose = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi)])
        A = rng.normal(size=(3, 3)) * rng.uniform(0.01, 0.5)
        ekf = LandmarkEkf(config, pose, initial_covariance=A @ A.T + 1e-4 * np.eye(3), posts=posts)
        true_pose = pose + rng.normal(0, 0.1, 3)
        if trial % 3:
            z = exact_detection(true_pose, posts[rng.integers(16)]) + rng.normal(0, [0.1, 0.08])
        else:   # clutter
            z = np.array([rng.uniform(0.2, 6.0), rng.uniform(-math.pi, math.pi)])
        B = rng.normal(size=(2, 2)) * [[0.1], [0.05]]
        R = B @ B.T + np.diag([1e-4, 1e-4])
        d2, _ = _brute_force(ekf, z, R)
        order = np.argsort(d2)
        if d2[order[0]] > gate:
            expected = REJECTED
        elif d2[order[1]] < d2[order[0]] + margin:
            expected = AMBIGUOUS_POST
        else:
            expected = ACCEPTED
        association = ekf.associate(z, R)
        assert association.status == expected, trial
        if expected != REJECTED:
            assert association.post == order[0]
            assert association.mahalanobis2 == pytest.approx(d2[order[0]], rel=1e-9)
        counts[expected] += 1
    assert min(counts.values()) >= 20, counts   # every branch exercised


def test_l1_association_picks_the_seeds_choice():
    rng = np.random.default_rng(5)
    config = EkfConfig.seed()
    disagreements = 0
    for _ in range(200):
        posts = seeded_posts(rng)
        ekf = LandmarkEkf(config, (0.3, -0.2, 1.0), posts=posts)
        z = (rng.uniform(0.5, 5.0), rng.uniform(-math.pi, math.pi))
        d2, l1 = _brute_force(ekf, z, config.measurement_covariance)
        association = ekf.associate(z)
        assert association.status == ACCEPTED          # the seed never gates
        assert association.post == int(np.argmin(l1))
        disagreements += int(np.argmin(l1) != np.argmin(d2))
    assert disagreements > 0   # the two scores do differ on some detections


# --- run-time input checks -------------------------------------------------------------------

def test_initial_pose_is_required_and_used():
    with pytest.raises(TypeError):
        LandmarkEkf(EkfConfig())                           # no silent origin
    with pytest.raises(TypeError):
        EkfLocalizer(EkfConfig())
    with pytest.raises(ConfigError):
        LandmarkEkf(EkfConfig(), (float('nan'), 0.0, 0.0))
    localizer = EkfLocalizer(EkfConfig(), START, posts=[[0.0, 0.0]])
    np.testing.assert_allclose(localizer.pose, START)
    assert localizer.on_odometry(10.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).accepted
    assert localizer.on_odometry(10.05, (0.01, 0.0, 0.0), (0.2, 0.0, 0.0)).accepted
    np.testing.assert_allclose(localizer.pose, compose(START, (0.01, 0.0, 0.0)), atol=1e-15)
    np.testing.assert_allclose(localizer.map_to_odom(), START, atol=1e-15)


def test_nan_inputs_are_refused_and_the_state_stays_finite():
    ekf = LandmarkEkf(EkfConfig(), START, posts=[[0.0, 3.0]])
    nan = float('nan')
    assert not ekf.predict((nan, 0.0, 0.0), 0.05).accepted
    assert not ekf.predict((0.0, 0.0, 0.0), -0.05).accepted
    assert not ekf.predict_velocity((0.1, float('inf'), 0.0), 0.05).accepted
    for z in ((nan, 0.0), (2.0, nan), (-1.0, 0.0), (0.0, 0.0), (1.0,)):
        assert ekf.update_landmark(z).status == INVALID
        assert ekf.update(z, 0).status == INVALID
    assert ekf.update_landmark((2.0, 0.0), R=np.full((2, 2), nan)).status == INVALID
    assert ekf.update_landmark((2.0, 0.0), R=np.diag([1.0, -1.0])).status == INVALID
    np.testing.assert_array_equal(ekf.x, LandmarkEkf(EkfConfig(), START).x)

    localizer = EkfLocalizer(EkfConfig(), START, posts=[[0.0, 3.0]])
    assert localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0)).accepted
    for stamp, pose, twist in ((nan, (0, 0, 0), (0, 0, 0)), (0.1, (nan, 0, 0), (0, 0, 0)),
                               (0.1, (0, 0, 0), (0, 0, nan)), (0.1, (0, 0), (0, 0, 0))):
        result = localizer.on_odometry(stamp, pose, twist)
        assert not result.accepted and result.reason
    assert not localizer.on_landmarks(nan, [(1.0, 0.0)]).accepted
    # Stamped at the odometry, so applied now (a scan stamped after it would wait for the next).
    result = localizer.on_landmarks(0.0, [(nan, 0.0), (1.0, nan), (1.0, 0.0)])
    assert result.accepted and len(result.updates) == 3
    assert all(u.status == INVALID for u in result.updates[:2])
    assert np.isfinite(localizer.pose).all() and np.isfinite(localizer.covariance).all()
    counters = localizer.counters
    assert counters.odometry_refused == 4 and counters.scans_refused == 1
    assert counters.invalid == 2


def test_stamps_going_backwards_are_refused_and_old_scans_dropped():
    config = EkfConfig(buffer_duration=0.5)
    localizer = EkfLocalizer(config, START, posts=[[-2.0, 4.0]])
    assert not localizer.on_landmarks(0.0, [(2.0, 0.0)]).accepted     # before any odometry
    for k in range(21):
        assert localizer.on_odometry(k * 0.05, (0, 0, 0), (0, 0, 0)).accepted
    result = localizer.on_odometry(0.5, (0, 0, 0), (0, 0, 0))         # duplicate stamp
    assert not result.accepted and 'already' in result.reason
    result = localizer.on_odometry(0.1, (0, 0, 0), (0, 0, 0))         # beyond the buffer
    assert not result.accepted and 'buffer' in result.reason
    result = localizer.on_landmarks(0.2, [(2.0, 0.0)])                 # scan beyond the buffer
    assert not result.accepted and 'buffer' in result.reason
    counters = localizer.counters
    assert counters.odometry_refused == 2 and counters.scans_dropped == 2
    no_map = EkfLocalizer(config, START)
    no_map.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
    result = no_map.on_landmarks(0.0, [(2.0, 0.0)])
    assert not result.accepted and 'map' in result.reason
    assert not no_map.set_map([[float('nan'), 0.0]]).accepted
    assert no_map.set_map([[0.0, 0.0], [1.0, 1.0]]).accepted and no_map.has_map


def test_scans_too_far_ahead_of_odometry_are_dropped():
    localizer = EkfLocalizer(EkfConfig(buffer_duration=0.5), START, posts=[[-2.0, 4.0]])
    localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
    result = localizer.on_landmarks(0.6, [(2.0, 0.0)])
    assert not result.accepted and 'ahead' in result.reason
    assert localizer.on_landmarks(0.4, [(2.0, 0.0)]).accepted
    assert localizer.counters.scans_dropped == 1


def test_arrival_timing_applies_scans_to_the_latest_state():
    """The seed's timing: no prediction to the scan stamp, whatever it is."""
    posts = [[-2.0, 4.0]]
    localizer = EkfLocalizer(EkfConfig.seed(), START, posts=posts)
    localizer.on_odometry(0.0, (0, 0, 0), (0.2, 0.0, 0.0))
    localizer.on_odometry(0.05, (0.01, 0, 0), (0.2, 0.0, 0.0))
    ekf = LandmarkEkf(EkfConfig.seed(), START, posts=posts)
    ekf.predict_velocity((0.2, 0.0, 0.0), 0.05)
    z = (2.05, 0.01)
    result = localizer.on_landmarks(0.02, [z])
    assert result.accepted and result.late and localizer.counters.scans_late == 1
    ekf.update_landmark(z)
    np.testing.assert_allclose(localizer.pose, ekf.x, atol=1e-15)
    np.testing.assert_allclose(localizer.covariance, ekf.P, atol=1e-15)


def test_reset_restarts_from_a_new_pose_at_the_next_odometry():
    localizer = EkfLocalizer(EkfConfig(), START, posts=[[0.0, 0.0]])
    localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
    localizer.on_odometry(0.05, (0.01, 0, 0), (0.2, 0, 0))
    localizer.reset((1.0, 1.0, 0.0))
    assert not localizer.initialized
    assert localizer.on_odometry(0.02, (5.0, 5.0, 1.0), (0, 0, 0)).accepted   # new time base
    np.testing.assert_allclose(localizer.pose, (1.0, 1.0, 0.0))
    np.testing.assert_allclose(localizer.filter.P[:3, :3],
                               np.diag(EkfConfig().initial_covariance_diagonal))
    np.testing.assert_allclose(localizer.covariance, invariant_pose_covariance(
        localizer.pose, localizer.filter.P[:3, :3]), atol=1e-15)      # what is published
    with pytest.raises(ConfigError):
        localizer.reset((0.0, float('inf'), 0.0))


# --- time handling --------------------------------------------------------------------------

def _odometry_sequence(rng, n=30, dt=0.05):
    """Stamped odometry poses (odom) and twists of a robot driving with a noisy twist."""
    pose, out = np.zeros(3), []
    for k in range(n):
        twist = np.array([0.3, 0.1, 0.4]) + rng.normal(0, 0.05, 3)
        pose = compose(pose, twist * dt)
        out.append((0.05 * (k + 1), pose.copy(), twist))
    return out


def _delay_scans(in_order, by):
    """Arrival order where each scan comes after the next `by` odometry messages."""
    late_order = list(in_order)
    for i in range(len(late_order) - 1, -1, -1):
        if late_order[i][0] == 'scan':
            event = late_order.pop(i)
            late_order.insert(min(i + by, len(late_order)), event)
    return late_order


@pytest.mark.parametrize('motion_model', ['pose_increment', 'velocity'])
@pytest.mark.parametrize('arrival', ['three_odometry_late', 'all_at_the_end_reversed'])
def test_late_scan_gives_the_in_order_posterior(motion_model, arrival):
    rng = np.random.default_rng(6)
    posts = np.array([[0.0, 4.0], [-4.0, 2.0], [-1.0, 0.0], [1.0, 3.0]])
    config = EkfConfig(motion_model=motion_model, buffer_duration=2.0, **SEED_R)
    odometry = _odometry_sequence(rng)
    # Scans stamped between odometry messages, with plausible detections and one clutter.
    scans = []
    for stamp in (0.42, 0.73, 1.01, 1.24):
        truth = compose(START, odometry[int(stamp / 0.05) - 1][1])
        detections = [exact_detection(truth, p) + rng.normal(0, [0.02, 0.01]) for p in posts]
        scans.append((stamp, detections + [(4.5, 2.0)]))

    def run(events):
        localizer = EkfLocalizer(config, START, posts=posts)
        localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
        lates = 0
        for kind, item in events:
            handler = localizer.on_odometry if kind == 'odom' else localizer.on_landmarks
            result = handler(*item)
            assert result.accepted
            lates += result.late
        return localizer, lates

    in_order = sorted([('odom', o) for o in odometry] + [('scan', s) for s in scans],
                      key=lambda e: e[1][0])
    if arrival == 'three_odometry_late':
        late_order = _delay_scans(in_order, 3)
    else:   # every scan after all the odometry, newest first: each one replays the others
        late_order = [('odom', o) for o in odometry] + [('scan', s) for s in reversed(scans)]
    reference, lates_ref = run(in_order)
    delayed, lates = run(late_order)
    assert lates_ref == 0 and lates == len(scans)
    assert delayed.counters.scans_late == len(scans)
    np.testing.assert_allclose(delayed.pose, reference.pose, atol=1e-9, rtol=0)
    np.testing.assert_allclose(delayed.covariance, reference.covariance, atol=1e-9, rtol=0)
    # The whole state too: the odometry scales are rewound and replayed with the pose.
    np.testing.assert_allclose(delayed.filter.x, reference.filter.x, atol=1e-9, rtol=0)
    np.testing.assert_allclose(delayed.filter.P, reference.filter.P, atol=1e-9, rtol=0)
    # Replays re-apply buffered scans: the landmark counters must not count them twice.
    for field in ('accepted', 'rejected', 'ambiguous', 'invalid'):
        assert getattr(delayed.counters, field) == getattr(reference.counters, field)
    assert reference.counters.accepted > 0 and reference.counters.rejected == len(scans)
    # The scans did correct the estimate (not a vacuous equality).
    dead_reckoning = EkfLocalizer(config, START, posts=posts)
    dead_reckoning.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
    for item in odometry:
        dead_reckoning.on_odometry(*item)
    assert np.abs(dead_reckoning.covariance - reference.covariance).max() > 1e-4


def test_odometry_arriving_after_a_newer_scan_is_inserted_before_it():
    posts = np.array([[0.0, 4.0], [-4.0, 2.0]])
    odometry = _odometry_sequence(np.random.default_rng(7), n=6)
    scan = (0.17, [exact_detection(compose(START, odometry[2][1]), p) for p in posts])

    def run(order):
        localizer = EkfLocalizer(EkfConfig(), START, posts=posts)
        localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
        for kind, item in order:
            (localizer.on_odometry if kind == 'odom' else localizer.on_landmarks)(*item)
        return localizer

    odom_events = [('odom', o) for o in odometry]
    reference = run(odom_events[:3] + [('scan', scan)] + odom_events[3:])   # 0.15, 0.17, 0.20
    swapped = run(odom_events[:2] + [('scan', scan)] + odom_events[2:])     # 0.17 before 0.15
    np.testing.assert_allclose(swapped.pose, reference.pose, atol=1e-12, rtol=0)
    np.testing.assert_allclose(swapped.covariance, reference.covariance, atol=1e-12, rtol=0)
    # The scan waited for the odometry that covers its stamp: nothing had to be replayed.
    assert swapped.counters.odometry_late == 0 and swapped.counters.scans_late == 0


def test_scan_between_odometry_is_applied_at_its_stamp():
    """A scan stamped after the newest odometry waits for the next one, then is applied at
    the odometry pose interpolated at its stamp: with a constant twist, exactly where the
    robot was, and the whole step still composes to the odometry's increment."""
    posts = np.array([[0.0, 5.0]])
    localizer = EkfLocalizer(EkfConfig(), START, posts=posts)
    twist = np.array([0.4, 0.0, 0.0])
    localizer.on_odometry(0.0, (0, 0, 0), twist)
    truth_at_scan = compose(START, twist * 0.03)
    waiting = localizer.on_landmarks(0.03, [exact_detection(truth_at_scan, posts[0])])
    assert waiting.accepted and waiting.pending and waiting.updates == ()
    assert localizer.stamp == 0.0 and localizer.pending_scans == 1
    np.testing.assert_array_equal(localizer.pose, START)         # nothing extrapolated
    result = localizer.on_odometry(0.05, compose((0, 0, 0), twist * 0.05), twist)
    assert localizer.pending_scans == 0 and [s for s, _ in result.scans] == [0.03]
    update = result.scans[0][1][0]
    assert update.accepted and update.nis == pytest.approx(0.0, abs=1e-20)
    assert localizer.stamp == 0.05
    np.testing.assert_allclose(localizer.pose, compose(START, twist * 0.05), atol=1e-12)


def test_scan_between_odometry_sees_the_pose_on_the_arc_while_turning():
    """Interpolation along the constant-twist arc between the two odometry poses (what the
    odometry integrates), not a straight line: exact on a turn."""
    posts = np.array([[0.0, 5.0], [4.0, 1.0]])
    twist = np.array([0.3, -0.1, 0.8])
    localizer = EkfLocalizer(EkfConfig(), START, posts=posts)
    localizer.on_odometry(0.0, (0, 0, 0), twist)
    truth_at_scan = compose(START, integrate_exact((0, 0, 0), twist * 0.07))
    assert localizer.on_landmarks(0.07, [exact_detection(truth_at_scan, p)
                                         for p in posts]).pending
    result = localizer.on_odometry(0.1, integrate_exact((0, 0, 0), twist * 0.1), twist)
    assert all(u.accepted and u.nis == pytest.approx(0.0, abs=1e-18)
               for u in result.scans[0][1])


def test_odometry_behind_the_scans_gives_the_in_order_estimate_through_a_start():
    """The square's error spikes: odometry reaching the filter several messages behind the scans
    while the robot accelerates. A scan applied at a constant-velocity extrapolation of the
    last twist saw the robot centimetres from where it was (with nothing in P for it); each
    scan now waits for the odometry that covers it, so every estimate is the in-order one."""
    posts = np.array([[0.0, 4.0], [-4.0, 2.0], [-1.0, 0.0], [1.0, 3.0], [3.0, -2.0]])
    config = EkfConfig()
    dt, pose, odometry = 0.05, np.zeros(3), []
    for k in range(1, 41):   # at rest for 0.5 s, then 1.5 m/s^2 up to 0.45 m/s
        speed = min(max(0.0, (k * dt - 0.5) * 1.5), 0.45)
        twist = np.array([speed, 0.5 * speed, 0.0])
        pose = compose(pose, twist * dt)
        odometry.append((k * dt, pose.copy(), twist))
    scans = [(odometry[k][0], [exact_detection(compose(START, odometry[k][1]), p)
                               for p in posts]) for k in range(1, 40, 2)]   # 10 Hz

    def run(delay):
        """Scans delivered `delay` odometry messages before the odometry of their stamp."""
        localizer = EkfLocalizer(config, START, posts=posts)
        localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
        events = [('odom', o) for o in odometry]
        for stamp, detections in scans:
            at = next(i for i, (kind, o) in enumerate(events)
                      if kind == 'odom' and o[0] == stamp)
            events.insert(max(0, at - delay), ('scan', (stamp, detections)))
        estimates = {}
        for kind, item in events:
            result = (localizer.on_odometry if kind == 'odom' else localizer.on_landmarks)(*item)
            if not result.pending:   # what the node publishes
                estimates[localizer.stamp] = localizer.pose
        return localizer, estimates

    reference, in_order = run(0)
    for delay in (1, 4, 8):
        localizer, estimates = run(delay)
        assert localizer.counters.scans_applied == len(scans)
        assert localizer.counters.odometry_late == 0 and localizer.counters.reacquisitions == 0
        assert set(estimates) == set(in_order)               # never stamped ahead of odometry
        for stamp, pose in estimates.items():
            np.testing.assert_allclose(pose, in_order[stamp], atol=1e-9)
        np.testing.assert_allclose(localizer.covariance, reference.covariance, atol=1e-15)


def test_scans_inside_an_odometry_gap_through_a_stop_and_go():
    """Odometry messages lost for 1 s while the robot slows to a stop and starts again (an
    overloaded odometry node): the scans inside the gap are applied at the pose interpolated
    between the messages around it, whose error (the robot did not keep one twist) is noise
    common to the scan's detections and is not kept in the state; the estimate stays where
    the robot is and inside its 3-sigma ellipse. Interpolating without that noise leaves
    the interpolation error in the state (the odometry then continues from the interpolated
    pose): outside 3 sigma (with Q as configured; the learned factor on Q would cover it)."""
    posts = np.array([[0.0, 4.0], [-4.0, 2.0], [-1.0, 0.0], [1.0, 3.0], [3.0, -2.0]])
    dt, pose, path = 0.005, np.zeros(3), {}
    for k in range(1, 401):
        t = round(k * dt, 9)
        speed = min(0.4, max(0.0, (t - 0.2) * 1.5), max(0.0, (0.9 - t) * 1.5)
                    + max(0.0, (t - 1.2) * 1.5))
        twist = np.array([speed, 0.5 * speed, 0.3 * speed])
        pose = compose(pose, twist * dt)
        path[t] = (pose.copy(), twist)
    odometry = [t for t in path if round(t / 0.05, 6).is_integer() and not 0.45 < t < 1.45]
    scans = [t for t in path if round(t / 0.1, 6).is_integer()]
    events = sorted([(t, 0) for t in odometry] + [(t, 1) for t in scans])

    def worst(config):
        localizer = EkfLocalizer(config, START, posts=posts)
        localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
        error, d2 = 0.0, 0.0
        for t, kind in events:
            if kind == 0:
                localizer.on_odometry(t, *path[t])
            else:
                truth = compose(START, path[t][0])
                localizer.on_landmarks(t, [exact_detection(truth, p) for p in posts])
            e = localizer.pose[:2] - compose(START, path[localizer.stamp][0])[:2]
            error = max(error, float(np.hypot(*e)))
            d2 = max(d2, float(e @ np.linalg.solve(localizer.covariance[:2, :2], e)))
        return error, d2

    error, d2 = worst(EkfConfig())
    assert error < 0.003 and d2 < 1.0
    # The contrast, with the learned factor on Q off (it would widen the covariance to the
    # error the missing interpolation noise leaves, which is its job, not this model's).
    error, d2 = worst(EkfConfig(interpolation_accel_std=(0.0, 0.0, 0.0),
                                max_process_noise_scale=1.0))
    assert error > 0.008 and d2 > 9.0


def test_interpolation_noise_is_marginalised_exactly():
    """A scan inside an odometry gap carries pose noise common to its detections: none is
    the plain update at the interpolated pose; overwhelming noise leaves the state as a scan
    with nothing in it would (the same split prediction, no update)."""
    posts = np.array([[0.0, 4.0], [-4.0, 2.0], [1.0, 3.0]])
    twist = (0.4, 0.0, 0.2)
    truth = compose(compose(START, (0.005, -0.004, 0.003)), (0.028, 0.0, 0.014))
    seen = [exact_detection(truth, p) for p in posts]

    def run(accel, detections):
        # Nearest-neighbour association: the test isolates the marginalisation. (Joint
        # association weighs each post against clutter; with a pose this uncertain the scan
        # is partly clutter, and its update is a mixture, not the update this compares.)
        localizer = EkfLocalizer(EkfConfig(interpolation_accel_std=accel,
                                           association='mahalanobis'), START, posts=posts)
        localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
        localizer.on_odometry(0.05, (0.02, 0.0, 0.01), twist)
        localizer.on_landmarks(0.07, detections)     # 0.4 of the way to the next message
        localizer.on_odometry(0.1, (0.04, 0.0, 0.02), twist)
        return localizer

    empty = run((0.0, 0.0, 0.0), [(math.nan, 0.0)])  # refused: the prediction split only
    huge = run((1e6, 1e6, 1e6), seen)
    np.testing.assert_allclose(huge.pose, empty.pose, atol=1e-9)
    np.testing.assert_allclose(huge.filter.P, empty.filter.P, rtol=1e-6, atol=1e-15)
    plain = run((0.0, 0.0, 0.0), seen)
    assert np.linalg.norm(plain.pose[:2] - empty.pose[:2]) > 1e-3     # the scan moved it
    some = run((1.0, 1.0, 1.0), seen)
    moved = np.linalg.norm(some.pose[:2] - empty.pose[:2])
    assert 0.0 < moved < np.linalg.norm(plain.pose[:2] - empty.pose[:2])
    assert np.trace(some.covariance) > np.trace(plain.covariance)


def test_map_can_change_at_run_time():
    localizer = EkfLocalizer(EkfConfig(), (0.0, 0.0, 0.0), posts=[[2.0, 0.0]])
    localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
    assert localizer.on_landmarks(0.0, [(3.0, math.pi / 2)]).updates[0].status == REJECTED
    assert localizer.set_map([[2.0, 0.0], [0.0, 3.0]]).accepted
    update = localizer.on_landmarks(0.0, [(3.0, math.pi / 2)]).updates[0]
    assert update.status == ACCEPTED and update.post == 1


def test_detector_covariance_mode():
    config = EkfConfig(measurement_noise='detector')
    posts = [[2.0, 0.0]]
    ekf = LandmarkEkf(config, (0.0, 0.0, 0.0), posts=posts)
    assert ekf.update_landmark((2.0, 0.0)).status == INVALID             # no R given
    R = np.diag([0.03 ** 2, 0.01 ** 2])
    assert ekf.update_landmark((2.05, 0.01), R=R).accepted
    np.testing.assert_allclose(ekf.R, R)
    reference = LandmarkEkf(EkfConfig(range_std=0.03, bearing_std=0.01), (0.0, 0.0, 0.0),
                            posts=posts)
    reference.update_landmark((2.05, 0.01))
    np.testing.assert_allclose(ekf.x, reference.x, atol=1e-15)
    np.testing.assert_allclose(ekf.P, reference.P, atol=1e-15)
    localizer = EkfLocalizer(config, (0.0, 0.0, 0.0), posts=posts)
    localizer.on_odometry(0.0, (0, 0, 0), (0, 0, 0))
    assert not localizer.on_landmarks(0.0, [(2.0, 0.0)], covariances=[R, R]).accepted
    assert localizer.on_landmarks(0.0, [(2.0, 0.0)], covariances=[R]).updates[0].accepted


def test_pose_increment_and_velocity_models_agree_on_consistent_odometry():
    twist, dt = np.array([0.25, -0.1, 0.3]), 0.05
    results = []
    for model in ('pose_increment', 'velocity'):
        localizer = EkfLocalizer(EkfConfig(motion_model=model), START)
        pose = np.zeros(3)
        localizer.on_odometry(0.0, pose, twist)
        for k in range(1, 41):
            pose = compose(pose, twist * dt)
            localizer.on_odometry(k * dt, pose, twist)
        results.append((localizer.pose, localizer.covariance))
    np.testing.assert_allclose(results[0][0], results[1][0], atol=1e-12)
    np.testing.assert_allclose(results[0][1], results[1][1], atol=1e-12)
    # With a dropped message, the pose increment still carries the whole motion.
    localizer = EkfLocalizer(EkfConfig(), START)
    localizer.on_odometry(0.0, (0, 0, 0), twist)
    localizer.on_odometry(1.0, compose((0, 0, 0), (0.5, 0.0, 0.0)), twist)
    np.testing.assert_allclose(localizer.pose, compose(START, (0.5, 0.0, 0.0)), atol=1e-12)


# --- cross-check with filterpy ------------------------------------------------------------------

def test_seed_model_matches_filterpy_extended_kalman_filter():
    pytest.importorskip('filterpy')
    from modelo_omnidireccional.bench.references import FilterpySeedEkf

    rng = np.random.default_rng(8)
    config = EkfConfig.seed()
    posts = seeded_posts(rng, half_side=5.0)
    ours = LandmarkEkf(config, START, posts=posts)
    theirs = FilterpySeedEkf(config, START)

    truth = np.array(START)
    dt, updates = 0.05, 0
    for step in range(200):
        twist = np.array([0.3, 0.1 * math.sin(step / 20), 0.3])
        truth = compose(truth, twist * dt)
        assert ours.predict_velocity(twist, dt).accepted
        theirs.predict(twist * dt)
        if step % 2:
            continue
        for post_index in rng.choice(len(posts), 3, replace=False):
            z = exact_detection(truth, posts[post_index]) + rng.normal(0, [0.1, 0.08])
            # The seed's association, computed independently on filterpy's state.
            scores = [abs(z[0] - measurement_model(theirs.x, p)[0])
                      + abs(wrap_angle(z[1] - measurement_model(theirs.x, p)[1]))
                      for p in posts]
            chosen = posts[int(np.argmin(scores))]
            result = ours.update_landmark(z)
            assert result.accepted and result.post == int(np.argmin(scores))
            theirs.update(z, chosen)
            updates += 1
            np.testing.assert_allclose(ours.x[:2], theirs.x[:2], atol=1e-9, rtol=0)
            assert abs(wrap_angle(ours.x[2] - theirs.x[2])) < 1e-9
            np.testing.assert_allclose(ours.P, theirs.P, atol=1e-9, rtol=0)
            np.testing.assert_allclose(ours.K, theirs.filter.K, atol=1e-9, rtol=0)
            np.testing.assert_allclose(ours.S, theirs.filter.S, atol=1e-9, rtol=0)
    assert updates == 300


def test_invariant_update_carries_the_covariance_to_the_corrected_estimate():
    """invariant_update: the same state as the textbook update, and its covariance mapped by
    T = I + (J shift) e_theta^T, J the rotation by +90 deg (LandmarkEkf.carry), in closed form."""
    prior = np.array([[0.04, 0.01, -0.005], [0.01, 0.03, 0.002], [-0.005, 0.002, 0.02]])
    results = []
    for invariant in (False, True):
        config = EkfConfig(range_std=0.1, bearing_std=0.05, invariant_update=invariant,
                           **THREE_STATES)
        ekf = LandmarkEkf(config, (0.5, -0.3, 0.4), initial_covariance=prior,
                          posts=[[2.5, 1.0]])
        assert ekf.update((2.4, 0.3), 0).accepted
        results.append((ekf.x.copy(), ekf.P.copy()))
    (x_textbook, P_textbook), (x_invariant, P_invariant) = results
    np.testing.assert_allclose(x_invariant, x_textbook, atol=1e-15)
    shift = x_textbook[:2] - np.array([0.5, -0.3])
    assert np.hypot(*shift) > 0.01                       # the update did move the estimate
    T = np.eye(3)
    T[0, 2], T[1, 2] = -shift[1], shift[0]
    np.testing.assert_allclose(P_invariant, T @ P_textbook @ T.T, atol=1e-15)


def test_one_post_seen_again_and_again_says_nothing_of_the_rotation_around_it():
    """A robot standing still sees one post 2000 times: turning the robot about the post (its
    position on the circle with its heading) leaves every detection unchanged, so the std
    along that direction must stay the prior's. The textbook update loses a fifth of it (each
    update linearises at a moved estimate: information no detection gave); the invariant
    one keeps it (within the few % of the direction's own change with the estimate)."""
    post = np.array([3.0, 0.0])
    sds = {}
    for invariant in (False, True):
        rng = np.random.default_rng(0)
        config = EkfConfig(range_std=0.05, bearing_std=0.01, invariant_update=invariant,
                           **THREE_STATES)
        ekf = LandmarkEkf(config, (0.1, -0.2, 0.1), initial_covariance=0.04 * np.eye(3),
                          posts=[post])
        for _ in range(2000):
            assert ekf.update(measurement_model(np.zeros(3), post)
                              + rng.normal(0.0, [0.05, 0.01]), 0).accepted
        p = ekf.x[:2]
        rotation = np.array([-(p[1] - post[1]), p[0] - post[0], 1.0])
        rotation /= np.linalg.norm(rotation)
        sds[invariant] = math.sqrt(rotation @ ekf.P @ rotation)
    prior_sd = 0.2
    assert abs(sds[True] - prior_sd) < 0.05 * prior_sd, sds
    assert sds[False] < 0.85 * prior_sd, sds


def _exp_of_invariant_error(pose, xi):
    """X = Exp(-xi) X_est on SE(2), xi = (v_x, v_y, omega) rows, exactly (the reference)."""
    vx, vy, omega = -xi[:, 0], -xi[:, 1], -xi[:, 2]
    small = np.abs(omega) < 1e-12
    w = np.where(small, 1.0, omega)
    a = np.where(small, 1.0, np.sin(omega) / w)
    b = np.where(small, 0.0, (1.0 - np.cos(omega)) / w)
    c, s = np.cos(omega), np.sin(omega)
    x = c * pose[0] - s * pose[1] + a * vx - b * vy
    y = s * pose[0] + c * pose[1] + b * vx + a * vy
    return np.stack((x, y, pose[2] + omega), axis=1)


def _invariant_error_covariance(pose, P):
    to_xi = np.array([[-1.0, 0.0, -pose[1]], [0.0, -1.0, pose[0]], [0.0, 0.0, -1.0]])
    return to_xi @ P @ to_xi.T


def test_the_published_covariance_is_the_invariant_errors_second_moment():
    """models.invariant_pose_covariance against a Monte Carlo of the invariant error's
    distribution mapped exactly through Exp (400,000 samples): within a few % where the
    heading is uncertain and the poses held possible curve round a landmark 2 m ahead (the
    ellipse of P misses most of that curvature), and P itself, to first order, when small."""
    rng = np.random.default_rng(3)
    pose = np.array([1.0, -2.0, 0.3])
    post = pose[:2] + 2.0 * np.array([math.cos(0.3), math.sin(0.3)])
    # The filter's belief after one landmark seen for long: the pose turns about the post.
    along = np.array([-(pose[1] - post[1]), pose[0] - post[0], 1.0])   # rotation about it
    P = 0.4 ** 2 * np.outer(along, along) + np.diag([1e-4, 1e-4, 1e-5])
    samples = _exp_of_invariant_error(pose, rng.multivariate_normal(
        np.zeros(3), _invariant_error_covariance(pose, P), 400_000))
    d = samples - pose
    d[:, 2] = (d[:, 2] + math.pi) % (2 * math.pi) - math.pi
    reference = d.T @ d / len(d)
    published = invariant_pose_covariance(pose, P)
    np.testing.assert_allclose(published, reference, rtol=0.05, atol=2e-4)
    radial = (post - pose[:2]) / 2.0
    assert radial @ published[:2, :2] @ radial > 5.0 * radial @ P[:2, :2] @ radial
    np.testing.assert_allclose(published[2, 2], P[2, 2], rtol=1e-12)   # the heading's own
    small = 1e-6 * (np.outer(along, along) + np.eye(3))
    np.testing.assert_allclose(invariant_pose_covariance(pose, small), small, rtol=1e-4,
                               atol=1e-12)


def test_the_published_covariance_does_not_depend_on_where_the_map_origin_is():
    """The invariant error's distribution is a property of the pose, not of the frame: moving
    the map by a rigid motion G moves the published covariance as it moves P."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(3, 3)) * 0.3
    P, pose = A @ A.T, np.array([2.0, 1.0, -0.7])
    G = (5.0, -3.0, 1.1)
    c, s = math.cos(G[2]), math.sin(G[2])
    J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])         # d(G pose)/d pose
    moved = compose(G, pose)
    np.testing.assert_allclose(invariant_pose_covariance(moved, J @ P @ J.T),
                               J @ invariant_pose_covariance(pose, P) @ J.T, atol=1e-12)


# --- a seeded simulation ------------------------------------------------------------------------

def _simulate_circle(seed, config, duration=40.0, odometry_rate=20.0, scan_every=2,
                     max_range=5.0, field_of_view=math.radians(240.0)):
    """A kinematic robot on a circle of radius 2 m among 16 posts; odometry and detections
    with noise drawn from the filter's own models. Returns NEES samples every 2 s and the
    position errors of the EKF and of dead reckoning. With estimate_odometry_scale the true
    scales are drawn from the filter's prior and random walk, the body moving by
    s * (odometry increment) + noise; NEES is then on the whole state (6 DoF)."""
    if config.estimate_odometry_scale:
        return _simulate_scaled_circle(seed, config, duration, odometry_rate, scan_every,
                                       max_range, field_of_view)
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.0, 2 * math.pi, 8, endpoint=False)
    posts = np.vstack([np.c_[3.5 * np.cos(angles), 3.5 * np.sin(angles)],
                       np.c_[0.8 * np.cos(angles + 0.4), 0.8 * np.sin(angles + 0.4)]])
    twist = np.array([0.3, 0.05, 0.15])          # holonomic: a little sideways drift too
    dt = 1.0 / odometry_rate
    truth = np.array([2.0, 0.0, math.pi / 2])
    P0 = np.diag(config.initial_covariance_diagonal)
    start_estimate = truth + rng.multivariate_normal(np.zeros(3), P0)
    localizer = EkfLocalizer(config, start_estimate, posts=posts)
    odometry = np.zeros(3)
    localizer.on_odometry(0.0, odometry, twist)
    R_std = np.array([config.range_std, config.bearing_std])
    q2 = np.square(config.noise_density)
    k2 = np.square(config.noise_per_distance)
    nees, ekf_errors, odometry_errors = [], [], []
    steps = int(duration * odometry_rate)
    for k in range(1, steps + 1):
        true_delta = twist * dt
        truth = compose(truth, true_delta)
        # Odometry reports the true increment plus the filter's body-frame process noise.
        measured_delta = true_delta + rng.normal(0.0, np.sqrt(q2 * dt + k2 * np.abs(true_delta)))
        odometry = compose(odometry, measured_delta)
        assert localizer.on_odometry(k * dt, odometry, measured_delta / dt).accepted
        if k % scan_every == 0:
            detections = []
            for post in posts:
                z = measurement_model(truth, post)
                if z[0] <= max_range and abs(z[1]) <= field_of_view / 2:
                    detections.append(z + rng.normal(0.0, R_std))
            assert localizer.on_landmarks(k * dt, detections).accepted
        error = localizer.pose - truth
        error[2] = wrap_angle(error[2])
        ekf_errors.append(math.hypot(error[0], error[1]))
        dead_reckoning = compose(start_estimate, odometry)
        odometry_errors.append(math.hypot(*(dead_reckoning[:2] - truth[:2])))
        if k % int(2.0 * odometry_rate) == 0:
            nees.append(float(error @ np.linalg.solve(localizer.covariance, error)))
    return np.array(nees), np.array(ekf_errors), np.array(odometry_errors), localizer.counters


def _simulate_scaled_circle(seed, config, duration, odometry_rate, scan_every, max_range,
                            field_of_view):
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.0, 2 * math.pi, 8, endpoint=False)
    posts = np.vstack([np.c_[3.5 * np.cos(angles), 3.5 * np.sin(angles)],
                       np.c_[0.8 * np.cos(angles + 0.4), 0.8 * np.sin(angles + 0.4)]])
    twist = np.array([0.3, 0.05, 0.15])          # as the odometry reports it
    dt = 1.0 / odometry_rate
    truth = np.array([2.0, 0.0, math.pi / 2])
    P0 = config.initial_covariance
    # Truth (pose, scales) drawn around the filter's initial estimate (pose, ones).
    true_state = np.concatenate((truth, np.ones(3))) + rng.multivariate_normal(np.zeros(6), P0)
    truth, scales = true_state[:3], true_state[3:]
    localizer = EkfLocalizer(config, (2.0, 0.0, math.pi / 2), posts=posts)
    odometry = np.zeros(3)
    localizer.on_odometry(0.0, odometry, twist)
    R_std = np.array([config.range_std, config.bearing_std])
    q2 = np.square(config.noise_density)
    k2 = np.square(config.noise_per_distance)
    scale_step_std = np.array(config.scale_noise_density) * math.sqrt(dt)
    nees, ekf_errors, odometry_errors = [], [], []
    for k in range(1, int(duration * odometry_rate) + 1):
        measured_delta = twist * dt
        odometry = compose(odometry, measured_delta)
        true_delta = scales * measured_delta + rng.normal(
            0.0, np.sqrt(q2 * dt + k2 * np.abs(measured_delta)))
        truth = compose(truth, true_delta)
        scales = scales + rng.normal(0.0, scale_step_std)
        assert localizer.on_odometry(k * dt, odometry, twist).accepted
        if k % scan_every == 0:
            detections = []
            for post in posts:
                z = measurement_model(truth, post)
                if z[0] <= max_range and abs(z[1]) <= field_of_view / 2:
                    detections.append(z + rng.normal(0.0, R_std))
            assert localizer.on_landmarks(k * dt, detections).accepted
        error = np.concatenate((localizer.pose - truth, localizer.scales - scales))
        error[2] = wrap_angle(error[2])
        ekf_errors.append(math.hypot(error[0], error[1]))
        dead_reckoning = compose((2.0, 0.0, math.pi / 2), odometry)
        odometry_errors.append(math.hypot(*(dead_reckoning[:2] - truth[:2])))
        if k % int(2.0 * odometry_rate) == 0:
            nees.append(float(error @ np.linalg.solve(localizer.filter.P, error)))
    return np.array(nees), np.array(ekf_errors), np.array(odometry_errors), localizer.counters


def test_simulation_is_accurate_and_consistent():
    """20 seeded runs with noise drawn from the filter's own model. NEES is sampled every
    2 s (40 scans apart: the errors are then nearly independent), so the mean of the
    20 x 20 samples times 400 is chi^2 with 3 x 400 DoF under consistency: two-sided 95%."""
    config = EkfConfig(range_std=0.05, bearing_std=math.radians(2.0),
                       noise_per_distance=(0.03, 0.10, 0.10), **THREE_STATES)
    all_nees, ekf_rmse, odometry_rmse = [], [], []
    for seed in range(20):
        nees, ekf_errors, odometry_errors, counters = _simulate_circle(seed, config)
        all_nees.append(nees)
        ekf_rmse.append(math.sqrt(np.mean(ekf_errors ** 2)))
        odometry_rmse.append(math.sqrt(np.mean(odometry_errors ** 2)))
        assert counters.accepted > 1000 and counters.ambiguous < 0.01 * counters.accepted
    samples = np.concatenate(all_nees)
    n = len(samples)
    low, high = chi2.ppf([0.025, 0.975], 3 * n) / n
    assert low <= samples.mean() <= high, (samples.mean(), low, high)
    assert np.mean(ekf_rmse) < 0.1 * np.mean(odometry_rmse), (ekf_rmse, odometry_rmse)


def test_simulation_with_unknown_odometry_scales_is_consistent():
    """The scale-augmented filter on 40 seeded runs whose true scales (and pose) are drawn
    from the filter's own prior and random walk. A run's scale error persists for the whole
    run, so samples within a run are not independent: one NEES (6 DoF, whole state) per run,
    at its end; the mean of 40 is chi^2(240) / 40 under consistency (two-sided 95 %)."""
    config = EkfConfig(range_std=0.05, bearing_std=math.radians(2.0),
                       noise_per_distance=(0.03, 0.10, 0.10), estimate_odometry_scale=True)
    runs = 40
    final_nees, ekf_rmse, odometry_rmse = [], [], []
    for seed in range(runs):
        nees, ekf_errors, odometry_errors, counters = _simulate_circle(100 + seed, config,
                                                                       duration=20.0)
        final_nees.append(nees[-1])
        ekf_rmse.append(math.sqrt(np.mean(ekf_errors ** 2)))
        odometry_rmse.append(math.sqrt(np.mean(odometry_errors ** 2)))
        assert counters.accepted > 500
    low, high = chi2.ppf([0.025, 0.975], 6 * runs) / runs
    assert low <= np.mean(final_nees) <= high, (np.mean(final_nees), low, high)
    assert np.mean(ekf_rmse) < 0.1 * np.mean(odometry_rmse), (ekf_rmse, odometry_rmse)


@pytest.mark.parametrize('twist', [(0.3, -0.1, 0.8), (0.2, 0.4, 0.0), (0.0, 0.0, -2.5),
                                   (0.5, 0.0, 1e-9)])
def test_arc_fraction_is_the_constant_twist_arc(twist):
    """The part of an increment after a fraction f of it is the exact arc of f times the
    twist (the oracle's closed form), whatever the turn; f = 1 gives the increment back."""
    from modelo_omnidireccional.core.geometry import arc_fraction
    twist = np.array(twist)
    delta = integrate_exact((0, 0, 0), twist * 0.1)
    for f in (0.0, 0.25, 0.7, 1.0):
        np.testing.assert_allclose(arc_fraction(delta, f),
                                   integrate_exact((0, 0, 0), twist * 0.1 * f), atol=1e-15)
