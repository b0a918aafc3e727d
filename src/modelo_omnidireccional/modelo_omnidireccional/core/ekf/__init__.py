"""Landmark EKF on the planar pose of the robot in map, written like the textbook (and like
filterpy's ExtendedKalmanFilter: x, P, F, Q, H, R, S, K, y).

State x = (x [m], y [m], theta [rad]) of base_link in map (REP 105), theta in (-pi, pi].

Motion (one model for both controls): a body-frame increment delta = (dx [m], dy [m],
dtheta [rad]), expressed in base_link at the start of the step, is composed onto the pose,

    f(x, delta) = x + [dx cos(th) - dy sin(th),  dx sin(th) + dy cos(th),  dtheta]
    F = df/dx   = [[1, 0, -dx sin(th) - dy cos(th)],
                   [0, 1,  dx cos(th) - dy sin(th)],
                   [0, 0,  1]]

which is the seed's Euler model with delta = (vx, vy, w) * dt (velocity control) and also
the exact SE(2) composition x (+) delta when delta is the odometry pose increment.

Measurement of a post p (map) from the pose, in base_link:

    h(x) = (rho, atan2(dy, dx) - th),  (dx, dy) = p - (x, y),  rho = |(dx, dy)|
    H    = [[-dx/rho,   -dy/rho,    0],
            [ dy/rho^2, -dx/rho^2, -1]]

Odometry scale estimation (``estimate_odometry_scale``, default on): the state is augmented
with the odometry's systematic scale factors s = (s_x, s_y, s_theta) (ground truth /
odometry, body frame), x = (x, y, theta, s_x, s_y, s_theta), and the motion composes the
scaled increment, f(x, delta) = pose (+) (s_x dx, s_y dy, s_theta dtheta), s unchanged but
for a small random walk (scale_noise_density). A slip that is a fixed fraction of the
distance grows linearly with it, which a random-walk Q (sigma ~ sqrt(distance)) cannot
describe; with s in the state the error it leaves is the random part only, and the
filter's uncertainty about s makes P grow with the square of the distance driven without a
post, as the error does. F is then 6x6 (blocks below), H is padded with zeros for s, and
the node publishes the (x, y, theta) block.

    F_pose,s = [[c dx, -s dy, 0], [s dx, c dy, 0], [0, 0, dtheta]]  (c, s: cos, sin theta)

Seed baseline (``EkfConfig.seed()``): Q = diag(0.05^2, 0.05^2, (2 deg)^2) per odometry step,
R = diag(0.1^2, (5 deg)^2), association by min |d range| + |d bearing| (no gate),
sequential updates, Sigma0 = 0.01 I.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Mapping, NamedTuple, Optional

import numpy as np

from ..errors import ConfigError

TWO_PI = 2.0 * math.pi

MOTION_MODELS = ('pose_increment', 'velocity')
PROCESS_NOISE_MODELS = ('per_second', 'per_step')
ASSOCIATIONS = ('mahalanobis', 'l1')
MEASUREMENT_NOISE_SOURCES = ('config', 'detector')
SCAN_TIMINGS = ('stamp', 'arrival')

# Posts closer than this to the estimated position have an undefined bearing (H ~ 1/rho^2):
# they are never candidates. The robot cannot stand on a post, so no real match is lost.
MIN_POST_DISTANCE = 1e-6  # [m]

# Update outcomes (UpdateResult.status).
ACCEPTED = 'accepted'
REJECTED = 'rejected'      # outside the chi^2 gate
AMBIGUOUS = 'ambiguous'    # more than one post compatible, or post already used in this scan
INVALID = 'invalid'        # NaN / impossible input, or no map


# ---------------------------------------------------------------------------------------
# Small helpers (scalar, on the hot path: math is cheaper than numpy for single floats)
# ---------------------------------------------------------------------------------------

def _wrap(angle: float) -> float:
    """Scalar angle to (-pi, pi] (same convention as geometry.wrap_angle, faster)."""
    wrapped = math.atan2(math.sin(angle), math.cos(angle))
    return wrapped + TWO_PI if wrapped <= -math.pi else wrapped


def chi2_threshold_2dof(probability: float) -> float:
    """chi^2 quantile with 2 degrees of freedom: the CDF is 1 - exp(-d2/2), so
    ppf(p) = -2 ln(1 - p), in closed form (no scipy at run time)."""
    return -2.0 * math.log1p(-probability)


def motion_model(x, delta) -> np.ndarray:
    """f(x, delta): pose in map after a body-frame increment delta (see the module doc)."""
    th = x[2]
    c, s = math.cos(th), math.sin(th)
    return np.array([x[0] + delta[0] * c - delta[1] * s,
                     x[1] + delta[0] * s + delta[1] * c,
                     _wrap(th + delta[2])])


def motion_jacobian(x, delta) -> np.ndarray:
    """F = df/dx at (x, delta)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    return np.array([[1.0, 0.0, -delta[0] * s - delta[1] * c],
                     [0.0, 1.0, delta[0] * c - delta[1] * s],
                     [0.0, 0.0, 1.0]])


def scaled_motion_model(x, delta) -> np.ndarray:
    """f for the scale-augmented state x = (x, y, theta, s_x, s_y, s_theta): the pose composed
    with the scaled increment (s_x dx, s_y dy, s_theta dtheta); the scales are carried over."""
    scaled = (x[3] * delta[0], x[4] * delta[1], x[5] * delta[2])
    return np.concatenate((motion_model(x, scaled), x[3:6]))


def scaled_motion_jacobian(x, delta) -> np.ndarray:
    """F = df/dx (6x6) of scaled_motion_model at (x, delta)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    dx, dy, dth = delta[0], delta[1], delta[2]
    ex, ey = x[3] * dx, x[4] * dy          # the scaled body increment
    F = np.eye(6)
    F[0, 2], F[1, 2] = -ex * s - ey * c, ex * c - ey * s
    F[0, 3], F[0, 4] = c * dx, -s * dy
    F[1, 3], F[1, 4] = s * dx, c * dy
    F[2, 5] = dth
    return F


def velocity_increment(twist, dt: float) -> np.ndarray:
    """The seed's Euler control: delta = (vx, vy, w) * dt, twist in base_link [m/s, rad/s]."""
    return np.asarray(twist, dtype=float) * dt


def measurement_model(x, post) -> np.ndarray:
    """h(x) = (range [m], bearing [rad] in (-pi, pi]) of a post (map) seen from pose x."""
    dx, dy = post[0] - x[0], post[1] - x[1]
    return np.array([math.hypot(dx, dy), _wrap(math.atan2(dy, dx) - x[2])])


def measurement_jacobian(x, post) -> np.ndarray:
    """H = dh/dx at x for one post."""
    dx, dy = post[0] - x[0], post[1] - x[1]
    q = dx * dx + dy * dy
    rho = math.sqrt(q)
    return np.array([[-dx / rho, -dy / rho, 0.0],
                     [dy / q, -dx / q, -1.0]])


def body_to_map_noise(theta: float, body_variances) -> np.ndarray:
    """G diag(body_variances) G^T with G = blockdiag(R(theta), 1): a body-frame (base_link)
    covariance of the increment rotated into map, in closed form."""
    a, b, v_th = body_variances
    c, s = math.cos(theta), math.sin(theta)
    cs = c * s * (a - b)
    return np.array([[c * c * a + s * s * b, cs, 0.0],
                     [cs, s * s * a + c * c * b, 0.0],
                     [0.0, 0.0, v_th]])


# ---------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------

def _check_vector(name: str, value, length: int, positive: bool = False) -> tuple:
    try:
        values = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f'{name} must be a sequence of {length} numbers, got {value!r}') from None
    if len(values) != length:
        raise ConfigError(f'{name} must have {length} entries, got {len(values)}: {value!r}')
    for v in values:
        if not math.isfinite(v) or v < 0.0 or (positive and v == 0.0):
            kind = 'positive' if positive else 'non-negative'
            raise ConfigError(f'{name} entries must be finite and {kind}, got {value!r}')
    return values


def _check_scalar(name: str, value, low: float, high: float = math.inf,
                  low_open: bool = True, high_open: bool = True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f'{name} must be a number, got {value!r}') from None
    too_low = v <= low if low_open else v < low
    too_high = v >= high if high_open else v > high
    if not math.isfinite(v) or too_low or too_high:
        lo, hi = ('(' if low_open else '['), (')' if high_open else ']')
        raise ConfigError(f'{name} must be in {lo}{low}, {high}{hi}, got {value!r}')
    return v


def _check_choice(name: str, value, choices: tuple) -> None:
    if value not in choices:
        raise ConfigError(f'{name} must be one of {", ".join(map(repr, choices))}, got {value!r}')


@dataclass(frozen=True)
class EkfConfig:
    """Parameters of the filter and of its time handling (the Localizer reads the last group).

    Units: [m], [rad], [s]. The defaults are the improved filter; ``EkfConfig.seed()`` is
    the seed's baseline, kept exactly.
    """

    # --- motion and process noise ---------------------------------------------------------
    # 'pose_increment': delta = odometry pose increment between two messages (default: it is
    # what the odometry integrated, whatever the twist or the message rate); 'velocity': the
    # seed's delta = twist * dt.
    motion_model: str = 'pose_increment'
    # 'per_second' (default): body-frame Q = diag(q^2 dt + k^2 |delta|) rotated to map, so the
    # filter does not depend on the odometry rate; 'per_step': the seed's fixed Q per message.
    process_noise: str = 'per_second'
    # Seed's per-step standard deviations (x [m], y [m], theta [rad]), map frame.
    step_noise_std: tuple = (0.05, 0.05, math.radians(2.0))
    # Random slip density, body frame: sigma^2 grows by q^2 per second [m/sqrt(s), m/sqrt(s),
    # rad/sqrt(s)]. Measured on the scene 0.009, 0.005, 0.017; ~1.15x margin.
    noise_density: tuple = (0.010, 0.006, 0.020)
    # Per-distance term, body frame: sigma^2 grows by k^2 |delta_i| per axis [sqrt(m), sqrt(m),
    # sqrt(rad)]. The systematic scale errors (ground truth / odometry 0.98 x, 0.90 y, 1.10
    # yaw on the scene) are estimated as states (estimate_odometry_scale), so this only
    # covers what the scale model misses; 0.15x the values that covered unestimated scales
    # (0.03, 0.10, 0.10). Measured on 20 runs: NEES 2.49 with it, 2.71 without.
    noise_per_distance: tuple = (0.0045, 0.015, 0.015)

    # --- odometry scale estimation ------------------------------------------------------------
    # Augment the state with the odometry's scale factors (s_x, s_y, s_theta): see the module doc.
    estimate_odometry_scale: bool = True
    # Prior std of each scale factor around 1 [-]: the scene's 0.98 / 0.90 / 1.10 are 0.2-1 sigma.
    initial_scale_std: tuple = (0.1, 0.1, 0.1)
    # Random walk of the scales, sigma^2 grows by q^2 per second [1/sqrt(s)]: the simulator's
    # are constant, a real floor's are not quite; small so the estimate still averages slip.
    scale_noise_density: tuple = (0.001, 0.001, 0.001)

    # --- measurement ------------------------------------------------------------------------
    measurement_noise: str = 'config'         # 'config': R below; 'detector': one R per detection
    # The circle-fit detector's error on the simulator, measured against the truth (~5 mm,
    # ~2 mrad; the seed's 0.1 m / 5 deg are ~20x that and made the NIS ~0.015).
    range_std: float = 0.005                  # [m]
    bearing_std: float = 0.002                # [rad]

    # --- data association ---------------------------------------------------------------------
    association: str = 'mahalanobis'          # 'mahalanobis' (chi^2-gated NN) or 'l1' (seed)
    gate_probability: float = 0.99            # gate = chi2.ppf(p, 2) = -2 ln(1 - p)
    # A detection is ambiguous unless every other post's squared Mahalanobis distance exceeds
    # the nearest one's by this margin. 2 ln 100 = 9.21: the runner-up is >= 100 times less
    # likely (equal S); any margin >= the gate also makes "two posts in the gate" ambiguous.
    ambiguity_margin: float = 2.0 * math.log(100.0)

    # --- initial uncertainty ------------------------------------------------------------------
    initial_covariance_diagonal: tuple = (0.01, 0.01, 0.01)   # Sigma0 [m^2, m^2, rad^2] seed

    # --- time handling (Localizer) ------------------------------------------------------------
    # 'stamp': landmarks applied at their scan stamp (rewinding over newer odometry);
    # 'arrival': the seed's behaviour, applied on arrival to the latest state.
    scan_timing: str = 'stamp'
    buffer_duration: float = 1.0              # [s] of odometry/scans kept for late scans

    # --- re-acquisition (Localizer) -----------------------------------------------------------
    # A filter whose pose jumped away from the truth (a kidnapping, a slip nothing predicted)
    # gates out every post from then on and never recovers. After this many consecutive scans
    # with >= 2 detections outside the gate and more rejected than accepted, each such scan adds
    # reacquire_std^2 to the pose covariance, so the gate widens until the posts are matched
    # again. 0 disables it (the seed).
    reacquire_after_scans: int = 3
    reacquire_std: tuple = (0.1, 0.1, 0.05)   # [m, m, rad] added per lost scan

    def __post_init__(self):
        _check_choice('motion_model', self.motion_model, MOTION_MODELS)
        _check_choice('process_noise', self.process_noise, PROCESS_NOISE_MODELS)
        _check_choice('measurement_noise', self.measurement_noise, MEASUREMENT_NOISE_SOURCES)
        _check_choice('association', self.association, ASSOCIATIONS)
        _check_choice('scan_timing', self.scan_timing, SCAN_TIMINGS)
        # Normalise sequences to tuples of floats so the frozen config stays hashable.
        if not isinstance(self.estimate_odometry_scale, (bool, np.bool_)):
            raise ConfigError('estimate_odometry_scale must be true or false, got '
                              f'{self.estimate_odometry_scale!r}')
        object.__setattr__(self, 'estimate_odometry_scale', bool(self.estimate_odometry_scale))
        object.__setattr__(self, 'initial_scale_std',
                           _check_vector('initial_scale_std', self.initial_scale_std, 3,
                                         positive=True))
        for name in ('step_noise_std', 'noise_density', 'noise_per_distance',
                     'scale_noise_density'):
            object.__setattr__(self, name, _check_vector(name, getattr(self, name), 3))
        object.__setattr__(self, 'initial_covariance_diagonal',
                           _check_vector('initial_covariance_diagonal',
                                         self.initial_covariance_diagonal, 3, positive=True))
        object.__setattr__(self, 'range_std', _check_scalar('range_std', self.range_std, 0.0))
        object.__setattr__(self, 'bearing_std',
                           _check_scalar('bearing_std', self.bearing_std, 0.0, math.pi,
                                                          high_open=False))
        object.__setattr__(self, 'gate_probability',
                           _check_scalar('gate_probability', self.gate_probability, 0.0, 1.0))
        object.__setattr__(self, 'ambiguity_margin',
                           _check_scalar('ambiguity_margin', self.ambiguity_margin, 0.0,
                                         low_open=False))
        object.__setattr__(self, 'buffer_duration',
                           _check_scalar('buffer_duration', self.buffer_duration, 0.0))
        if (isinstance(self.reacquire_after_scans, (bool, np.bool_))
                or not isinstance(self.reacquire_after_scans, (int, np.integer))
                or self.reacquire_after_scans < 0):
            raise ConfigError('reacquire_after_scans must be a whole number >= 0, got '
                              f'{self.reacquire_after_scans!r}')
        object.__setattr__(self, 'reacquire_after_scans', int(self.reacquire_after_scans))
        object.__setattr__(self, 'reacquire_std',
                           _check_vector('reacquire_std', self.reacquire_std, 3))

    @classmethod
    def seed(cls, **overrides) -> 'EkfConfig':
        """The seed's filter, exactly: velocity x dt, per-step Q, L1 association, update on
        arrival, R = diag(0.1^2, (5 deg)^2), Sigma0 = 0.01 I, three states. Every field is
        set here, so changing a default never changes the seed. (noise_density,
        noise_per_distance, gate and scale parameters are unused by it; set to the values
        the seed's baseline was first run with.)"""
        values = dict(motion_model='velocity', process_noise='per_step',
                      step_noise_std=(0.05, 0.05, math.radians(2.0)),
                      noise_density=(0.010, 0.006, 0.020),
                      noise_per_distance=(0.03, 0.10, 0.10),
                      estimate_odometry_scale=False,
                      initial_scale_std=(0.1, 0.1, 0.1),
                      scale_noise_density=(0.001, 0.001, 0.001),
                      measurement_noise='config', range_std=0.1, bearing_std=math.radians(5.0),
                      association='l1', gate_probability=0.99,
                      ambiguity_margin=2.0 * math.log(100.0),
                      initial_covariance_diagonal=(0.01, 0.01, 0.01),
                      scan_timing='arrival', buffer_duration=1.0,
                      reacquire_after_scans=0, reacquire_std=(0.1, 0.1, 0.05))
        values.update(overrides)
        return cls(**values)

    @classmethod
    def from_mapping(cls, values: Mapping) -> 'EkfConfig':
        """Build from a dict (YAML / ROS parameters); unknown keys are a ConfigError."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f'unknown EKF parameter(s) {", ".join(unknown)}; '
                              f'known: {", ".join(sorted(known))}')
        return cls(**dict(values))

    @property
    def state_dimension(self) -> int:
        """3 (x, y, theta), or 6 with the odometry scales."""
        return 6 if self.estimate_odometry_scale else 3

    @property
    def initial_covariance(self) -> np.ndarray:
        """Sigma0 (state_dimension square): the pose diagonal, then the scales' prior."""
        diagonal = list(self.initial_covariance_diagonal)
        if self.estimate_odometry_scale:
            diagonal += [v * v for v in self.initial_scale_std]
        return np.diag(diagonal)

    @property
    def gate_threshold(self) -> float:
        """Squared-Mahalanobis gate (2 DoF) for gate_probability."""
        return chi2_threshold_2dof(self.gate_probability)

    @property
    def measurement_covariance(self) -> np.ndarray:
        """The configured R (2x2) [m^2, rad^2]."""
        return np.diag([self.range_std ** 2, self.bearing_std ** 2])

    @property
    def step_covariance(self) -> np.ndarray:
        """The seed's per-step Q (3x3)."""
        return np.diag(np.square(self.step_noise_std))

    def process_covariance(self, theta: float, delta, dt: float,
                           count_as_step: bool = True) -> np.ndarray:
        """Q (map frame) for one prediction with body increment delta over dt [s] from heading
        theta [rad]. 'per_step' adds the seed's Q once per odometry step (count_as_step)."""
        if self.process_noise == 'per_step':
            return self.step_covariance if count_as_step else np.zeros((3, 3))
        qx, qy, qt = self.noise_density
        kx, ky, kt = self.noise_per_distance
        body = (qx * qx * dt + kx * kx * abs(delta[0]),
                qy * qy * dt + ky * ky * abs(delta[1]),
                qt * qt * dt + kt * kt * abs(delta[2]))
        return body_to_map_noise(theta, body)

    def scale_process_variances(self, dt: float) -> tuple:
        """Variance added to each scale factor over dt [s] (its random walk)."""
        return tuple(q * q * dt for q in self.scale_noise_density)


# ---------------------------------------------------------------------------------------
# Results (NamedTuples: immutable and cheap to build on the hot path)
# ---------------------------------------------------------------------------------------

class PredictResult(NamedTuple):
    accepted: bool
    reason: str = ''


class Association(NamedTuple):
    """Which post a detection was matched to; post = -1 when none."""
    status: str                             # ACCEPTED / REJECTED / AMBIGUOUS / INVALID
    post: int = -1
    mahalanobis2: Optional[float] = None    # squared Mahalanobis distance of the match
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


# ---------------------------------------------------------------------------------------
# The filter
# ---------------------------------------------------------------------------------------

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


def _innovation_terms(P, R, dx: float, dy: float, y_range: float, y_bearing: float):
    """(d2, terms) of a detection against one post, d = post - position [m], P and R as
    nested lists. Scalar arithmetic with the closed-form 2x2 inverse: for three states this
    is several times cheaper than numpy calls or np.linalg.inv on tiny matrices."""
    (p00, p01, p02), (_, p11, p12), (_, _, p22) = P
    (r00, r01), (_, r11) = R
    q = dx * dx + dy * dy
    rho = math.sqrt(q)
    a, b, c, e = -dx / rho, -dy / rho, dy / q, -dx / q    # H = [[a, b, 0], [c, e, -1]]
    w0, w1, w2 = c * p00 + e * p01 - p02, c * p01 + e * p11 - p12, c * p02 + e * p12 - p22
    s00 = a * (a * p00 + b * p01) + b * (a * p01 + b * p11) + r00   # S = H P H^T + R
    s01 = a * w0 + b * w1 + r01
    s11 = c * w0 + e * w1 - w2 + r11
    d2 = (s11 * y_range * y_range - 2.0 * s01 * y_range * y_bearing
          + s00 * y_bearing * y_bearing) / (s00 * s11 - s01 * s01)
    return d2, (y_range, y_bearing, a, b, c, e, s00, s01, s11)


def _positive_definite(P) -> bool:
    """P (symmetric) is positive definite, and finite: Sylvester's criterion on a 3x3, pivots
    of an elimination on a 6x6, numpy's Cholesky on other sizes."""
    if P.shape[0] == 3:
        (a, b, c), (_, d, e), (_, _, f) = P.tolist()
        minor2 = a * d - b * b
        det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
        return a > 0.0 and minor2 > 0.0 and det > 0.0 and math.isfinite(det)
    if P.shape[0] == 6:
        return _positive_definite_6(P.tolist())
    return _positive_definite_cholesky(P)


def _positive_definite_cholesky(P) -> bool:
    """The general test (and the reference test_ekf checks the others against)."""
    # numpy's Cholesky does not refuse every NaN/inf entry: check them first.
    if not np.isfinite(P).all():
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


def _positive_definite_6(rows) -> bool:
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
        self._margin = config.ambiguity_margin
        self._l1 = config.association == 'l1'
        # The map as two contiguous columns, for the association (rebuilt when posts change).
        self._columns_of = None
        self._post_x = self._post_y = None
        self.posts: Optional[np.ndarray] = None
        if posts is not None:
            self.set_posts(posts)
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
        x[2] = _wrap(x[2])
        self.set_state(x, P)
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

    def set_state(self, x, P) -> None:
        """Overwrite the mean and covariance (used to rewind; no validation on purpose)."""
        self.x = np.array(x, dtype=float)
        self.P = np.array(P, dtype=float)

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

    @property
    def scales(self) -> np.ndarray:
        """Estimated odometry scales (s_x, s_y, s_theta) [-] (ground truth / odometry); ones
        when they are not estimated."""
        return self.x[3:6].copy() if self.dim == 6 else np.ones(3)

    @property
    def scale_covariance(self) -> np.ndarray:
        """3x3 covariance of the scales; zeros when they are not estimated."""
        return self.P[3:6, 3:6].copy() if self.dim == 6 else np.zeros((3, 3))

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
        c, s = math.cos(th), math.sin(th)
        config = self.config
        if config.process_noise == 'per_step':
            Q_pose = self._step_covariance if count_as_step else np.zeros((3, 3))
        else:
            (qx, qy, qt), (kx, ky, kt) = config.noise_density, config.noise_per_distance
            a = qx * qx * dt + kx * kx * abs(d0)
            b = qy * qy * dt + ky * ky * abs(d1)
            v_th = qt * qt * dt + kt * kt * abs(d2)
            cs = c * s * (a - b)   # body_to_map_noise, inlined
            Q_pose = ((c * c * a + s * s * b, cs, 0.0), (cs, s * s * a + c * c * b, 0.0),
                      (0.0, 0.0, v_th))
        if self.dim == 3:
            F = np.array(((1.0, 0.0, -d0 * s - d1 * c), (0.0, 1.0, d0 * c - d1 * s),
                          (0.0, 0.0, 1.0)))
            Q = np.array(Q_pose, dtype=float)
            x_new = np.array((x0 + d0 * c - d1 * s, x1 + d0 * s + d1 * c, _wrap(th + d2)))
        else:
            sx, sy, st = self.x[3:6].tolist()
            ex, ey, et = sx * d0, sy * d1, st * d2     # the scaled body increment
            # Identity plus seven entries, set one by one (cheaper than a 36-entry np.array).
            F = self._I.copy()
            F[0, 2], F[1, 2] = -ex * s - ey * c, ex * c - ey * s
            F[0, 3], F[0, 4] = c * d0, -s * d1
            F[1, 3], F[1, 4] = s * d0, c * d1
            F[2, 5] = d2
            Q = np.zeros((6, 6))
            Q[:3, :3] = Q_pose
            sqx, sqy, sqt = self._scale_noise_density2
            Q[3, 3], Q[4, 4], Q[5, 5] = sqx * dt, sqy * dt, sqt * dt
            x_new = np.array((x0 + ex * c - ey * s, x1 + ex * s + ey * c, _wrap(th + et),
                              sx, sy, st))
        # ndarray.dot: the same BLAS product as @, with half its call overhead on these sizes.
        P = F.dot(self.P).dot(F.T) + Q
        P = 0.5 * (P + P.T)
        if not _positive_definite(P):
            return PredictResult(False, 'covariance would overflow')
        self.F, self.Q = F, Q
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
        AMBIGUOUS if another post has d2 < d2_best + ambiguity_margin (with the default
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
        z_range, z_bearing = float(z[0]), float(z[1])
        posts = self.posts
        if posts is not self._columns_of:
            self._post_x, self._post_y = posts[:, 0].copy(), posts[:, 1].copy()
            self._columns_of = posts
        x0, x1, th = self.x[:3].tolist()
        # Innovations to every post at once: the cheap part, vectorised over the map.
        dx = self._post_x - x0
        dy = self._post_y - x1
        q = dx * dx + dy * dy
        y_range = z_range - np.sqrt(q)
        # H is zero on the scales, so S and d2 depend on the pose block of P only.
        P, min_q = self.P[:3, :3].tolist(), MIN_POST_DISTANCE ** 2
        R_list = self._R_list if R is self._R_config else R.tolist()
        # (a + pi) mod 2 pi - pi is in [-pi, pi); the matched post's is re-wrapped to (-pi, pi].
        bearing_offset = z_bearing + th + math.pi

        if self._l1:
            y_bearing = np.mod(bearing_offset - np.arctan2(dy, dx), TWO_PI) - math.pi
            score = np.abs(y_range) + np.abs(y_bearing)
            score[q <= min_q] = np.inf
            best = int(np.argmin(score))
            if not math.isfinite(float(score[best])):
                return Association(INVALID, reason='every post is at the estimated position'), None
            d2, terms = _innovation_terms(P, R_list, float(dx[best]), float(dy[best]),
                                          float(y_range[best]), float(y_bearing[best]))
            return Association(ACCEPTED, best, d2), terms + (R,)

        # Prefilter with bounds that never drop a post that could be the match or an
        # ambiguous runner-up: for PD S, d2 >= y_r^2 / S_rr and d2 >= y_b^2 / S_bb, where
        # S_rr <= tr(P_xy) + R_rr (the range row of H is a unit vector on x, y) and
        # S_bb <= tr(P) (1 + 1/q) + R_bb (the bearing row has squared norm 1 + 1/q).
        # The range bound is vectorised; the bearing bound and d2 are evaluated in scalars
        # on its few survivors (usually one or two posts of the map).
        limit = self._gate + self._margin
        trace_xy = P[0][0] + P[1][1]
        trace = trace_xy + P[2][2]
        candidates = (y_range * y_range <= (trace_xy + R_list[0][0]) * limit).nonzero()[0]
        best, best_d2, best_terms = -1, math.inf, None
        runner_up, runner_up_d2 = -1, math.inf
        if len(candidates):
            bearing_limit = (trace + R_list[1][1]) * limit
            trace_limit = trace * limit
            candidate_dx, candidate_dy = dx[candidates], dy[candidates]
            # np.arctan2, as on the whole map before (math.atan2 may differ in the last bit).
            angles = np.arctan2(candidate_dy, candidate_dx).tolist()
            for i, post_dx, post_dy, post_q, angle, post_y_range in zip(
                    candidates.tolist(), candidate_dx.tolist(), candidate_dy.tolist(),
                    q[candidates].tolist(), angles, y_range[candidates].tolist()):
                post_y_bearing = (bearing_offset - angle) % TWO_PI - math.pi
                if not (post_y_bearing * post_y_bearing * post_q
                        <= post_q * bearing_limit + trace_limit and post_q > min_q):
                    continue
                d2, terms = _innovation_terms(P, R_list, post_dx, post_dy, post_y_range,
                                              post_y_bearing)
                if d2 < best_d2:
                    runner_up, runner_up_d2 = best, best_d2
                    best, best_d2, best_terms = i, d2, terms
                elif d2 < runner_up_d2:
                    runner_up, runner_up_d2 = i, d2
        if best < 0:
            return Association(REJECTED, reason='no post near the detection'), None
        if not best_d2 <= self._gate:
            return Association(REJECTED, best, best_d2,
                               f'outside the gate: d2 {best_d2:.3g} > {self._gate:.3g}'), None
        if runner_up_d2 < best_d2 + self._margin:
            return Association(AMBIGUOUS, best, best_d2,
                               f'posts {best} and {runner_up} both compatible '
                               f'(d2 {best_d2:.3g} and {runner_up_d2:.3g})'), None
        return Association(ACCEPTED, best, best_d2), best_terms + (R,)

    # --- update -----------------------------------------------------------------------------------

    def _apply(self, terms, post: int) -> UpdateResult:
        """The Kalman update for one detection; terms are _innovation_terms' (innovation,
        H = [[a, b, 0], [c, e, -1]] on the pose (zero on the scales), S = H P H^T + R) and R.
        The 2x2 algebra is scalar; the n x n products stay numpy matmuls (as few calls as
        possible: on these sizes each call's overhead is the cost)."""
        y_range, y_bearing, a, b, c, e, s00, s01, s11, R = terms
        det = s00 * s11 - s01 * s01
        if not (det > 0.0 and math.isfinite(det)):
            return UpdateResult(INVALID, 'innovation covariance is singular', post)
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det                  # closed-form S^-1
        y = np.array((y_range, _wrap(y_bearing)))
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
        x[2] = _wrap(x[2])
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
        if not _positive_definite(P):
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
        # h(x) and the innovation in scalars (measurement_model's arithmetic); the bearing
        # innovation is wrapped in _apply.
        y_range = float(z[0]) - math.hypot(dx, dy)
        y_bearing = float(z[1]) - _wrap(math.atan2(dy, dx) - th)
        terms = _innovation_terms(self.P[:3, :3].tolist(), R.tolist(), dx, dy, y_range,
                                  y_bearing)[1]
        return self._apply(terms + (R,), index)

    def update_landmark(self, z, R=None) -> UpdateResult:
        """Associate a detection to the map, then update with it (if accepted)."""
        association, terms = self._associate(z, R)
        if terms is None:
            return UpdateResult(association.status, association.reason, association.post)
        return self._apply(terms, association.post)

    def update_scan(self, detections, covariances=None) -> list:
        """Sequential updates for the detections of one scan, each on the state left by the
        previous one (the seed's order). detections: (M, 2) of (range [m], bearing [rad]);
        covariances: optional (M, 2, 2) per-detection R. A post matched twice in one scan is
        AMBIGUOUS the second time with 'mahalanobis' (a split cluster must not count twice);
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
                results.append(UpdateResult(AMBIGUOUS, f'post {association.post} already matched '
                                            'in this scan', association.post))
            else:
                result = self._apply(terms, association.post)
                if result.accepted:
                    used.add(association.post)
                results.append(result)
        return results
