"""Evaluation metrics against closed forms, scipy (test-only reference) and seeded statistics."""
import math

import numpy as np
import pytest
from scipy import stats

from modelo_omnidireccional.core import metrics
from modelo_omnidireccional.core.ekf import chi2_threshold_2dof


# --- pose errors ---------------------------------------------------------------------------

def test_rmse_closed_forms():
    assert metrics.rmse([3.0, -4.0]) == pytest.approx(math.sqrt(12.5))
    np.testing.assert_allclose(metrics.rmse([[1.0, 2.0], [3.0, 4.0]], axis=0),
                               [math.sqrt(5.0), math.sqrt(10.0)])


def test_yaw_errors_are_wrapped():
    estimate = np.array([[0.0, 0.0, 3.1], [0.0, 0.0, -3.1], [0.0, 0.0, 0.2]])
    truth = np.array([[0.0, 0.0, -3.1], [0.0, 0.0, 3.1], [0.0, 0.0, 0.0]])
    expected = [6.2 - 2 * math.pi, 2 * math.pi - 6.2, 0.2]
    np.testing.assert_allclose(metrics.yaw_errors(estimate, truth), expected, atol=1e-12)
    np.testing.assert_allclose(metrics.pose_errors(estimate, truth)[:, 2], expected, atol=1e-12)
    assert metrics.yaw_rmse(estimate, truth) == pytest.approx(
        math.sqrt(np.mean(np.square(expected))))


def test_position_rmse_and_ate_without_alignment():
    """A constant offset is an error (frames are known): ATE = |offset|; a 3-4-5 error too."""
    truth = np.column_stack([np.linspace(0, 5, 11), np.zeros(11), np.linspace(0, 3, 11)])
    shifted = truth + [0.3, -0.4, 0.0]
    assert metrics.absolute_trajectory_error(shifted, truth) == pytest.approx(0.5)
    assert metrics.position_rmse(shifted, truth) == pytest.approx(0.5)
    errors = np.zeros((4, 3))
    errors[0, :2] = (3.0, 4.0)   # one 5 m error in four rows
    assert metrics.position_rmse(truth[:4] + errors, truth[:4]) == pytest.approx(2.5)
    np.testing.assert_allclose(metrics.position_errors(truth[:4] + errors, truth[:4]),
                               [5.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        metrics.pose_errors(np.zeros((3, 2)), np.zeros((3, 2)))


# --- consistency ---------------------------------------------------------------------------

def test_mahalanobis_closed_form_and_singular_rows():
    errors = np.array([[1.0, 2.0, 3.0], [1.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    covariances = np.array([np.diag([1.0, 4.0, 9.0]), [[2.0, 1.0, 0], [1.0, 2.0, 0], [0, 0, 1.0]],
                            np.zeros((3, 3))])
    d2 = metrics.mahalanobis_squared(errors, covariances)
    # diag: 1 + 1 + 1; [[2,1],[1,2]]^-1 = [[2,-1],[-1,2]]/3 -> 2/3; singular -> NaN.
    np.testing.assert_allclose(d2[:2], [3.0, 2.0 / 3.0])
    assert math.isnan(d2[2])
    with pytest.raises(ValueError):
        metrics.mahalanobis_squared(errors, covariances[:, :2, :2])


def test_nees_wraps_yaw_and_matches_explicit_inverse():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(50, 3, 3))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    truth = rng.uniform(-3, 3, size=(50, 3))
    estimate = truth + rng.normal(0, 0.2, size=(50, 3))
    estimate[:, 2] += 2 * math.pi          # a full turn is no error
    e = estimate - truth
    e[:, 2] -= 2 * math.pi
    expected = np.einsum('ni,nij,nj->n', e, np.linalg.inv(P), e)
    np.testing.assert_allclose(metrics.nees(estimate, truth, P), expected, rtol=1e-9)
    np.testing.assert_allclose(metrics.nis(e[:, :2], P[:, :2, :2]),
                               np.einsum('ni,nij,nj->n', e[:, :2], np.linalg.inv(P[:, :2, :2]),
                                         e[:, :2]), rtol=1e-9)


def test_nees_of_errors_drawn_from_the_covariance_averages_its_dimension():
    """Seeded: 20 runs x 500 times of errors ~ N(0, P): the N-run average NEES is
    chi2(60)/20 at every time, so ~95 % of times fall inside averaged_chi2_bounds(20, 3)
    (binomial sd 1 %) and the grand mean is 3 within 4 sd (sd sqrt(6 / 10000))."""
    rng = np.random.default_rng(11)
    A = rng.normal(0.0, 0.1, size=(20, 500, 3, 3))   # yaw errors far below pi: no wrap
    P = A @ np.swapaxes(A, -1, -2) + 0.001 * np.eye(3)
    L = np.linalg.cholesky(P)
    errors = (L @ rng.standard_normal((20, 500, 3, 1)))[..., 0]
    truth = np.zeros((20, 500, 3))
    average = metrics.mean_nees(truth + errors, truth, P)
    low, high = metrics.averaged_chi2_bounds(20, 3)
    inside = np.mean((average >= low) & (average <= high))
    assert abs(inside - 0.95) < 0.04
    assert abs(float(np.mean(average)) - 3.0) < 4 * math.sqrt(6.0 / 10_000)


@pytest.mark.parametrize('dof', [0.5, 1, 2, 3, 4, 7, 20, 40, 60, 100, 1000, 60_000])
def test_chi2_quantile_and_cdf_match_scipy(dof):
    for p in (1e-6, 0.001, 0.025, 0.05, 0.3, 0.5, 0.95, 0.975, 0.999, 1 - 1e-6):
        assert metrics.chi2_ppf(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-9)
    for x in stats.chi2.ppf([0.01, 0.5, 0.99], dof):
        assert metrics.chi2_cdf(x, dof) == pytest.approx(stats.chi2.cdf(x, dof), rel=1e-9,
                                                         abs=1e-12)


def test_wilson_hilferty_is_good_to_1e3_for_many_degrees_of_freedom():
    for dof in (40, 60, 100, 1000):
        for p in (0.025, 0.975):
            assert metrics.chi2_ppf_wilson_hilferty(p, dof) == pytest.approx(
                stats.chi2.ppf(p, dof), rel=1e-3)
    # ... but not for 2 DoF in the lower tail, hence the exact chi2_ppf.
    assert metrics.chi2_ppf_wilson_hilferty(0.025, 2) < 0.6 * stats.chi2.ppf(0.025, 2)


def test_two_dof_quantile_is_the_ekf_gate_closed_form():
    for p in (0.9, 0.99, 0.999):
        assert metrics.chi2_ppf(p, 2) == pytest.approx(chi2_threshold_2dof(p), rel=1e-12)
        assert metrics.chi2_ppf(p, 2) == pytest.approx(-2 * math.log(1 - p), rel=1e-12)


def test_averaged_bounds_for_20_runs():
    low, high = metrics.averaged_chi2_bounds(20, 3)
    np.testing.assert_allclose([low, high], stats.chi2.ppf([0.025, 0.975], 60) / 20, rtol=1e-9)
    assert (low, high) == pytest.approx((2.024, 4.165), abs=1e-3)
    np.testing.assert_allclose(metrics.chi2_bounds(2, 0.9), stats.chi2.ppf([0.05, 0.95], 2))
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError):
            metrics.averaged_chi2_bounds(bad, 3)
    for bad in (0.0, 1.0, math.nan):
        with pytest.raises(ValueError):
            metrics.chi2_ppf(bad, 3)
    with pytest.raises(ValueError):
        metrics.chi2_ppf(0.5, 0)


# --- path following ------------------------------------------------------------------------

def test_path_errors_against_the_square():
    points = np.array([[2.0, 0.5], [0.0, 0.0], [3.0, 0.0], [3.0, 3.0], [1.5, -1.0]])
    np.testing.assert_allclose(metrics.path_errors(points), [0.0, 2.0, 1.0, math.sqrt(2), 0.5])
    assert metrics.path_rmse(points[:1]) == 0.0
    assert metrics.path_rmse(points[1:3]) == pytest.approx(math.sqrt(2.5))
    assert metrics.path_rmse([[0.0, 0.5]], half_side=1.0) == pytest.approx(0.5)


def test_heading_errors_against_atan2():
    poses = np.array([[2.0, 2.0, math.pi / 4], [-2.0, 0.0, 0.0], [0.0, -1.0, -math.pi / 2 + 0.1]])
    np.testing.assert_allclose(metrics.heading_errors(poses), [0.0, math.pi, 0.1], atol=1e-12)
    assert metrics.heading_rmse(poses[[0, 2]]) == pytest.approx(0.1 / math.sqrt(2))


def test_lap_time():
    t = np.arange(0.0, 10.0, 0.5)
    reached = np.minimum(np.arange(t.size), 12)
    assert metrics.lap_time(t, reached, 12) == pytest.approx(6.0)
    assert metrics.lap_time(t, reached, 12, start_time=1.0) == pytest.approx(5.0)
    assert metrics.lap_time(t, reached, 13) is None
    assert metrics.lap_time([], [], 1) is None


# --- step response -------------------------------------------------------------------------

def test_first_order_step_response():
    """y = 1 - exp(-t / tau): no overshoot, into the 5 % band at tau ln 20, final error
    exp(-T / tau) (mean over the last 10 %)."""
    tau, dt = 0.5, 0.001
    t = np.arange(0.0, 5.0 + dt / 2, dt)
    y = 1.0 - np.exp(-t / tau)
    response = metrics.step_response(t, y, 1.0)
    assert response.step == 1.0 and response.overshoot == 0.0
    assert response.convergence_time == pytest.approx(tau * math.log(20.0), abs=dt)
    tail = t >= t[-1] - 0.1 * (t[-1] - t[0]) - dt / 2
    assert response.steady_state_error == pytest.approx(np.mean(np.exp(-t[tail] / tau)), rel=1e-2)
    assert response.tolerance == pytest.approx(0.05)


def test_second_order_overshoot_and_a_downward_step():
    """Underdamped unit step: overshoot exp(-zeta pi / sqrt(1 - zeta^2)); a step from 2 to
    0 mirrored gives the same figures."""
    zeta, wn, dt = 0.3, 4.0, 1e-4
    t = np.arange(0.0, 8.0, dt)
    wd = wn * math.sqrt(1 - zeta ** 2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                      * np.sin(wd * t))
    up = metrics.step_response(t, y, 1.0, band=0.02)
    assert up.overshoot == pytest.approx(math.exp(-zeta * math.pi / math.sqrt(1 - zeta ** 2)),
                                         rel=1e-4)
    # Settling into a 2 % band: the classic envelope estimate 4 / (zeta wn), within a period.
    assert up.convergence_time == pytest.approx(4 / (zeta * wn), abs=2 * math.pi / wd)
    down = metrics.step_response(t, 2.0 - 2.0 * y, 0.0, band=0.02)
    assert down.step == -2.0
    assert down.overshoot == pytest.approx(up.overshoot, rel=1e-9)
    assert down.convergence_time == pytest.approx(up.convergence_time)


def test_a_response_that_never_settles_and_bad_input():
    t = np.linspace(0.0, 1.0, 11)
    assert metrics.step_response(t, t * 0.5, 1.0).convergence_time is None
    held = metrics.step_response(t, np.ones(11), 1.0, initial=0.0, tolerance=0.01)
    assert held.convergence_time == 0.0 and held.steady_state_error == 0.0
    with pytest.raises(ValueError):
        metrics.step_response(t, t[:-1], 1.0)
    with pytest.raises(ValueError):
        metrics.step_response(t, t, 1.0, final_fraction=0.0)
