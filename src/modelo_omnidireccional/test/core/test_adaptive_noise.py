"""The factor on Q learned from the scans (core/ekf/adaptive.py), against synthetic scans
whose innovations are drawn with a known factor."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import EkfConfig, LandmarkEkf
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.ekf.adaptive import (MIN_SHARE, ProcessNoiseScale, grid,
                                                      log_likelihoods)

R = np.diag([0.15 ** 2, 0.013 ** 2])


def scan(rng, true_factor, value, k=2):
    """Innovations of k detections drawn from N(0, H (P_F + true_factor Q_acc) H^T + R), with
    the prior the filter would have made with `value`."""
    H = rng.normal(size=(2 * k, 3)) * np.array([1.0, 1.0, 0.3])
    H[1::2, 2] = -1.0                                   # bearings see the heading
    P_F = np.diag([0.01, 0.01, 0.0004])
    q_acc = np.diag([0.004, 0.004, 0.002])
    R_k = np.kron(np.eye(k), R)
    S = H @ (P_F + true_factor * q_acc) @ H.T + R_k
    nu = np.linalg.cholesky(S) @ rng.standard_normal(2 * k)
    return nu, H, R_k, P_F + value * q_acc, q_acc


def test_the_share_in_pose_terms_is_the_share_of_the_innovation_covariance():
    """Closed form: trace(S^-1 H Q H^T) / 2k with S = H P H^T + R built at full size, against
    the 3 x 3 form the filter uses (W = H^T R^-1 H), over random scans of 1 to 20 detections."""
    rng = np.random.default_rng(7)
    scale = ProcessNoiseScale(100.0)
    for _ in range(200):
        k = int(rng.integers(1, 21))
        nu, H, R_k, P, q_acc = scan(rng, 1.0, 1.0, k)
        q_acc = q_acc * rng.uniform(0.01, 100.0)
        S = H @ P @ H.T + R_k
        direct = float(np.trace(np.linalg.solve(S, H @ q_acc @ H.T))) / (2 * k)
        W = H.T @ np.linalg.solve(R_k, H)
        assert scale.share(W, P, q_acc, 2 * k) == pytest.approx(direct, rel=1e-9)
        assert scale.informative(W, P, q_acc, 2 * k) == (direct >= MIN_SHARE)


def test_the_likelihoods_in_pose_terms_are_those_of_the_full_innovation_covariance():
    """Closed form: log N(nu; 0, S(a)) with S(a) = H (P + (a - value) Q_acc) H^T + R built at
    full size, for every factor of the grid, against the 3 x 3 form the filter uses; equal up
    to one constant per scan (which the normalised likelihood drops)."""
    rng = np.random.default_rng(11)
    factors = grid(100.0)
    for _ in range(100):
        k = int(rng.integers(1, 21))
        value = float(rng.choice(factors))
        nu, H, R_k, P, q_acc = scan(rng, float(rng.choice(factors)), value, k)
        direct = []
        for a in factors:
            S = H @ (P + (a - value) * q_acc) @ H.T + R_k
            direct.append(-0.5 * (nu @ np.linalg.solve(S, nu) + np.linalg.slogdet(S)[1]))
        W, b = H.T @ np.linalg.solve(R_k, H), H.T @ np.linalg.solve(R_k, nu)
        fast = log_likelihoods(factors, value, b, W, P, q_acc)
        np.testing.assert_allclose(fast - fast[0], np.array(direct) - direct[0], rtol=0,
                                   atol=1e-8)


def test_the_grid():
    assert grid(1.0).tolist() == [1.0]
    g = grid(100.0)
    assert g[0] == 1.0 and g[-1] <= 100.0 < g[-1] * 1.5
    np.testing.assert_allclose(g[1:] / g[:-1], 1.5)


@pytest.mark.parametrize('true_factor', [1.0, 9.0, 40.0])
def test_the_factor_follows_the_noise_the_scans_show(true_factor):
    """Over 10 seeds of 150 scans: the factor used is at or above the true one's grid value
    (the posterior's 0.9 quantile) and within two steps of it."""
    for seed in range(10):
        rng = np.random.default_rng(seed)
        noise = ProcessNoiseScale(100.0)
        for _ in range(150):
            noise.observe(*scan(rng, true_factor, noise.value))
        assert true_factor / 1.5 ** 1.01 <= noise.value <= true_factor * 1.5 ** 2.01, \
            (seed, noise.value)
        assert noise.value >= 1.0


def test_scans_where_the_accumulated_noise_is_negligible_change_nothing():
    rng = np.random.default_rng(1)
    noise = ProcessNoiseScale(100.0)
    for _ in range(50):
        nu, H, R_k, P, q_acc = scan(rng, 50.0, 1.0)
        tiny = q_acc * 1e-6
        assert not noise.observe(nu * 10, H, R_k, P, tiny)
    assert noise.value == 1.0 and noise.scans == 0 and MIN_SHARE > 0


def test_off_when_the_maximum_is_one_and_the_seed_filter_never_learns():
    rng = np.random.default_rng(2)
    noise = ProcessNoiseScale(1.0)
    assert not noise.enabled
    assert not noise.observe(*scan(rng, 50.0, 1.0)) and noise.value == 1.0
    assert not LandmarkEkf(EkfConfig.seed(), (0.0, 0.0, 0.0)).noise.enabled


def test_the_filter_accumulates_the_noise_it_adds_between_scans():
    """q_acc is the sum of F Q F^T over the predictions since the last informative scan: with
    the factor at 1 it is P_prior - F P_post F^T exactly."""
    ekf = LandmarkEkf(EkfConfig(), (0.0, 0.0, 0.3))
    P0 = ekf.P.copy()
    Phi = np.eye(ekf.dim)
    for _ in range(20):
        ekf.predict((0.02, 0.0, 0.01), 0.05)
        Phi = ekf.F @ Phi
    np.testing.assert_allclose(ekf.q_acc, ekf.P - Phi @ P0 @ Phi.T, atol=1e-15)
    assert ekf.noise.value == 1.0 and math.isfinite(float(np.trace(ekf.q_acc)))


@pytest.mark.parametrize('quantile', [0.5, 0.75, 0.9])
def test_the_factor_is_the_configured_quantile_of_its_posterior(quantile):
    """The factor used is the smallest of the grid whose posterior mass up to it reaches the
    configured quantile (EkfConfig.process_noise_quantile, the filter's)."""
    rng = np.random.default_rng(3)
    noise = LandmarkEkf(EkfConfig(process_noise_quantile=quantile), (0.0, 0.0, 0.0)).noise
    assert noise.quantile == quantile
    for _ in range(60):
        noise.observe(*scan(rng, 9.0, noise.value))
    posterior = np.exp(noise.loglik - noise.loglik.max())
    cdf = np.cumsum(posterior) / posterior.sum()
    k = int(np.flatnonzero(noise.factors == noise.value)[0])
    assert cdf[k] >= quantile and (k == 0 or cdf[k - 1] < quantile)


@pytest.mark.parametrize('quantile', [0.0, 1.0, 1.5, -0.1])
def test_a_quantile_outside_zero_to_one_is_refused(quantile):
    with pytest.raises(ConfigError, match='process_noise_quantile'):
        EkfConfig(process_noise_quantile=quantile)
