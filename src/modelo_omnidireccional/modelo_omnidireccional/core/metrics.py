"""Evaluation metrics of runs: pose errors, filter consistency, path following, step response.

Pure functions on numpy arrays, no state. Poses are (..., 3) rows (x [m], y [m], theta [rad]),
all in the same frame (map): the frames of estimate and truth are known, so trajectories
are compared as they are, without any alignment. Yaw differences are wrapped to (-pi, pi].

Consistency (Bar-Shalom, Li & Kirubarajan 2001, ch. 5.4): for a consistent filter the
normalised estimation error squared e^T P^-1 e (NEES, dimension of the state) and the
normalised innovation squared y^T S^-1 y (NIS, dimension of the measurement) are chi^2
distributed; the mean of n independent samples of chi^2(d) is chi^2(n d) / n, whose
two-sided bounds ``averaged_chi2_bounds`` gives. The chi^2 quantile is computed here without
scipy: the exact regularised incomplete gamma function (series / continued fraction) and
Newton's method from the Wilson-Hilferty approximation. Proportions (success rates of
repeated trials) get their exact Clopper-Pearson interval from the beta quantile, found by
bisection on the regularised incomplete beta function (continued fraction), also without scipy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Optional

import numpy as np

from .geometry import wrap_angle
from .trajectory import distance_to_square

__all__ = [
    'StepResponse', 'absolute_trajectory_error', 'averaged_chi2_bounds', 'beta_ppf',
    'chi2_bounds', 'chi2_cdf', 'chi2_ppf', 'chi2_ppf_wilson_hilferty', 'clopper_pearson',
    'heading_errors', 'heading_rmse', 'lap_time', 'mahalanobis_squared', 'mean_nees', 'nees',
    'nis', 'path_errors', 'path_rmse', 'pose_errors', 'position_errors', 'position_rmse',
    'regularized_incomplete_beta', 'rmse', 'step_response', 'yaw_errors', 'yaw_rmse',
]


# --------------------------------------------------------------------------- pose errors

def rmse(errors, axis=None):
    """Root mean square sqrt(mean(errors^2)) over axis (all elements by default)."""
    e = np.asarray(errors, dtype=float)
    return np.sqrt(np.mean(e * e, axis=axis))


def pose_errors(estimate, truth) -> np.ndarray:
    """(..., 3) estimate - truth, the yaw difference wrapped to (-pi, pi]."""
    est, ref = np.asarray(estimate, dtype=float), np.asarray(truth, dtype=float)
    if est.shape[-1:] != (3,) or ref.shape[-1:] != (3,):
        raise ValueError(f'poses must have shape (..., 3), got {est.shape} and {ref.shape}')
    error = est - ref
    error[..., 2] = wrap_angle(error[..., 2])
    return error


def position_errors(estimate, truth) -> np.ndarray:
    """(...,) Euclidean distance [m] between the (x, y) of estimate and truth (..., >= 2)."""
    est, ref = np.asarray(estimate, dtype=float), np.asarray(truth, dtype=float)
    return np.hypot(est[..., 0] - ref[..., 0], est[..., 1] - ref[..., 1])


def yaw_errors(estimate, truth) -> np.ndarray:
    """(...,) estimate - truth yaw [rad], wrapped to (-pi, pi]; poses (..., 3)."""
    est, ref = np.asarray(estimate, dtype=float), np.asarray(truth, dtype=float)
    return np.asarray(wrap_angle(est[..., 2] - ref[..., 2]), dtype=float)


def position_rmse(estimate, truth) -> float:
    """sqrt(mean(|p_est - p_true|^2)) [m] over all rows."""
    return float(rmse(position_errors(estimate, truth)))


def yaw_rmse(estimate, truth) -> float:
    """sqrt(mean(wrap(theta_est - theta_true)^2)) [rad] over all rows."""
    return float(rmse(yaw_errors(estimate, truth)))


def absolute_trajectory_error(estimate, truth) -> float:
    """ATE [m]: the position RMSE of time-matched poses WITHOUT alignment (the frames are
    known: aligning would hide an initial-pose error such as the seed's)."""
    return position_rmse(estimate, truth)


# --------------------------------------------------------------------------- consistency

def mahalanobis_squared(errors, covariances) -> np.ndarray:
    """e^T C^-1 e for each row: errors (..., d), covariances (..., d, d) -> (...,).

    Uses a linear solve (no explicit inverse). NaN where a covariance is singular."""
    e = np.asarray(errors, dtype=float)
    C = np.asarray(covariances, dtype=float)
    if C.shape[-2:] != (e.shape[-1], e.shape[-1]) or C.shape[:-2] != e.shape[:-1]:
        raise ValueError(f'covariances {C.shape} do not match errors {e.shape}')
    out = np.full(e.shape[:-1], np.nan)
    if e.size == 0:
        return out
    flat_e, flat_c = e.reshape(-1, e.shape[-1]), C.reshape(-1, e.shape[-1], e.shape[-1])
    ok = np.isfinite(flat_c).all(axis=(1, 2)) & (np.linalg.det(flat_c) > 0.0)
    if ok.any():
        x = np.linalg.solve(flat_c[ok], flat_e[ok][..., None])[..., 0]
        out.reshape(-1)[ok] = np.einsum('ij,ij->i', flat_e[ok], x)
    return out


def nees(estimate, truth, covariances) -> np.ndarray:
    """Normalised estimation error squared per row: e^T P^-1 e, e = pose_errors(estimate,
    truth) (yaw wrapped); estimate, truth (..., 3), covariances (..., 3, 3)."""
    return mahalanobis_squared(pose_errors(estimate, truth), covariances)


def nis(innovations, innovation_covariances) -> np.ndarray:
    """Normalised innovation squared y^T S^-1 y per row (the bearing already wrapped)."""
    return mahalanobis_squared(innovations, innovation_covariances)


def mean_nees(estimates, truths, covariances) -> np.ndarray:
    """N-run average NEES at each time: inputs (runs, T, 3) / (runs, T, 3, 3) -> (T,).

    For a consistent filter each value is chi^2(runs * 3) / runs: compare it with
    averaged_chi2_bounds(runs, 3)."""
    return np.mean(nees(estimates, truths, covariances), axis=0)


def _regularized_lower_gamma(a: float, x: float) -> float:
    """P(a, x) = gamma(a, x) / Gamma(a): power series for x < a + 1, Lentz's continued
    fraction for the complement otherwise (Numerical Recipes 6.2); ~1e-15 relative."""
    if x <= 0.0:
        return 0.0
    log_prefactor = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        for _ in range(10_000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return min(1.0, total * math.exp(log_prefactor))
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return max(0.0, 1.0 - math.exp(log_prefactor) * h)


def chi2_cdf(x: float, dof: float) -> float:
    """CDF of chi^2 with dof degrees of freedom at x (exact to ~1e-15)."""
    _check_dof(dof)
    return 0.0 if x <= 0.0 else _regularized_lower_gamma(0.5 * dof, 0.5 * x)


def chi2_ppf_wilson_hilferty(probability: float, dof: float) -> float:
    """Wilson-Hilferty approximation of the chi^2 quantile: (chi^2/k)^(1/3) is nearly
    normal, mean 1 - 2/(9k), variance 2/(9k). Good to ~1e-3 relative for k >= 20, poor in
    the lower tail of small k (0.026 for the 2.5 % point of k = 2, exact 0.051)."""
    _check_probability(probability)
    _check_dof(dof)
    z = NormalDist().inv_cdf(probability)
    v = 2.0 / (9.0 * dof)
    return dof * max(1.0 - v + z * math.sqrt(v), 0.0) ** 3


def chi2_ppf(probability: float, dof: float) -> float:
    """Quantile (inverse CDF) of chi^2 with dof > 0 degrees of freedom, 0 < probability < 1.

    Newton's method on chi2_cdf (density from lgamma) started from Wilson-Hilferty, with
    bisection safeguards; converges to ~1e-12 relative. No scipy: core code runs without it."""
    _check_probability(probability)
    _check_dof(dof)
    k = float(dof)
    half = 0.5 * k
    log_norm = -half * math.log(2.0) - math.lgamma(half)
    low, high = 0.0, math.inf
    x = chi2_ppf_wilson_hilferty(probability, k)
    if not x > 0.0:
        # Extreme lower tail of small k: CDF ~ (x/2)^(k/2) / Gamma(k/2 + 1).
        x = 2.0 * math.exp((math.log(probability) + math.lgamma(half + 1.0)) / half)
    for _ in range(200):
        error = chi2_cdf(x, k) - probability
        if error > 0.0:
            high = min(high, x)
        else:
            low = max(low, x)
        density = math.exp(log_norm + (half - 1.0) * math.log(x) - 0.5 * x) if x > 0 else 0.0
        step = error / density if density > 0.0 else math.inf
        candidate = x - step
        if not (low < candidate < high):
            candidate = 0.5 * (low + high) if math.isfinite(high) else 2.0 * x + 1.0
        if abs(candidate - x) <= 1e-14 * max(x, 1e-300):
            return candidate
        x = candidate
    return x


def chi2_bounds(dof: float, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided interval holding a chi^2(dof) variable with the given probability:
    (ppf((1 - p) / 2), ppf((1 + p) / 2))."""
    _check_probability(probability)
    tail = 0.5 * (1.0 - probability)
    return chi2_ppf(tail, dof), chi2_ppf(1.0 - tail, dof)


def averaged_chi2_bounds(count: int, dof: float, probability: float = 0.95
                         ) -> tuple[float, float]:
    """Two-sided bounds for the MEAN of ``count`` independent chi^2(dof) samples, i.e.
    chi2_bounds(count * dof) / count: e.g. the N-run average NEES (count = N runs, dof 3),
    or a time-averaged NIS over count independent updates (dof 2).

    Time averages of correlated samples (NEES along one run) vary less than independent
    ones, so using the number of runs as count gives conservative (wide) bounds for the
    run average of per-run time averages."""
    if isinstance(count, bool) or int(count) != count or count < 1:
        raise ValueError(f'count must be a whole number >= 1, got {count!r}')
    low, high = chi2_bounds(count * dof, probability)
    return low / count, high / count


# --------------------------------------------------------------------------- proportions

def regularized_incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b) = B(x; a, b) / B(a, b), the CDF of Beta(a, b) at x, for a, b > 0.

    Lentz's continued fraction (Numerical Recipes 6.4), on x or, by the symmetry
    I_x(a, b) = 1 - I_{1-x}(b, a), on 1 - x where it converges faster; ~1e-14 relative."""
    if not (a > 0.0 and b > 0.0 and math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f'a and b must be finite and > 0, got {a!r}, {b!r}')
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c = 1.0
    d = 1.0 - qab * x / qap
    d = tiny if abs(d) < tiny else d
    d = 1.0 / d
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = tiny if abs(d) < tiny else d
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = tiny if abs(d) < tiny else d
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def beta_ppf(probability: float, a: float, b: float) -> float:
    """Quantile of Beta(a, b): the x in [0, 1] with I_x(a, b) = probability, by bisection
    (the CDF is monotone; 200 halvings reach the resolution of a double)."""
    if not 0.0 <= probability <= 1.0:
        raise ValueError(f'probability must be in [0, 1], got {probability!r}')
    low, high = 0.0, 1.0
    for _ in range(200):
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        if regularized_incomplete_beta(a, b, middle) < probability:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


def clopper_pearson(successes: int, trials: int, confidence: float = 0.95
                    ) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided confidence interval of a binomial proportion:
    (Beta^-1(alpha/2; k, n - k + 1), Beta^-1(1 - alpha/2; k + 1, n - k)), alpha = 1 -
    confidence, with 0 and 1 at the ends (k = 0, k = n)."""
    if isinstance(trials, bool) or int(trials) != trials or trials < 1:
        raise ValueError(f'trials must be a whole number >= 1, got {trials!r}')
    if isinstance(successes, bool) or int(successes) != successes \
            or not 0 <= successes <= trials:
        raise ValueError(f'successes must be a whole number in [0, trials], got {successes!r}')
    _check_probability(confidence)
    k, n = int(successes), int(trials)
    alpha = 1.0 - confidence
    low = 0.0 if k == 0 else beta_ppf(0.5 * alpha, k, n - k + 1)
    high = 1.0 if k == n else beta_ppf(1.0 - 0.5 * alpha, k + 1, n - k)
    return low, high


def _check_probability(probability: float) -> None:
    if not 0.0 < probability < 1.0:
        raise ValueError(f'probability must be in (0, 1), got {probability!r}')


def _check_dof(dof: float) -> None:
    if not (math.isfinite(dof) and dof > 0):
        raise ValueError(f'degrees of freedom must be positive, got {dof!r}')


# --------------------------------------------------------------------------- path following

def path_errors(positions, half_side: float = 2.0) -> np.ndarray:
    """(...,) distance [m] of each (x, y) (map) to the square path of half side half_side."""
    return distance_to_square(np.asarray(positions, dtype=float)[..., :2], half_side)


def path_rmse(positions, half_side: float = 2.0) -> float:
    """RMS distance [m] of positions (..., >= 2) to the square path (trajectory module)."""
    return float(rmse(path_errors(positions, half_side)))


def heading_errors(poses) -> np.ndarray:
    """(...,) wrap(theta - atan2(y, x)) [rad]: heading error against the seed's waypoint
    heading, facing away from the map origin at the robot's own position."""
    p = np.asarray(poses, dtype=float)
    return np.asarray(wrap_angle(p[..., 2] - np.arctan2(p[..., 1], p[..., 0])), dtype=float)


def heading_rmse(poses) -> float:
    """RMS of heading_errors(poses) [rad]."""
    return float(rmse(heading_errors(poses)))


def lap_time(times, reached, total: int, start_time: Optional[float] = None
             ) -> Optional[float]:
    """[s] from start_time (default times[0]) to the first sample with reached >= total,
    or None if the lap was never completed. times (N,) [s], reached (N,) counts."""
    t = np.asarray(times, dtype=float)
    count = np.asarray(reached)
    done = np.flatnonzero(count >= total)
    if t.size == 0 or done.size == 0:
        return None
    start = float(t[0]) if start_time is None else float(start_time)
    return float(t[done[0]]) - start


# --------------------------------------------------------------------------- step response

@dataclass(frozen=True)
class StepResponse:
    """Figures of a step response y(t) from y0 to target (units of y; times [s])."""

    step: float                  # target - y0
    overshoot: float             # largest excursion beyond the target, fraction of |step|
    steady_state_error: float    # target - mean of y over the final window (signed)
    convergence_time: Optional[float]  # [s] after t[0] from which |y - target| <= tolerance
    #                                    holds to the end; None if it never settles
    tolerance: float             # the band used, units of y


def step_response(times, values, target: float, initial: Optional[float] = None,
                  band: float = 0.05, tolerance: Optional[float] = None,
                  final_fraction: float = 0.1) -> StepResponse:
    """Overshoot, steady-state error and convergence time of y(times) towards target.

    initial: y0 (default values[0]); the settling band is ``tolerance`` if given, else
    band * |step|; the steady state is the mean over the last final_fraction of the
    samples (at least one). Convergence time is measured from times[0] to the first
    sample after which every sample stays in the band."""
    t = np.asarray(times, dtype=float)
    y = np.asarray(values, dtype=float)
    if t.ndim != 1 or t.shape != y.shape or t.size == 0:
        raise ValueError(f'times and values must be equal-length 1-D arrays, got {t.shape}, '
                         f'{y.shape}')
    if not 0.0 < final_fraction <= 1.0:
        raise ValueError(f'final_fraction must be in (0, 1], got {final_fraction!r}')
    y0 = float(y[0]) if initial is None else float(initial)
    step = float(target) - y0
    direction = 1.0 if step >= 0.0 else -1.0
    beyond = float(np.max((y - target) * direction))
    overshoot = max(beyond, 0.0) / abs(step) if step != 0.0 else 0.0
    tail = max(1, int(math.ceil(final_fraction * y.size)))
    steady = float(target) - float(np.mean(y[-tail:]))
    tol = band * abs(step) if tolerance is None else float(tolerance)
    outside = np.flatnonzero(np.abs(y - target) > tol)
    if outside.size == 0:
        convergence: Optional[float] = 0.0
    elif outside[-1] == y.size - 1:
        convergence = None
    else:
        convergence = float(t[outside[-1] + 1] - t[0])
    return StepResponse(step=step, overshoot=overshoot, steady_state_error=steady,
                        convergence_time=convergence, tolerance=tol)
