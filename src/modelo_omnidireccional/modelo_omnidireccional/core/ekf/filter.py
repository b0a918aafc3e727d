"""LandmarkEkf: the filter itself (predict with the odometry increment, update with
range/bearing detections of known posts, Joseph form), on the models of models.py and the
association of association.py. See the package doc for the equations."""
from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np

from ..errors import ConfigError
from ..geometry import wrap_angle
from . import joint
from .adaptive import ProcessNoiseScale
from .association import ACCEPTED, AMBIGUOUS_POST, INVALID, REJECTED, Association, associate
from .config import EkfConfig
from .search.scoring import predict_measurements
from .models import (MIN_POST_DISTANCE, body_to_map_noise_terms, innovation_terms,
                     invariant_pose_covariance, motion_terms, range_bearing, velocity_increment)


UNCONFIRMED = 'unconfirmed'   # the reason's start for a detection waiting for a second sighting


class PredictResult(NamedTuple):
    accepted: bool
    reason: str = ''


class UpdateResult(NamedTuple):
    """Outcome of one landmark update; nis = y^T S^-1 y of the applied update (None when
    no update was applied)."""
    status: str
    reason: str = ''
    post: int = -1
    nis: Optional[float] = None
    innovation: Optional[np.ndarray] = None   # y = z - h(x), bearing wrapped [m, rad]

    @property
    def accepted(self) -> bool:
        return self.status == ACCEPTED


def validate_posts(posts) -> np.ndarray:
    """The map as a float (N, 2) array of post centres in map [m]; ConfigError otherwise."""
    try:
        array = np.array(posts, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f'posts must be an (N, 2) array of numbers, got {posts!r}') from None
    if array.ndim != 2 or array.shape[1] != 2 or array.shape[0] == 0:
        raise ConfigError(f'posts must be a non-empty (N, 2) array, got shape {array.shape}')
    if not np.isfinite(array).all():
        raise ConfigError('posts must be finite, got NaN or inf')
    return array


def _covariance_problem(R) -> str:
    """'' if R is a finite symmetric positive-definite 2x2, else why not."""
    if R.shape != (2, 2) or not np.isfinite(R).all():
        return 'measurement covariance must be a finite 2x2 matrix'
    if abs(R[0, 1] - R[1, 0]) > 1e-9 * (abs(R[0, 0]) + abs(R[1, 1])):
        return 'measurement covariance must be symmetric'
    if R[0, 0] <= 0.0 or R[0, 0] * R[1, 1] - R[0, 1] * R[1, 0] <= 0.0:
        return 'measurement covariance must be positive definite'
    return ''


def positive_definite(P) -> bool:
    """P (symmetric, 3x3 or 6x6: the filter's two state sizes) is positive definite, and
    finite: Sylvester's criterion on a 3x3, the pivots of an elimination on a 6x6 (the tests
    check both against numpy's Cholesky)."""
    if P.shape[0] == 3:
        (a, b, c), (_, d, e), (_, _, f) = P.tolist()
        minor2 = a * d - b * b
        det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
        return a > 0.0 and minor2 > 0.0 and det > 0.0 and math.isfinite(det)
    if P.shape[0] == 6:
        return positive_definite_6(P.tolist())
    raise ValueError(f'positive_definite takes a 3x3 or 6x6 matrix, got {P.shape}')


def positive_definite_6(rows) -> bool:
    """Symmetric Gaussian elimination (the D of L D L^T) of a 6x6 given as nested lists,
    written out: it is positive definite iff every pivot is > 0. The six-state filter checks
    every posterior; this takes about 2 us where the loop form or np.linalg.cholesky take
    7-8 (test_ekf compares it with np.linalg.cholesky on seeded near-singular matrices).
    Reads the lower triangle; a NaN or inf anywhere makes the sum non-finite."""
    if not math.isfinite(sum(map(sum, rows))):
        return False
    (m00, _, _, _, _, _), (m10, m11, _, _, _, _), (m20, m21, m22, _, _, _), \
        (m30, m31, m32, m33, _, _), (m40, m41, m42, m43, m44, _), \
        (m50, m51, m52, m53, m54, m55) = rows
    if not m00 > 0.0:
        return False
    f = m10 / m00
    m11 -= f * m10
    f = m20 / m00
    m21 -= f * m10; m22 -= f * m20                                      # noqa: E702
    f = m30 / m00
    m31 -= f * m10; m32 -= f * m20; m33 -= f * m30                      # noqa: E702
    f = m40 / m00
    m41 -= f * m10; m42 -= f * m20; m43 -= f * m30; m44 -= f * m40      # noqa: E702
    f = m50 / m00
    m51 -= f * m10; m52 -= f * m20; m53 -= f * m30; m54 -= f * m40; m55 -= f * m50  # noqa: E702
    if not m11 > 0.0:
        return False
    f = m21 / m11
    m22 -= f * m21
    f = m31 / m11
    m32 -= f * m21; m33 -= f * m31                                      # noqa: E702
    f = m41 / m11
    m42 -= f * m21; m43 -= f * m31; m44 -= f * m41                      # noqa: E702
    f = m51 / m11
    m52 -= f * m21; m53 -= f * m31; m54 -= f * m41; m55 -= f * m51      # noqa: E702
    if not m22 > 0.0:
        return False
    f = m32 / m22
    m33 -= f * m32
    f = m42 / m22
    m43 -= f * m32; m44 -= f * m42                                      # noqa: E702
    f = m52 / m22
    m53 -= f * m32; m54 -= f * m42; m55 -= f * m52                      # noqa: E702
    if not m33 > 0.0:
        return False
    f = m43 / m33
    m44 -= f * m43
    f = m53 / m33
    m54 -= f * m43; m55 -= f * m53                                      # noqa: E702
    if not m44 > 0.0:
        return False
    f = m54 / m44
    m55 -= f * m54
    return m55 > 0.0 and math.isfinite(m55)


class LandmarkEkf:
    """EKF on (x, y, theta) in map, optionally with the odometry scales (s_x, s_y, s_theta),
    with range/bearing updates on known posts.

    Attributes follow filterpy: ``x`` (n,), ``P`` (n, n), n = config.state_dimension (3, or
    6 with estimate_odometry_scale); ``pose``/``pose_covariance`` are the (x, y, theta)
    block and ``scales``/``scale_covariance`` the scale block; after ``predict``: ``F``, ``Q``,
    ``x_prior``, ``P_prior``; after an update: ``H``, ``R``, ``S``, ``K``, ``y``, ``nis``,
    ``x_post``, ``P_post``. As in filterpy the prior is the last prediction, so for the
    sequential updates of one scan it is the scan's prior; x/P are always the latest.

    Node-facing methods never raise on bad run-time input: they return a result whose
    status/reason say why it was refused, and the state is left untouched.
    """

    def __init__(self, config: EkfConfig, initial_pose, initial_covariance=None, posts=None):
        if not isinstance(config, EkfConfig):
            raise ConfigError(f'config must be an EkfConfig, got {type(config).__name__}')
        self.config = config
        self._gate = config.gate_threshold
        self._R_config = config.measurement_covariance
        self.dim = config.state_dimension
        self._I = np.eye(self.dim)
        self._scale_noise_density2 = tuple(q * q for q in config.scale_noise_density)
        self._step_covariance = config.step_covariance
        self._R_list = self._R_config.tolist()
        self._R_config_inv = np.linalg.inv(self._R_config)
        self._margin = config.ambiguity_margin
        self._l1 = config.association == 'l1'
        # The map as two contiguous columns, for the association (rebuilt when posts change).
        self._columns_of = None
        self._post_x = self._post_y = None
        self.posts: Optional[np.ndarray] = None
        if posts is not None:
            self.set_posts(posts)
        # The learned factor on Q (adaptive.py): a property of the robot, kept over resets.
        self.noise = ProcessNoiseScale(config.max_process_noise_scale,
                                       config.process_noise_quantile)
        # The sensor's detection model the joint association weighs with: the configured
        # one until the localizer learns the sensor (HypothesisBank._update_sensor_rates).
        self.detection_probability = config.detection_probability
        self.clutter_density = config.clutter_density
        self._published = None        # (key, published_covariance) of the last state asked
        self.reset(initial_pose, initial_covariance)

    # --- state ------------------------------------------------------------------------------

    def reset(self, pose, covariance=None) -> None:
        """Start again from pose (x, y, theta) in map, covariance 3x3 (default Sigma0). With
        scale estimation the scales start at 1 with initial_scale_std, uncorrelated with the
        pose; pose and covariance may also be the whole state (6, 6x6) to carry scales over.
        There is no default pose on purpose: starting at the origin was the seed's bug.
        Raises ConfigError on a non-finite pose or a non-PD covariance."""
        n = self.dim
        x = np.array(pose, dtype=float).reshape(-1)
        if x.shape not in ((3,), (n,)) or not np.isfinite(x).all():
            raise ConfigError(f'initial pose must be 3 finite numbers (x, y, theta), got {pose!r}')
        if x.shape != (n,):
            x = np.concatenate((x, np.ones(n - 3)))   # scales: no slip until measured
        sigma0 = self.config.initial_covariance
        if covariance is None:
            P = sigma0
        else:
            P = np.array(covariance, dtype=float)
            if P.shape not in ((3, 3), (n, n)) or not np.isfinite(P).all() \
                    or not np.allclose(P, P.T):
                raise ConfigError(f'initial covariance must be a finite symmetric 3x3 (or {n}x{n}) '
                                  'matrix')
            if np.linalg.eigvalsh(P).min() <= 0.0:
                raise ConfigError('initial covariance must be positive definite')
            if P.shape != (n, n):
                full = sigma0.copy()
                full[:3, :3] = P
                P = full
        x[2] = wrap_angle(x[2])
        self.set_state(x, P, np.zeros((n, n)))
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
        self.F = np.eye(n)
        self.Q = np.zeros((n, n))
        self.H = np.zeros((2, n))
        self.R = self._R_config.copy()
        self.S = np.zeros((2, 2))
        self.K = np.zeros((n, 2))
        self.y = np.zeros(2)
        self.nis: Optional[float] = None
        self.scan_informed = False      # the last update_scan changed the state
        self.scan_densities = None      # {detection: density under the prior} of that scan

    def set_state(self, x, P, q_acc=None) -> None:
        """Overwrite the mean and covariance (used to rewind; no validation on purpose), and
        the process noise accumulated since the last informative scan when given."""
        self.x = np.array(x, dtype=float)
        self.P = np.array(P, dtype=float)
        if q_acc is not None:
            self.q_acc = np.array(q_acc, dtype=float)

    def learn_process_noise(self, x_prior, P_prior, q_acc, detections, updates) -> bool:
        """Feed an informative scan to the learned factor on Q (adaptive.py): its accepted
        detections' innovations at the prior (x_prior, P_prior, with q_acc the noise
        accumulated before it). True when the factor changed."""
        rows = [(i, u.post) for i, u in enumerate(updates)
                if u.status == ACCEPTED and u.post is not None and u.post >= 0]
        if not rows or not self.noise.enabled or self.posts is None:
            return False
        h, H = predict_measurements(x_prior[:3], self.posts[[post for _, post in rows]])
        # W = H^T R^-1 H, one detection's 2 x 3 block at a time (R is block-diagonal): what
        # decides whether the scan is informative, before anything of size 2k is built.
        W = np.einsum('kia,ij,kjb->ab', H, self._R_config_inv, H)
        k = len(rows)
        P_pose, q_pose = P_prior[:3, :3], q_acc[:3, :3]
        if not self.noise.informative(W, P_pose, q_pose, 2 * k):
            return False      # the usual case when tracking: a scan says nothing about Q
        z = np.array([[float(detections[i][0]), float(detections[i][1])] for i, _ in rows])
        nu = z - h
        nu[:, 1] = np.remainder(nu[:, 1] + math.pi, 2.0 * math.pi) - math.pi
        b = np.einsum('kia,ij,kj->a', H, self._R_config_inv, nu)     # H^T R^-1 nu
        R = np.kron(np.eye(k), self._R_config)
        return self.noise.observe(nu.reshape(-1), H.reshape(2 * k, 3), R, P_pose, q_pose,
                                  W=W, b=b)

    def inflate_pose(self, variances) -> None:
        """Add diag(variances) (x [m^2], y [m^2], theta [rad^2]) to the pose covariance."""
        self.P[:3, :3] += np.diag(np.asarray(variances, dtype=float))

    @property
    def pose(self) -> np.ndarray:
        """(x [m], y [m], theta [rad]) of base_link in map (a view of x)."""
        return self.x[:3]

    @property
    def pose_covariance(self) -> np.ndarray:
        """The 3x3 (x, y, theta) block of P (a view)."""
        return self.P[:3, :3]

    def published_covariance(self) -> np.ndarray:
        """The pose covariance to publish (a new array): with invariant_update, the second
        moment about the estimate of the invariant error's distribution
        (models.invariant_pose_covariance: P's block to first order, wider where an
        uncertain heading curves the poses held possible); else P's block."""
        if self.config.invariant_update:
            # The same state is asked for more than once (the node's outputs, a trace's row):
            # computed once per (pose, pose block), keyed on their exact bytes.
            key = self.x[:3].tobytes() + self.P[:3, :3].tobytes()
            cached = self._published
            if cached is None or cached[0] != key:
                cached = self._published = (key, invariant_pose_covariance(self.x[:3],
                                                                           self.P[:3, :3]))
            return cached[1].copy()
        return self.P[:3, :3].copy()

    @property
    def scales(self) -> np.ndarray:
        """Estimated odometry scales (s_x, s_y, s_theta) [-] (ground truth / odometry); ones
        when they are not estimated."""
        return self.x[3:6].copy() if self.dim == 6 else np.ones(3)

    @property
    def scale_covariance(self) -> np.ndarray:
        """3x3 covariance of the scales; zeros when they are not estimated."""
        return self.P[3:6, 3:6].copy() if self.dim == 6 else np.zeros((3, 3))

    def set_sensor_rates(self, detection_probability: float, clutter_density: float) -> None:
        """The detection probability [-] and clutter density [1 / (m rad)] the joint
        association uses from now on (the localizer's learned ones; validated there)."""
        self.detection_probability = float(detection_probability)
        self.clutter_density = float(clutter_density)

    def set_posts(self, posts) -> None:
        """Replace the map: (N, 2) post centres in map [m]. Raises ConfigError if invalid."""
        self.posts = validate_posts(posts)

    # --- predict ------------------------------------------------------------------------------

    def predict(self, delta, dt: float, count_as_step: bool = True) -> PredictResult:
        """x <- f(x, delta), P <- F P F^T + Q, for a body-frame increment delta = (dx [m],
        dy [m], dtheta [rad]) over dt [s]. count_as_step=False for a partial step (to a scan
        stamp between odometry messages): the seed's per-step Q is then added only once per
        odometry step."""
        try:
            if len(delta) != 3:
                return PredictResult(False, 'increment must have 3 entries (dx, dy, dtheta)')
            d0, d1, d2 = float(delta[0]), float(delta[1]), float(delta[2])
            dt = float(dt)
        except (TypeError, ValueError):
            return PredictResult(False, 'increment must be 3 numbers and dt a number')
        if not (math.isfinite(d0) and math.isfinite(d1) and math.isfinite(d2)):
            return PredictResult(False, 'increment is not finite')
        if not (math.isfinite(dt) and dt >= 0.0):
            return PredictResult(False, f'dt must be finite and >= 0, got {dt!r}')
        # Scalar arithmetic and one np.array per matrix: on 3- and 6-vectors each numpy call
        # costs more than the arithmetic (predict runs at the odometry rate and per scan).
        x0, x1, th = self.x[:3].tolist()
        config = self.config
        if self.dim == 3:
            x_0, x_1, x_2, f02, f12, c, s = motion_terms(x0, x1, th, d0, d1, d2)
        else:
            sx, sy, st = self.x[3:6].tolist()
            ex, ey, et = sx * d0, sy * d1, st * d2     # the scaled body increment
            x_0, x_1, x_2, f02, f12, c, s = motion_terms(x0, x1, th, ex, ey, et)
        if config.process_noise == 'per_step':
            Q_pose = self._step_covariance if count_as_step else np.zeros((3, 3))
        else:
            (qx, qy, qt), (kx, ky, kt) = config.noise_density, config.noise_per_distance
            Q_pose = body_to_map_noise_terms(c, s, qx * qx * dt + kx * kx * abs(d0),
                                             qy * qy * dt + ky * ky * abs(d1),
                                             qt * qt * dt + kt * kt * abs(d2))
        if self.dim == 3:
            F = np.array(((1.0, 0.0, f02), (0.0, 1.0, f12), (0.0, 0.0, 1.0)))
            Q = np.array(Q_pose, dtype=float)
            x_new = np.array((x_0, x_1, x_2))
        else:
            # Identity plus seven entries, set one by one (cheaper than a 36-entry np.array).
            F = self._I.copy()
            F[0, 2], F[1, 2] = f02, f12
            F[0, 3], F[0, 4] = c * d0, -s * d1
            F[1, 3], F[1, 4] = s * d0, c * d1
            F[2, 5] = d2
            Q = np.zeros((6, 6))
            Q[:3, :3] = Q_pose
            sqx, sqy, sqt = self._scale_noise_density2
            Q[3, 3], Q[4, 4], Q[5, 5] = sqx * dt, sqy * dt, sqt * dt
            x_new = np.array((x_0, x_1, x_2, sx, sy, st))
        # ndarray.dot: the same BLAS product as @, with half its call overhead on these sizes.
        scale = self.noise.value
        P = F.dot(self.P).dot(F.T) + (Q if scale == 1.0 else scale * Q)
        P = 0.5 * (P + P.T)
        if not positive_definite(P):
            return PredictResult(False, 'covariance would overflow')
        if self.noise.enabled:
            self.q_acc = F.dot(self.q_acc).dot(F.T) + Q
        self.F, self.Q = F, (Q if scale == 1.0 else scale * Q)
        self.x = x_new
        self.P = P
        self.x_prior, self.P_prior = x_new.copy(), P.copy()
        return PredictResult(True)

    def predict_velocity(self, twist, dt: float, count_as_step: bool = True) -> PredictResult:
        """The seed's prediction: delta = (vx, vy, w) * dt with the twist in base_link."""
        try:
            delta = velocity_increment(twist, float(dt))
        except (TypeError, ValueError):
            return PredictResult(False, 'twist must be 3 numbers (vx, vy, wz) and dt a number')
        if delta.shape != (3,):
            return PredictResult(False, 'twist must have 3 entries (vx, vy, wz)')
        return self.predict(delta, dt, count_as_step)

    # --- measurement ------------------------------------------------------------------------------

    def _measurement_noise(self, R):
        """(R, reason) for one detection: the configured R, or the detector's (validated)."""
        if R is None:
            if self.config.measurement_noise == 'detector':
                return None, 'measurement_noise is "detector" but no covariance was given'
            return self._R_config, ''
        R = np.asarray(R, dtype=float)
        problem = _covariance_problem(R)
        return (None, problem) if problem else (0.5 * (R + R.T), '')

    @staticmethod
    def _valid_measurement(z) -> str:
        try:
            if len(z) != 2:
                return 'measurement must be (range, bearing)'
            rng, brg = float(z[0]), float(z[1])
        except (TypeError, ValueError):
            return 'measurement must be two numbers (range, bearing)'
        if not (math.isfinite(rng) and math.isfinite(brg)):
            return 'measurement is not finite'
        if rng <= 0.0:
            return f'range must be positive, got {rng!r}'
        return ''

    def associate(self, z, R=None) -> Association:
        """Match a detection z = (range [m], bearing [rad]) in base_link to a post of the map.

        'mahalanobis': the post with the least squared Mahalanobis distance d2 = y^T S^-1 y
        of its innovation; REJECTED if d2 > gate (chi^2, 2 DoF, gate_probability);
        AMBIGUOUS_POST if another post has d2 < d2_best + ambiguity_margin (with the default
        margin, two posts inside the gate are always ambiguous).
        'l1' (seed): argmin over posts of |d range| + |d bearing| (bearing difference
        wrapped to (-pi, pi]), never gated."""
        return self._associate(z, R)[0]

    def _associate(self, z, R=None):
        """(Association, _innovation_terms' terms for the matched post + (R,), or None)."""
        problem = self._valid_measurement(z)
        if problem:
            return Association(INVALID, reason=problem), None
        if self.posts is None:
            return Association(INVALID, reason='no map of posts yet'), None
        R, problem = self._measurement_noise(R)
        if problem:
            return Association(INVALID, reason=problem), None
        R_list = self._R_list if R is self._R_config else R.tolist()
        return associate(self, float(z[0]), float(z[1]), R, R_list)

    # --- update -----------------------------------------------------------------------------------

    def carry(self, P, shift):
        """P carried to an estimate moved by shift (its first two terms, the position [m]) as
        the right-invariant error on SE(2) moves: T P T^T with T the identity but for
        T[:2, 2] = J shift, J the rotation by +90 deg. With the right-invariant error
        eta = X_est X_true^-1 (X in SE(2)), the pose error's own covariance does not depend
        on the estimate, and the additive one is (dp, dtheta) = M(p_est) (v, omega) with
        M(p) = [[-I, -J p], [0, -1]], so moving the estimate from p to p + shift maps it by
        M(p + shift) M(p)^-1 = T. This is what makes the update the invariant EKF's (Barrau
        and Bonnabel 2017): the prediction already maps it exactly (F = M(p_k+1) M(p_k)^-1
        for the pose), and a landmark's rotation about itself, unobservable from one
        detection, stays so from the corrected estimate: (J (p - l), 1) goes to
        (J (p + shift - l), 1). Identity on the scale states; a congruence, so P stays
        positive definite. Returns P unchanged when invariant_update is off."""
        if not self.config.invariant_update:
            return P
        dx, dy = float(shift[0]), float(shift[1])
        if dx == 0.0 and dy == 0.0:
            return P
        c = np.array((-dy, dx))
        P = P.copy()
        P[:2] += np.outer(c, P[2])
        P[:, :2] += np.outer(P[:, 2], c)
        return 0.5 * (P + P.T)

    def _apply(self, terms, post: int, carry: bool = True) -> UpdateResult:
        """The Kalman update for one detection; terms are _innovation_terms' (innovation,
        H = [[a, b, 0], [c, e, -1]] on the pose (zero on the scales), S = H P H^T + R) and R.
        The 2x2 algebra is scalar; the n x n products stay numpy matmuls (as few calls as
        possible: on these sizes each call's overhead is the cost)."""
        y_range, y_bearing, a, b, c, e, s00, s01, s11, R = terms
        det = s00 * s11 - s01 * s01
        if not (det > 0.0 and math.isfinite(det)):
            return UpdateResult(INVALID, 'innovation covariance is singular', post)
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det                  # closed-form S^-1
        y = np.array((y_range, wrap_angle(y_bearing)))
        P = self.P
        # K = P H^T S^-1 = P[:, :3] (H_pose^T S^-1): only the pose columns of P meet H (zero
        # on the scales), and H_pose^T S^-1 (3x2) is cheaper in scalars than as two products.
        # ndarray.dot: the same BLAS product as @, with half its call overhead on these sizes.
        K = P[:, :3].dot(np.array(((a * i00 + c * i01, a * i01 + c * i11),
                                   (b * i00 + e * i01, b * i01 + e * i11),
                                   (-i01, -i11))))
        x = self.x + K.dot(y)
        if not math.isfinite(x.sum()):
            return UpdateResult(INVALID, 'update would make the state non-finite', post)
        x[2] = wrap_angle(x[2])
        # Joseph form (I-KH) P (I-KH)^T + K R K^T: a sum of PSD terms, so P stays symmetric
        # positive definite under round-off, and it is right for any gain K, where the short
        # form (I-KH) P holds only for the exact optimal gain and drifts over many updates.
        if self.dim == 3:
            H = np.array(((a, b, 0.0), (c, e, -1.0)))
        else:
            H = np.array(((a, b, 0.0, 0.0, 0.0, 0.0), (c, e, -1.0, 0.0, 0.0, 0.0)))
        I_KH = self._I - K.dot(H)
        P = I_KH.dot(P).dot(I_KH.T) + K.dot(R).dot(K.T)
        P = 0.5 * (P + P.T)
        if carry:
            P = self.carry(P, x[:2] - self.x[:2])
        if not positive_definite(P):
            # Only reachable with absurd conditioning (e.g. P ~ 1e8, R ~ 1e-14); refusing
            # keeps the last valid state rather than a covariance that is no longer one.
            return UpdateResult(INVALID, 'update would make the covariance non-PD', post)
        self.x, self.P = x, P
        self.H, self.R, self.K, self.y = H, R, K, y
        self.S = np.array(((s00, s01), (s01, s11)))
        y0, y1 = y.tolist()
        self.nis = y0 * (i00 * y0 + i01 * y1) + y1 * (i01 * y0 + i11 * y1)   # y^T S^-1 y
        self.x_post, self.P_post = x.copy(), P.copy()
        return UpdateResult(ACCEPTED, '', post, self.nis, y)

    def update(self, z, post, R=None) -> UpdateResult:
        """Update with a detection z = (range [m], bearing [rad]) in base_link known to be
        the post with index post (int) of the map, or a post position (2,) in map."""
        problem = self._valid_measurement(z)
        if problem:
            return UpdateResult(INVALID, problem)
        R, problem = self._measurement_noise(R)
        if problem:
            return UpdateResult(INVALID, problem)
        if isinstance(post, (int, np.integer)):
            if self.posts is None or not 0 <= post < len(self.posts):
                return UpdateResult(INVALID, f'no post with index {post}')
            index, position = int(post), self.posts[post]
        else:
            index, position = -1, np.asarray(post, dtype=float)
            if position.shape != (2,) or not np.isfinite(position).all():
                return UpdateResult(INVALID, 'post position must be 2 finite numbers')
        if math.hypot(position[0] - self.x[0], position[1] - self.x[1]) <= MIN_POST_DISTANCE:
            return UpdateResult(INVALID, 'post is at the estimated position', index)
        x0, x1, th = self.x[:3].tolist()
        dx, dy = float(position[0]) - x0, float(position[1]) - x1
        # The innovation in scalars; the bearing innovation is wrapped in _apply.
        expected_range, expected_bearing = range_bearing(dx, dy, th)
        y_range = float(z[0]) - expected_range
        y_bearing = float(z[1]) - expected_bearing
        terms = innovation_terms(self.P[:3, :3].tolist(), R.tolist(), dx, dy, y_range,
                                  y_bearing)[1]
        return self._apply(terms + (R,), index)

    def update_landmark(self, z, R=None) -> UpdateResult:
        """Associate a detection to the map, then update with it (if accepted)."""
        association, terms = self._associate(z, R)
        if terms is None:
            return UpdateResult(association.status, association.reason, association.post)
        return self._apply(terms, association.post)

    def update_scan(self, detections, covariances=None, corroborated=None) -> list:
        """The updates of one scan's detections (M, 2) of (range [m], bearing [rad]) in
        base_link, with optional (M, 2, 2) covariances: jointly with association 'joint'
        (joint.py), else sequentially (update_scan_sequential). Returns M UpdateResults in
        the detections' order; ``scan_informed`` says whether the state changed,
        ``scan_densities`` holds each valid detection's density under the prior (the
        sum over the posts in its gate of P_D N(y; 0, S), 0 when none) for the evidence a
        hypothesis collects (hypotheses.py).

        corroborated: with 'joint', a function of a detection's index that says whether an
        earlier scan saw the same object (the timeline's tracks answer it). A detection
        whose clutter probability (``clutter_risk``) exceeds EkfConfig.corroboration_risk
        and that nobody saw before is not applied: AMBIGUOUS_POST with its likeliest post
        and the reason 'unconfirmed'. Those risky at the prior are weighed again once the
        scan's safe detections have tightened the pose. None: every detection counts as
        corroborated."""
        if self.config.association == 'joint':
            return self._update_scan_joint(detections, covariances, corroborated)
        results = self.update_scan_sequential(detections, covariances)
        self.scan_informed = any(r.status == ACCEPTED for r in results)
        self.scan_densities = None
        return results

    @staticmethod
    def clutter_risk(options, log_pair_prior: float) -> float:
        """Probability that a detection is clutter rather than one of the posts in its gate
        (joint.Candidate options), under the sensor model alone: 1 / (1 + sum_j odds_j),
        odds_j = P_D N(y_j; 0, S_j) / (lambda (1 - P_D)), the single-detection form of the
        joint events' likelihood."""
        total = 0.0
        for k in options:
            log_odds = log_pair_prior + k.log_likelihood
            if log_odds > 700.0:
                return 0.0
            total += math.exp(log_odds)
        return 1.0 / (1.0 + total)

    def _update_scan_joint(self, detections, covariances=None, corroborated=None) -> list:
        """Joint association of the scan and its (mixture-collapsed) updates; joint.py."""
        if isinstance(detections, np.ndarray) and detections.dtype.kind == 'f':
            detections = detections.tolist()
        m = len(detections)
        results: list = [None] * m
        z = np.zeros((m, 2))
        R_rows = np.zeros((m, 2, 2))
        valid = []
        for i, zi in enumerate(detections):
            problem = self._valid_measurement(zi)
            R = None
            if not problem:
                if self.posts is None:
                    problem = 'no map of posts yet'
                else:
                    R, problem = self._measurement_noise(None if covariances is None
                                                         else covariances[i])
            if problem:
                results[i] = UpdateResult(INVALID, problem)
                continue
            z[i] = (float(zi[0]), float(zi[1]))
            R_rows[i] = R
            valid.append(i)
        self.scan_informed = False
        self.scan_densities = {}
        config = self.config
        p_d, lam = self.detection_probability, self.clutter_density
        log_pair_prior = math.log(p_d) - math.log(lam) - math.log1p(-p_d)
        risk_limit = config.corroboration_risk
        used: set = set()
        remaining = valid
        first = True
        while remaining:
            rows = np.array(remaining)
            found = joint.candidates(self.x, self.P[:3, :3], self.posts, z[rows], R_rows[rows],
                                     self._gate, used)
            options = dict(zip(remaining, found))
            if first:
                # Each detection's density under the prior: the evidence for the pose.
                for i, opts in options.items():
                    self.scan_densities[i] = p_d * sum(math.exp(k.log_likelihood)
                                                       for k in opts)
                first = False
            for i, opts in options.items():
                if not opts:
                    results[i] = UpdateResult(REJECTED, 'no post inside the gate')
            deferred = {}
            if corroborated is not None and risk_limit < 1.0:
                for i, opts in options.items():
                    if opts:
                        risk = self.clutter_risk(opts, log_pair_prior)
                        if risk > risk_limit and not corroborated(i):
                            deferred[i] = risk
                if deferred and all(i in deferred for i, opts in options.items() if opts):
                    # Nothing safe left to tighten the pose: these wait for a second sighting.
                    for i, risk in deferred.items():
                        results[i] = UpdateResult(
                            AMBIGUOUS_POST, f'{UNCONFIRMED}: clutter at {risk:.2g} until '
                            'another scan sees it too', options[i][0].post)
                    break
            groups = joint.clusters([[] if i in deferred else options.get(i, [])
                                     for i in range(m)])
            if not groups:
                break
            easy = [g[0] for g in groups if len(g) == 1 and len(options[g[0]]) == 1]
            if easy:
                for i in easy:
                    results[i] = self._update_single(z[i], R_rows[i], options[i][0].post,
                                                     log_pair_prior)
                    if results[i].status == ACCEPTED:
                        used.add(results[i].post)
            else:
                group = min(groups, key=lambda g: (len(g), sum(len(options[i]) for i in g)))
                for i, result in self._update_cluster(group, options, R_rows,
                                                      log_pair_prior).items():
                    results[i] = result
                    if result.status == ACCEPTED:
                        used.add(result.post)
            remaining = [i for i in remaining if results[i] is None]
        return results

    def _update_single(self, z, R, post: int, log_pair_prior: float) -> UpdateResult:
        """One detection, one post in its gate, no rival: the post or clutter, at the current
        state (the sequential EKF update when the post's odds are overwhelming)."""
        x0, x1, th = self.x[:3].tolist()
        px, py = self.posts[post].tolist()
        dx, dy = px - x0, py - x1
        if dx * dx + dy * dy <= MIN_POST_DISTANCE ** 2:
            return UpdateResult(INVALID, 'post is at the estimated position', post)
        expected_range, expected_bearing = range_bearing(dx, dy, th)
        y_range = float(z[0]) - expected_range
        y_bearing = wrap_angle(float(z[1]) - expected_bearing)
        d2, terms = innovation_terms(self.P[:3, :3].tolist(), R.tolist(), dx, dy, y_range,
                                     y_bearing)
        if not d2 <= self._gate:
            return UpdateResult(REJECTED, f'outside the gate: d2 {d2:.3g} > {self._gate:.3g}',
                                post)
        s00, s01, s11 = terms[6:9]
        log_pair = log_pair_prior - joint.LOG_TWO_PI - 0.5 * (
            d2 + math.log(s00 * s11 - s01 * s01))
        # P(post | detection) against clutter: 1 / (1 + exp(-log_pair)).
        weight = 1.0 / (1.0 + math.exp(-log_pair)) if log_pair > -700.0 else 0.0
        if weight >= joint.DOMINANT:
            result = self._apply(terms + (R,), post)
            if result.accepted:
                self.scan_informed = True
            return result
        if weight < joint.NEGLIGIBLE:
            return UpdateResult(REJECTED, f'more likely clutter (post {post} at {weight:.2g})',
                                post)
        x_prior, P_prior = self.x, self.P
        result = self._apply(terms + (R,), post, carry=False)
        if not result.accepted:
            return result
        shift, P_post = self.x - x_prior, self.P
        shift[2] = wrap_angle(shift[2])
        mean, P = joint.collapse((weight, 1.0 - weight), P_prior, ((shift, P_post), None))
        P = self.carry(P, mean)
        x = x_prior + mean
        x[2] = wrap_angle(x[2])
        if not positive_definite(P):
            self.x, self.P = x_prior, P_prior
            return UpdateResult(INVALID, 'update would make the covariance non-PD', post)
        self.x, self.P = x, P
        self.scan_informed = True
        if weight >= 0.5:
            return result
        return UpdateResult(REJECTED, f'more likely clutter (post {post} at {weight:.2f})', post)

    def _update_cluster(self, group: list, options: dict, R_rows, log_pair_prior: float) -> dict:
        """A cluster of detections that share posts: every joint event, weighted, applied as
        the moment-matched mixture of the events' updates (joint.py)."""
        events = joint.enumerate_events(group, options)
        if events is None:
            return {i: UpdateResult(AMBIGUOUS_POST, f'{len(group)} detections and '
                                    f'{sum(len(options[i]) for i in group)} posts: too many '
                                    'joint associations', options[i][0].post) for i in group}
        x_prior, P_prior = self.x, self.P
        terms = [joint.event_terms(e, options, x_prior, P_prior, R_rows, log_pair_prior)
                 for e in events]
        logs = [t[0] for t in terms]
        top = max(logs)
        raw = [math.exp(v - top) for v in logs]
        total = sum(raw)
        weights = [w / total for w in raw]
        best = int(np.argmax(weights))
        marginal: dict = {i: {} for i in group}
        for w, event in zip(weights, events):
            for i, n in event:
                post = -1 if n < 0 else options[i][n].post
                marginal[i][post] = marginal[i].get(post, 0.0) + w
        kept = [k for k, w in enumerate(weights) if w >= joint.NEGLIGIBLE]
        weights_kept = [weights[k] for k in kept]
        total = sum(weights_kept)
        weights_kept = [w / total for w in weights_kept]
        updates = [terms[k][2] for k in kept]
        if weights[best] >= joint.DOMINANT:
            mean, P = (np.zeros(self.dim), P_prior) if terms[best][2] is None \
                else terms[best][2][:2]
        else:
            mean, P = joint.collapse(weights_kept, P_prior, updates)
        P = self.carry(P, mean)
        x = x_prior + mean
        x[2] = wrap_angle(x[2])
        if not (math.isfinite(x.sum()) and positive_definite(P)):
            return {i: UpdateResult(INVALID, 'update would make the covariance non-PD')
                    for i in group}
        self.x, self.P = x, P
        if any(u is not None for u in updates):
            self.scan_informed = True
        out = {}
        for i in group:
            post, share = max(marginal[i].items(), key=lambda item: item[1])
            if post < 0:
                runner = max((v, p) for p, v in marginal[i].items() if p >= 0) \
                    if len(marginal[i]) > 1 else (0.0, -1)
                out[i] = UpdateResult(REJECTED, f'more likely clutter ({share:.2f})', runner[1])
                continue
            cand = next(k for k in options[i] if k.post == post)
            if share >= 0.5:
                out[i] = UpdateResult(ACCEPTED, '', post, cand.d2, np.array(cand.y))
            else:
                out[i] = UpdateResult(AMBIGUOUS_POST, f'post {post} at {share:.2f}, the rest on '
                                      'other posts or clutter', post)
        return out

    def update_scan_sequential(self, detections, covariances=None) -> list:
        """Sequential updates for the detections of one scan, each on the state left by the
        previous one (the seed's order). detections: (M, 2) of (range [m], bearing [rad]);
        covariances: optional (M, 2, 2) per-detection R. A post matched twice in one scan is
        AMBIGUOUS_POST the second time with 'mahalanobis' (a split cluster must not count twice);
        'l1' keeps the seed's behaviour (each detection on its own). Returns M results."""
        results = []
        used = set()
        unique_posts = self.config.association == 'mahalanobis'
        if isinstance(detections, np.ndarray) and detections.dtype.kind == 'f':
            detections = detections.tolist()   # Python floats: cheaper per element
        for i, z in enumerate(detections):
            R = None if covariances is None else covariances[i]
            association, terms = self._associate(z, R)
            if terms is None:
                results.append(UpdateResult(association.status, association.reason,
                                            association.post))
            elif unique_posts and association.post in used:
                results.append(UpdateResult(AMBIGUOUS_POST, f'post {association.post} already '
                                            'matched in this scan', association.post))
            else:
                result = self._apply(terms, association.post)
                if result.accepted:
                    used.add(association.post)
                results.append(result)
        return results
