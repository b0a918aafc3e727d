"""The factor on the process noise Q, learned from the scans (an innovation-based adaptive
estimate, by maximum likelihood on a grid).

Between two scans that inform the filter, the prior covariance is linear in Q:
P_prior = Phi P_post Phi^T + alpha Q_acc, with Q_acc = sum of Phi_k Q_k Phi_k^T the process
noise accumulated since the last informative scan (LandmarkEkf.q_acc, propagated with the
same F). So the scan's accepted innovations nu (stacked, at the prior, with their stacked H
and R) have the likelihood N(nu; 0, H (P_prior + (a - alpha) Q_acc) H^T + R) under any other
factor a, known in closed form. The log-likelihood of each factor of a grid (1 to the
configured maximum in steps of x1.5) is summed over the scans with exponential forgetting
(FORGETTING per scan, a memory of about 50 informative scans), and the factor used is a
quantile of the posterior this gives (a flat prior on the grid; EkfConfig's
process_noise_quantile, QUANTILE by default): erring towards too much noise, which widens
the ellipses, rather than too little, which makes them miss. A scan says something about Q
only when Q_acc is a fair part of its innovation covariance (after a stretch without
landmarks, or on a sparse sensor): scans where it is not (MIN_SHARE) are skipped, so a
tracking filter pays nothing.

Never below 1: the configured Q is a floor (a robot whose odometry is better than configured
keeps a somewhat pessimistic covariance, which is the safe side). Numpy only.
"""
from __future__ import annotations

import math

import numpy as np

FORGETTING = 0.98       # per informative scan [-]
MIN_SHARE = 0.05        # trace(S^-1 H alpha Q_acc H^T) / dim below this: not informative [-]
STEP = 1.5              # ratio between two factors of the grid [-]
QUANTILE = 0.9          # of the factor's posterior, the factor used (the default) [-]


def grid(maximum: float) -> np.ndarray:
    """The factors tried: 1, 1.5, 2.25, ... up to maximum (inclusive of 1 only when 1)."""
    if maximum <= 1.0:
        return np.ones(1)
    n = int(math.floor(math.log(maximum) / math.log(STEP) + 1e-9)) + 1
    return STEP ** np.arange(n)


def log_likelihoods(factors, value: float, b, W, P_prior, q_acc) -> np.ndarray:
    """log N(nu; 0, S(a)) for each factor a of `factors`, up to a constant the same for every
    factor (-inf where S(a) is not positive definite), with S(a) = H M(a) H^T + R and
    M(a) = P_prior + (a - value) Q_acc, the prior made with `value` moved to a. In the pose's
    3 x 3 terms, with W = H^T R^-1 H and b = H^T R^-1 nu (matrix determinant lemma and
    Woodbury, R the simple part):
        log det S(a)       = log det R + log det(I + M(a) W)
        nu^T S(a)^-1 nu    = nu^T R^-1 nu - b^T (I + M(a) W)^-1 M(a) b
    the terms of R alone drop out. Every factor at once, whatever the number of detections."""
    M = P_prior[None, :, :] + (np.asarray(factors, dtype=float) - value)[:, None, None] \
        * q_acc[None, :, :]
    A = np.eye(3)[None, :, :] + M @ W
    sign, log_det = np.linalg.slogdet(A)
    try:
        x = np.linalg.solve(A, (M @ b)[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        return np.full(len(M), -math.inf)
    loglik = -0.5 * (log_det - x.dot(b))
    return np.where(sign > 0, loglik, -math.inf)


class ProcessNoiseScale:
    """See the module doc. ``value`` is the factor to use; ``observe`` takes one scan."""

    def __init__(self, maximum: float, quantile: float = QUANTILE):
        if not 0.0 < quantile < 1.0:
            raise ValueError(f'quantile must be in (0, 1), got {quantile!r}')
        self.quantile = float(quantile)
        self.factors = grid(maximum)
        self.loglik = np.zeros(len(self.factors))
        self.value = 1.0
        self.scans = 0           # informative scans taken

    @property
    def enabled(self) -> bool:
        return len(self.factors) > 1

    def copy_from(self, other: 'ProcessNoiseScale') -> None:
        if len(other.factors) == len(self.factors):
            self.loglik = other.loglik.copy()
            self.value, self.scans = other.value, other.scans

    def share(self, W, P_prior, q_acc, dim: int) -> float:
        """The accumulated noise's share of the innovation covariance, unitless:
        value trace(S^-1 H Q_acc H^T) / dim with S = H P_prior H^T + R, computed in the pose's
        3 x 3 terms: H^T S^-1 H = (I + W P_prior)^-1 W with W = H^T R^-1 H (the push-through
        identity), so a scan of many detections costs no more than one of a few. NaN when
        singular."""
        try:
            return self.value * float(np.trace(np.linalg.solve(
                np.eye(3) + W.dot(P_prior), W.dot(q_acc)))) / dim
        except np.linalg.LinAlgError:
            return math.nan

    def informative(self, W, P_prior, q_acc, dim: int) -> bool:
        """The scan says something about Q (its share is at least MIN_SHARE)."""
        return self.enabled and dim > 0 and self.share(W, P_prior, q_acc, dim) >= MIN_SHARE

    def observe(self, nu, H, R, P_prior, q_acc, W=None, b=None) -> bool:
        """One scan: nu (2k,) the accepted detections' innovations at the prior, H (2k, 3)
        their Jacobians on the pose, R (2k, 2k) their noise, P_prior (3, 3) the pose block of
        the prior (made with the current value), q_acc (3, 3) the pose block of the process
        noise accumulated since the last informative scan; W = H^T R^-1 H and
        b = H^T R^-1 nu when the caller has them. Skipped unless ``informative``. True when the
        value changed."""
        if not self.enabled or len(nu) == 0:
            return False
        if W is None:
            try:
                W = H.T.dot(np.linalg.solve(R, H))
            except np.linalg.LinAlgError:
                return False
        if not self.informative(W, P_prior, q_acc, len(nu)):
            return False
        if b is None:
            try:
                b = H.T.dot(np.linalg.solve(R, nu))
            except np.linalg.LinAlgError:
                return False
        loglik = log_likelihoods(self.factors, self.value, b, W, P_prior, q_acc)
        if not np.isfinite(loglik).any():
            return False
        loglik -= np.max(loglik[np.isfinite(loglik)])
        self.loglik = FORGETTING * self.loglik + np.where(np.isfinite(loglik), loglik, -1e6)
        self.scans += 1
        # The factor at the quantile of its posterior (flat prior on the grid), not its
        # maximum: a factor too small publishes ellipses that miss the truth, one a little
        # too large only ellipses a little too wide.
        posterior = np.exp(self.loglik - self.loglik.max())
        cdf = np.cumsum(posterior) / posterior.sum()
        value = float(self.factors[min(int(np.searchsorted(cdf, self.quantile)),
                                       len(self.factors) - 1)])
        changed = value != self.value
        self.value = value
        return changed
