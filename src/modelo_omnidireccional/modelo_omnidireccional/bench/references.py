"""Independent references the benchmarks check their outputs against: filterpy's EKF
running the seed's filter, a brute-force association and a plain ray cast."""
from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from ..core.ekf import (ACCEPTED, AMBIGUOUS_POST, REJECTED, EkfConfig, LandmarkEkf,
                        measurement_jacobian, measurement_model, motion_jacobian, motion_model)
from ..core.geometry import wrap_angle

if TYPE_CHECKING:   # only for the annotation: bench.ekf imports this module
    from .ekf import EkfSequence


def _l1_association(x, z, posts) -> int:
    """The seed's association (min |d range| + |d bearing|), written independently of ours."""
    dx, dy = posts[:, 0] - x[0], posts[:, 1] - x[1]
    score = (np.abs(z[0] - np.hypot(dx, dy))
             + np.abs(wrap_angle(z[1] - (np.arctan2(dy, dx) - x[2]))))
    return int(np.argmin(score))


class FilterpySeedEkf:
    """The seed's model in filterpy.kalman.ExtendedKalmanFilter: the same f, F, h, H, per-step
    Q and R (the functions of core.ekf), filterpy's own predict/update algebra. The
    independent reference our EKF is checked against, here and in the EKF tests."""

    def __init__(self, config: EkfConfig, initial_pose):
        from filterpy.kalman import ExtendedKalmanFilter

        f = self.filter = ExtendedKalmanFilter(dim_x=3, dim_z=2)
        f.x = np.array(initial_pose, dtype=float).reshape(3, 1)
        f.P = np.diag(config.initial_covariance_diagonal)
        f.R = self.R = config.measurement_covariance
        f.Q = config.step_covariance
        f.predict_x = self._predict_x

    @property
    def x(self) -> np.ndarray:
        """(3,) the state (x, y, theta)."""
        return self.filter.x.ravel()

    @property
    def P(self) -> np.ndarray:
        return self.filter.P

    def _predict_x(self, u) -> None:
        self.filter.x = motion_model(self.filter.x.ravel(), u).reshape(3, 1)

    def predict(self, delta) -> None:
        """x <- f(x, delta) for a body-frame increment delta (dx, dy, dtheta), P <- F P F^T + Q."""
        self.filter.F = motion_jacobian(self.filter.x.ravel(), delta)
        self.filter.predict(u=delta)

    def update(self, z, post) -> None:
        """One detection z = (range, bearing) of the post at (x, y) in map."""
        self.filter.update(np.asarray(z, dtype=float).reshape(2, 1), _filterpy_jacobian,
                           _filterpy_hx, R=self.R, args=(post,), hx_args=(post,),
                           residual=_filterpy_residual)


def _filterpy_jacobian(x, post):
    return measurement_jacobian(x.ravel(), post)


def _filterpy_hx(x, post):
    return measurement_model(x.ravel(), post).reshape(2, 1)


def _filterpy_residual(a, b):
    y = a - b
    y[1] = wrap_angle(y[1])
    return y


def run_filterpy(seq: EkfSequence, config: EkfConfig):
    """FilterpySeedEkf replaying seq, the seed's L1 association done on its state outside the
    timed call. Returns (predict seconds, update seconds, poses, covariances, posts used)."""
    ref = FilterpySeedEkf(config, seq.initial_pose)
    clock = time.perf_counter
    t_predict = t_update = 0.0
    poses, covariances, used = [], [], []
    for delta, zs in zip(seq.deltas, seq.landmarks):
        if delta is not None:
            start = clock()
            ref.predict(delta)
            t_predict += clock() - start
        for z in zs:
            index = _l1_association(ref.x, z, seq.posts)   # untimed: not filterpy's
            post = seq.posts[index]
            start = clock()
            ref.update(z, post)
            t_update += clock() - start
            used.append(index)
        poses.append(ref.x.copy())
        covariances.append(ref.P.copy())
    return t_predict, t_update, np.array(poses), np.array(covariances), used


def posterior_difference(poses_a, cov_a, poses_b, cov_b) -> float:
    """max |a - b| over x, y, wrapped yaw and every covariance entry, over all rows."""
    position = np.abs(poses_a[:, :2] - poses_b[:, :2]).max()
    yaw = np.abs(wrap_angle(poses_a[:, 2] - poses_b[:, 2])).max()
    return float(max(position, yaw, np.abs(cov_a - cov_b).max()))


def reference_association(ekf: LandmarkEkf, z) -> tuple[str, int]:
    """The gated nearest-neighbour rule of EkfConfig (mahalanobis), by brute force with
    matrices: S = H P H^T + R and d2 = y^T S^-1 y for every post."""
    config, x, P = ekf.config, ekf.x[:3], ekf.P[:3, :3]   # H is zero on any scale states
    R = config.measurement_covariance
    d2 = np.full(len(ekf.posts), math.inf)
    for i, post in enumerate(ekf.posts):
        H = measurement_jacobian(x, post)
        h = measurement_model(x, post)
        y = np.array([z[0] - h[0], wrap_angle(z[1] - h[1])])
        d2[i] = y @ np.linalg.solve(H @ P @ H.T + R, y)
    order = np.argsort(d2)
    best, runner_up = int(order[0]), float(d2[order[1]]) if len(order) > 1 else math.inf
    if d2[best] > config.gate_threshold:
        return REJECTED, best
    if runner_up < d2[best] + config.ambiguity_margin:
        return AMBIGUOUS_POST, best
    return ACCEPTED, best


def reference_cast(ox: float, oy: float, angles, circles, max_range: float) -> np.ndarray:
    """Nearest positive root of |o + t d - c| = r per beam, scalar textbook formula."""
    out = np.full(len(angles), math.inf)
    for k, angle in enumerate(angles):
        dx, dy = math.cos(angle), math.sin(angle)
        for cx, cy, r in circles:
            fx, fy = ox - cx, oy - cy
            b = dx * fx + dy * fy
            c = fx * fx + fy * fy - r * r
            disc = b * b - c
            if disc < 0.0:
                continue
            t = -b - math.sqrt(disc)
            if t >= 0.0 and t < out[k]:
                out[k] = t
    out[out > max_range] = math.inf
    return out
