"""The scan likelihood that ranks poses (the global search) and hypotheses (the bank), and the
measurement model's pieces vectorised over posts."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .common import LOG_TWO_PI, _check_positive, _check_probability, _wrap
from .visibility import ScannerModel


@dataclass(frozen=True)
class ScoringConfig:
    """The scan likelihood model that ranks poses (global search) and hypotheses (bank).

    Only differences of scores matter. A detection explained by a post is worth
    log(P_D / lambda) - log(2 pi sqrt det S) - NIS/2 (about +15 for the defaults and a good
    fit) against being clutter; a post that should have been seen and was not costs
    log(1 - P_D) (-2.3)."""

    # Probability that the detector reports a post the ScannerModel counts as visible.
    # Measured ~0.999 on the simulator; 0.9 leaves room for occluders that are not in the
    # map (a person, a distractor cylinder), which would otherwise count against the truth.
    detection_probability: float = 0.9
    # Expected false detections per scan over the whole field of view and range (the
    # detector rejects walls, corners and 0.2-0.3 m cylinders; 0.1 is a margin) [-].
    false_detections_per_scan: float = 0.1
    # Two poses (or hypotheses) whose scores differ by less than this fit equally well:
    # both are kept. ln(1e6): a likelihood ratio of a million decides [-]. The scores are
    # approximations (the visibility model's edges, the detections' independence), so the
    # bound is kept well above the SPRT's nominal ln(1000): with a noisy sensor among
    # near-congruent clusters of landmarks ln(1000) pruned the right pose within a second;
    # a LiDAR earns tens per scan, so its relocalization takes no longer.
    ambiguity_log_ratio: float = math.log(1e6)

    def __post_init__(self):
        _check_probability(self, 'detection_probability')
        _check_positive(self, 'false_detections_per_scan')
        _check_positive(self, 'ambiguity_log_ratio')

    def clutter_density(self, scanner: ScannerModel) -> float:
        """lambda: false detections per scan per unit of (range [m] x bearing [rad])."""
        return self.false_detections_per_scan / (scanner.visible_range_max
                                                 * scanner.field_of_view)


def scan_log_likelihood(n_explained: int, nis_sum: float, log_det_S: float, n_missed: int,
                        scoring: ScoringConfig, scanner: ScannerModel) -> float:
    """Log-likelihood ratio of one scan under a pose against "every detection is clutter".

    n_explained detections paired with posts, their joint NIS (y^T S^-1 y summed) and
    log det of their joint innovation covariance S (2 n_explained square); n_missed posts
    that should have been seen and were not. Unpaired detections count as clutter (0)."""
    p_d = scoring.detection_probability
    per_detection = math.log(p_d / scoring.clutter_density(scanner)) - LOG_TWO_PI
    return (n_explained * per_detection - 0.5 * (nis_sum + log_det_S)
            + n_missed * math.log1p(-p_d))


def predict_measurements(pose, posts):
    """(h, H): predicted (range, bearing) (K, 2) of posts (K, 2) from pose, and the
    Jacobians H = dh/dpose (K, 2, 3) (the EKF's measurement_jacobian, vectorised)."""
    dx = posts[:, 0] - pose[0]
    dy = posts[:, 1] - pose[1]
    q = np.maximum(dx * dx + dy * dy, 1e-18)
    rho = np.sqrt(q)
    h = np.stack((rho, _wrap(np.arctan2(dy, dx) - pose[2])), axis=1)
    H = np.zeros((posts.shape[0], 2, 3))
    H[:, 0, 0], H[:, 0, 1] = -dx / rho, -dy / rho
    H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
    return h, H


def _inverse_2x2(A):
    """Closed-form inverses and determinants of (..., 2, 2) matrices."""
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    inv = np.empty_like(A)
    inv[..., 0, 0], inv[..., 0, 1] = d / det, -b / det
    inv[..., 1, 0], inv[..., 1, 1] = -c / det, a / det
    return inv, det


def joint_innovation_log_det(pose, P, posts, R) -> float:
    """log det S of the joint innovation covariance S = H P H^T + blockdiag(R_k) of
    detections of posts (K, 2) with covariances R (K, 2, 2), from pose with covariance P
    (3, 3). The Occam factor of a hypothesis' scan likelihood: a broad prior explains
    anything, and pays for it here."""
    if len(posts) == 0:
        return 0.0
    _, H = predict_measurements(pose, posts)
    Hs = H.reshape(-1, 3)
    S = Hs @ P @ Hs.T
    k = len(posts)
    for i in range(k):
        S[2 * i:2 * i + 2, 2 * i:2 * i + 2] += R[i]
    sign, log_det = np.linalg.slogdet(S)
    return float(log_det) if sign > 0 else math.inf
