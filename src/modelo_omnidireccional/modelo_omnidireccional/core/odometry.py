"""Wheel odometry of the Mecanum platform from absolute int32 encoder ticks.

Chain per reading (wheel order FL, FR, RL, RR, as in MultiEncoderTicks.ticks):

    absolute ticks --increments modulo 2^32 (int32 wrap-safe)--> tick increments
        --x 2 pi / ticks_per_revolution--> wheel angle increments dphi [rad]
        --T+ (forward kinematics)--> body displacement (dx [m], dy [m], dtheta [rad]) in base_link
        --the exact step (or the seed's Euler step)--> pose (x [m], y [m], theta [rad]) in odom

Frames follow REP 103/105: the pose is base_link in odom, the twist is in base_link.

Integration. The Euler step (`integration: euler`) is the seed's: rotate the body
displacement by the heading at the START of the step and add. The exact step treats it as a
constant body twist over the step and applies the exponential map of se(2) (an arc of a
circle), which is what the platform does when its wheel speeds are constant during the
step. The exact step is the default: it reproduces a constant-twist arc to rounding error
for any step length, whereas Euler's error grows linearly with the step (a 1 s gap in the
encoder stream, which the recording shows, is one long step). Both cost the same.

Covariance (pose 3x3 in odom, twist 3x3 in base_link), propagated with the Jacobians of
the step, P' = F P F^T + G Q G^T, from two sources:

* Slip: a body-frame variance per metre ROLLED by the wheels, s = r/4 * sum |dphi_i|.
  That is the distance travelled for any pure translation (forward, sideways or
  diagonal), and lever * |dtheta| for a pure rotation, so turning on the spot also grows
  the uncertainty. Q_slip = diag(std_x^2, std_y^2, std_yaw^2) * s.
* Encoder quantisation: each absolute reading is the true wheel angle floored to a tick,
  an error e_k uniform over one tick (variance rad_per_tick^2 / 12, independent between
  readings and wheels). The error of an absolute counter does NOT accumulate: reading k's
  error enters increment k with + and increment k+1 with -, so the two cancel except
  through the change of heading between the two steps. Modelled exactly to first order:
  the pose keeps the pending sensitivity N = d pose / d e_k of the latest reading; when
  the next step is integrated, e_k's final effect F N - G B (B = T+ in rad) is settled
  into P, and N becomes G B. The reported pose covariance is P + N Sigma_q N^T. Standing
  still, it therefore stays constant instead of growing like a random walk; the heading
  part is constant forever (heading is linear in the counts).

The twist of an update is body displacement / dt, with covariance
(B (2 Sigma_q) B^T + Q_slip) / dt^2: one increment holds the quantisation of two readings.

Readings that cannot be trusted are rejected with a reason and never move the pose:
wrong tick count, non-integer / non-finite / out-of-int32 ticks, a non-finite stamp,
dt < min_dt (the reference is kept, so the motion is integrated by the next reading), and
increments implying a wheel speed above `max_plausible_wheel_speed` (an encoder glitch, a
counter reset). After such a jump the rejected reading is remembered and the next reading
decides between two explanations, taking the plausible one that implies the slower wheels:
a one-reading spike (the next reading continues from the OLD reference over both
intervals, so nothing is lost) or a real jump of the counters, e.g. a simulator restart
(it continues from the rejected reading: odometry re-bases there, the motion during that
one interval is lost, and the result says `rebased`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import validation as check
from .errors import ConfigError
from .geometry import arc_terms, wrap_angle
from .kinematics import WHEEL_NAMES, MecanumGeometry

__all__ = [
    'INTEGRATIONS', 'MOTOR_SPEED_LIMIT', 'OdometryConfig', 'OdometryUpdate', 'WheelOdometry',
]

INTEGRATIONS = ('exact', 'euler')
MOTOR_SPEED_LIMIT = 10.4   # [rad/s] where the scene's wheel motors saturate (platform notes)

_INT32_MIN = -2 ** 31
_INT32_MAX = 2 ** 31 - 1
_INT32_SPAN = 2 ** 32
# Below this |dtheta| [rad] the derivatives of sin(a)/a and (1-cos a)/a use their Taylor
# series: the closed forms lose digits to cancellation there, the series' next terms are
# below 1e-18.
_SERIES_BELOW = 1e-3


# --------------------------------------------------------------------------- pure functions

def _arc_coefficient_derivatives(a: float) -> tuple[float, float]:
    """d/da of sin(a)/a and of (1 - cos a)/a."""
    if abs(a) < _SERIES_BELOW:
        a2 = a * a
        return -a / 3.0 + a * a2 / 30.0, 0.5 - a2 / 8.0 + a2 * a2 / 144.0
    s, c = math.sin(a), math.cos(a)
    return (a * c - s) / (a * a), (a * s - 2.0 * math.sin(0.5 * a) ** 2) / (a * a)


def _step_terms(exact: bool, dx: float, dy: float, da: float, c: float, s: float) -> tuple:
    """Scalars of one step from heading (c, s) = (cos, sin) theta by the body displacement
    (dx, dy, da): the translation (tx, ty) in the start frame and the entries g00, g01, g10,
    g11, g02, g12 of G = d pose' / d body_delta (its last row is (0, 0, 1))."""
    if exact:
        p, q = arc_terms(da)
        dp, dq = _arc_coefficient_derivatives(da)
        # R(theta) V(a) and R(theta) V'(a) (dx, dy), V = [[p, -q], [q, p]].
        ux, uy = dp * dx - dq * dy, dq * dx + dp * dy
        return (p * dx - q * dy, q * dx + p * dy,
                c * p - s * q, -c * q - s * p, s * p + c * q, -s * q + c * p,
                c * ux - s * uy, s * ux + c * uy)
    return dx, dy, c, -s, s, c, 0.0, 0.0                   # Euler: translation = (dx, dy)


# --------------------------------------------------------------------------- configuration

def _positive_finite(name: str, value) -> float:
    return check.number(name, value, minimum=0.0, strict=True)


def _triple(name: str, value, allow_zero: bool) -> tuple[float, float, float]:
    """Three finite numbers (x, y, yaw), positive (or non-negative with allow_zero)."""
    return check.vector(name, value, 3, minimum=0.0, strict=not allow_zero)


@dataclass(frozen=True)
class OdometryConfig:
    """Parameters of WheelOdometry; defaults are the course platform's and scene's."""

    geometry: MecanumGeometry = field(default_factory=MecanumGeometry)
    # 'exact' (se(2) exponential, default: exact for constant wheel speeds at any dt) or
    # 'euler' (the seed's step).
    integration: str = 'exact'
    # [rad/s] an increment implying a faster wheel is a glitch, not motion: 3x the
    # 10.4 rad/s where the motors saturate, so real motion never trips it.
    max_plausible_wheel_speed: float = 31.2
    # [s] readings closer than this to the reference are skipped (not lost: the counters
    # are absolute, the next reading integrates from the same reference). Stops one tick
    # over a near-zero dt from becoming an absurd twist.
    min_dt: float = 1e-4
    # Slip noise, standard deviation per square root of metre rolled by the wheels:
    # x [m/sqrt(m)], y [m/sqrt(m)], yaw [rad/sqrt(m)], in base_link. From the scene's
    # recorded residuals 0.009 m/sqrt(s), 0.005 m/sqrt(s), 0.017 rad/sqrt(s) at its mean
    # speed 10.6 m / 71 s = 0.15 m/s: std_per_sqrt_m = std_per_sqrt_s / sqrt(0.15 m/s).
    slip_std_per_sqrt_m: tuple[float, float, float] = (0.023, 0.013, 0.044)
    # Optional calibration multiplying the body displacement (x, y, yaw), default none.
    # The scene's recording measured ground truth / odometry = (0.98, 0.90, 1.10).
    body_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self):
        if not isinstance(self.geometry, MecanumGeometry):
            raise ConfigError(f'geometry must be a MecanumGeometry, got {self.geometry!r}')
        if self.integration not in INTEGRATIONS:
            raise ConfigError(
                f'integration must be one of {INTEGRATIONS}, got {self.integration!r}')
        _positive_finite('max_plausible_wheel_speed', self.max_plausible_wheel_speed)
        _positive_finite('min_dt', self.min_dt)
        # Normalise sequences (e.g. lists from a YAML file) to tuples of floats.
        object.__setattr__(self, 'slip_std_per_sqrt_m',
                           _triple('slip_std_per_sqrt_m', self.slip_std_per_sqrt_m, True))
        object.__setattr__(self, 'body_scale', _triple('body_scale', self.body_scale, False))

    @property
    def slip_variance_per_m(self) -> np.ndarray:
        """diag of Q_slip per metre rolled: [m^2/m, m^2/m, rad^2/m]."""
        return np.square(np.array(self.slip_std_per_sqrt_m))

    @property
    def quantisation_variance(self) -> float:
        """Variance of one absolute wheel-angle reading from flooring to a tick [rad^2]."""
        return self.geometry.radians_per_tick ** 2 / 12.0


# --------------------------------------------------------------------------- the estimator

def _dot4(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


@dataclass(frozen=True)
class OdometryUpdate:
    """What one encoder reading did. Arrays are copies; nothing here is NaN.

    When rejected, nothing was integrated: body_delta is zero and pose, covariance,
    twist and twist_covariance are the unchanged state; wheel_angle_deltas hold the
    offending increments for an implausible jump (zeros otherwise)."""

    accepted: bool
    reason: str                    # '' when accepted; a short human-readable cause otherwise
    initialised: bool              # this reading only became the reference (no motion)
    rebased: bool                  # reference moved to the last rejected reading (a real jump)
    stamp: float                   # [s] stamp of the reading (0.0 if it was not a number)
    dt: float                      # [s] interval integrated (0.0 if none)
    wheel_angle_deltas: np.ndarray  # (4,) [rad] FL, FR, RL, RR
    body_delta: np.ndarray         # (3,) (dx [m], dy [m], dtheta [rad]) in base_link
    twist: np.ndarray              # (3,) (vx [m/s], vy [m/s], wz [rad/s]) in base_link
    twist_covariance: np.ndarray   # (3, 3) in base_link
    pose: np.ndarray               # (3,) (x [m], y [m], theta [rad]) of base_link in odom
    covariance: np.ndarray         # (3, 3) of pose, in odom
    slip_residual: float           # [rad] FL + FR - RL - RR of the increments (0 if none)


def _as_counts(ticks) -> tuple[tuple | None, str]:
    """Validated counts as a tuple of 4 Python ints, or None and why not."""
    if isinstance(ticks, np.ndarray) and ticks.shape == (4,) and ticks.dtype.kind in 'iu':
        # The usual message: integers already; only the int32 range is left to check.
        values = tuple(ticks.tolist())
        if all(_INT32_MIN <= v <= _INT32_MAX for v in values):
            return values, ''
        return None, 'ticks outside the int32 range of the encoder counters'
    try:
        values = np.asarray(ticks)
    except Exception:   # ragged or exotic input: whatever numpy refuses is not a reading
        return None, 'ticks are not an array of numbers'
    if values.shape != (len(WHEEL_NAMES),):
        count = values.size if values.ndim <= 1 else f'shape {values.shape}'
        return None, f'expected {len(WHEEL_NAMES)} ticks (FL, FR, RL, RR), got {count}'
    kind = values.dtype.kind
    if kind == 'f':
        if not np.all(np.isfinite(values)):
            return None, 'ticks are not finite'
        if not np.all(values == np.round(values)):
            return None, 'ticks are not whole numbers'
    elif kind == 'O':
        # Python ints too large for int64 end up here; the range check below refuses them.
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            return None, 'ticks must be integers'
    elif kind not in 'iu':
        return None, f'ticks must be integers, got dtype {values.dtype}'
    if np.any(values > _INT32_MAX) or np.any(values < _INT32_MIN):
        return None, 'ticks outside the int32 range of the encoder counters'
    return tuple(int(v) for v in values.tolist()), ''


def _tick_deltas(prev: tuple, curr: tuple) -> list:
    """curr - prev modulo 2**32, in [-2**31, 2**31), for two 4-tuples of Python ints: the
    right increment of wrapping int32 counters whenever the true one is below 2**31."""
    return [(c - p - _INT32_MIN) % _INT32_SPAN + _INT32_MIN for p, c in zip(prev, curr)]


def _as_stamp(stamp) -> float | None:
    if isinstance(stamp, bool):
        return None
    try:
        value = float(stamp)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


class WheelOdometry:
    """Dead reckoning of base_link in odom from absolute encoder ticks, with covariance.

    Feed every MultiEncoderTicks message to update(ticks, stamp) with the HEADER stamp [s]
    (arrival times jitter by up to 1 s in the scene). The first valid reading only sets
    the reference; later ones integrate the motion since the reference."""

    def __init__(self, config: OdometryConfig | None = None, initial_pose=(0.0, 0.0, 0.0),
                 initial_covariance=None):
        self._config = config if config is not None else OdometryConfig()
        if not isinstance(self._config, OdometryConfig):
            raise ConfigError(f'config must be an OdometryConfig, got {config!r}')
        geometry = self._config.geometry
        self._rad_per_tick = geometry.radians_per_tick
        # B: wheel angle increments [rad] -> body displacement, calibration included.
        self._wheel_to_body = np.diag(self._config.body_scale) @ geometry.forward_matrix
        self._quantisation_var = self._config.quantisation_variance
        self._slip_var_per_m = self._config.slip_variance_per_m
        # Scalar copies for the per-reading hot path (update/_integrate): on 3- and 4-vectors
        # numpy's per-call overhead costs more than the arithmetic.
        self._B_rows = self._wheel_to_body.tolist()
        self._slip_var_list = self._slip_var_per_m.tolist()
        self._quarter_radius = geometry.wheel_radius / 4.0
        self._twist_quantisation = 2.0 * self._quantisation_var * (
            self._wheel_to_body @ self._wheel_to_body.T)
        self._exact = self._config.integration == 'exact'
        self._ref_counts: np.ndarray | None = None
        self._ref_stamp = 0.0
        self._suspect_counts: np.ndarray | None = None
        self._suspect_stamp = 0.0
        self._twist = np.zeros(3)
        self._twist_covariance = np.zeros((3, 3))
        self.reset(initial_pose, initial_covariance)

    # ---------------------------------------------------------------- state accessors
    @property
    def config(self) -> OdometryConfig:
        return self._config

    @property
    def initialised(self) -> bool:
        """True once a valid reading has set the encoder reference."""
        return self._ref_counts is not None

    @property
    def stamp(self) -> float:
        """[s] stamp of the reference reading (the last integrated one); 0.0 before any."""
        return self._ref_stamp

    @property
    def pose(self) -> np.ndarray:
        """(x [m], y [m], theta [rad]) of base_link in odom, theta in (-pi, pi]."""
        return self._pose.copy()

    @property
    def covariance(self) -> np.ndarray:
        """3x3 covariance of pose (x, y, theta) in odom [m^2, m rad, rad^2]."""
        return self._pose_covariance()

    @property
    def twist(self) -> np.ndarray:
        """(vx [m/s], vy [m/s], wz [rad/s]) in base_link over the last integrated interval;
        zero before the first one."""
        return self._twist.copy()

    @property
    def twist_covariance(self) -> np.ndarray:
        """3x3 covariance of twist in base_link; zero before the first integrated interval."""
        return self._twist_covariance.copy()

    @property
    def slip_residual_quantisation_std(self) -> float:
        """[rad] standard deviation of one update's slip residual from quantisation alone:
        four increments, each the difference of two readings. Residuals many times this
        mean slip (or a faulty encoder); quantisation alone never exceeds 4 ticks."""
        return math.sqrt(4 * 2 * self._quantisation_var)

    # ---------------------------------------------------------------- commands
    def reset(self, pose=(0.0, 0.0, 0.0), covariance=None, keep_reference: bool = True) -> None:
        """Set the pose [m, m, rad] (and its 3x3 covariance, default zero) in odom.

        keep_reference=True keeps the encoder reference, so the next reading integrates
        from the last one; False makes the next valid reading initialise again.
        Raises ConfigError for a pose or covariance that is not finite / not 3 / not
        symmetric positive semi-definite (a request, not the encoder hot path)."""
        try:
            pose_array = np.asarray(pose, dtype=float)
            cov = np.zeros((3, 3)) if covariance is None else np.asarray(covariance, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError('pose and covariance must be numbers (x, y, theta) and a 3x3 '
                              'matrix') from None
        if pose_array.shape != (3,) or not np.all(np.isfinite(pose_array)):
            raise ConfigError(f'pose must be three finite numbers (x, y, theta), got {pose!r}')
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)) \
                or not np.allclose(cov, cov.T, rtol=0.0, atol=1e-12) \
                or np.min(np.linalg.eigvalsh(0.5 * (cov + cov.T))) < -1e-12:
            raise ConfigError('covariance must be a finite, symmetric, positive semi-definite '
                              f'3x3 matrix (got shape {cov.shape})')
        cov = 0.5 * (cov + cov.T)
        self._pose = np.array([pose_array[0], pose_array[1], wrap_angle(pose_array[2])])
        self._settled_covariance = cov
        # Sensitivity of the pose to the reference reading's quantisation error: zero until
        # an increment that involves it has been integrated.
        self._pending_sensitivity = np.zeros((3, len(WHEEL_NAMES)))
        if not keep_reference:
            self._ref_counts = None
            self._ref_stamp = 0.0
            self._twist = np.zeros(3)
            self._twist_covariance = np.zeros((3, 3))
        self._suspect_counts = None

    def update(self, ticks, stamp) -> OdometryUpdate:
        """Process one reading: 4 absolute int32 ticks (FL, FR, RL, RR) and its stamp [s].

        Never raises for bad input: the result says whether it was accepted and why not."""
        stamp_value = _as_stamp(stamp)
        if stamp_value is None:
            return self._rejected(f'stamp is not a finite number: {stamp!r}', 0.0)
        counts, why = _as_counts(ticks)
        if counts is None:
            return self._rejected(why, stamp_value)
        if self._ref_counts is None:
            self._ref_counts, self._ref_stamp = counts, stamp_value
            return self._result(accepted=True, reason='', initialised=True, rebased=False,
                                stamp=stamp_value, dt=0.0, wheel_deltas=np.zeros(4),
                                body_delta=np.zeros(3))
        dt = stamp_value - self._ref_stamp
        if not dt >= self._config.min_dt:
            reason = (f'dt {dt:.6g} s <= 0: stamp not after the reference' if dt <= 0 else
                      f'dt {dt:.3g} s < min_dt {self._config.min_dt:g} s')
            return self._rejected(reason, stamp_value)

        delta = _tick_deltas(self._ref_counts, counts)
        wheel, speed = self._peak_wheel_speed(delta, dt)
        limit = self._config.max_plausible_wheel_speed
        rebased = False
        if self._suspect_counts is not None:
            # After a rejected jump, two explanations: it was a one-reading spike (this
            # reading continues from the reference) or the counters really jumped (reset,
            # restart: this reading continues from the rejected one). Take the one that
            # implies the slower wheels, if it is plausible.
            suspect_dt = stamp_value - self._suspect_stamp
            suspect_delta = _tick_deltas(self._suspect_counts, counts)
            suspect_speed = self._peak_wheel_speed(suspect_delta, suspect_dt)[1] \
                if suspect_dt >= self._config.min_dt else math.inf
            if suspect_speed <= limit and suspect_speed < speed:
                self._rebase_to_suspect()
                delta, dt, speed, rebased = suspect_delta, suspect_dt, suspect_speed, True
        if speed > limit:
            self._suspect_counts, self._suspect_stamp = counts, stamp_value
            return self._rejected(
                f'implausible {WHEEL_NAMES[wheel]} wheel speed {speed:.4g} rad/s > '
                f'{limit:g} (glitch or counter jump)',
                stamp_value, wheel_deltas=[d * self._rad_per_tick for d in delta])

        wheel_deltas = [d * self._rad_per_tick for d in delta]
        body_delta = self._integrate(wheel_deltas, dt)
        self._ref_counts, self._ref_stamp = counts, stamp_value
        self._suspect_counts = None
        return self._result(accepted=True, reason='', initialised=False, rebased=rebased,
                            stamp=stamp_value, dt=dt, wheel_deltas=wheel_deltas,
                            body_delta=body_delta)

    # ---------------------------------------------------------------- internals
    def _peak_wheel_speed(self, delta, dt: float) -> tuple[int, float]:
        """(wheel, speed [rad/s]) of the fastest wheel over an increment of dt [s] (delta:
        4 Python ints [ticks]; the first wheel on a tie).

        Speed from |delta| - 1 tick: the slowest true motion the counts allow, so one tick
        of quantisation over a short dt is never mistaken for a glitch."""
        per_tick = self._rad_per_tick / dt
        speeds = [max(abs(d) - 1, 0) * per_tick for d in delta]
        peak = max(speeds)
        return speeds.index(peak), peak

    def _rebase_to_suspect(self) -> None:
        # The increment reference -> suspect is lost, so the reference's quantisation
        # error keeps the effect it already had: settle it; the suspect's has none yet.
        n = self._pending_sensitivity
        self._settled_covariance = self._settled_covariance + self._quantisation_var * (n @ n.T)
        self._pending_sensitivity = np.zeros_like(n)
        self._ref_counts, self._ref_stamp = self._suspect_counts, self._suspect_stamp
        self._suspect_counts = None

    def _integrate(self, wheel_deltas, dt: float) -> tuple:
        """Move pose and covariance by one increment (wheel_deltas: 4 floats [rad]); returns
        the body displacement (dx, dy, dtheta).

        Written in scalars, once per encoder reading: the same algebra as integrate() and
        the step's Jacobians with P' = F P F^T + G Q_slip G^T + var_q N N^T (see the module doc;
        test/oracles.py has the array forms it is checked against),
        but 3x3 / 3x4 numpy products cost several times their arithmetic."""
        w0, w1, w2, w3 = wheel_deltas
        (b00, b01, b02, b03), (b10, b11, b12, b13), (b20, b21, b22, b23) = self._B_rows
        dx = b00 * w0 + b01 * w1 + b02 * w2 + b03 * w3
        dy = b10 * w0 + b11 * w1 + b12 * w2 + b13 * w3
        da = b20 * w0 + b21 * w1 + b22 * w2 + b23 * w3
        x, y, theta = self._pose.tolist()
        c, s = math.cos(theta), math.sin(theta)
        tx, ty, g00, g01, g10, g11, g02, g12 = _step_terms(self._exact, dx, dy, da, c, s)
        mx, my = c * tx - s * ty, s * tx + c * ty            # step translation in odom
        self._pose = np.array((x + mx, y + my, wrap_angle(theta + da)))

        rolled = self._quarter_radius * (abs(w0) + abs(w1) + abs(w2) + abs(w3))
        v0, v1, v2 = self._slip_var_list
        q0, q1, q2 = v0 * rolled, v1 * rolled, v2 * rolled    # Q_slip, diagonal
        # F = [[1, 0, -my], [0, 1, mx], [0, 0, 1]]: F P F^T in closed form.
        (p00, p01, p02), (_, p11, p12), (_, _, p22) = self._settled_covariance.tolist()
        a02 = p02 - my * p22
        a12 = p12 + mx * p22
        f00 = p00 - my * p02 - my * a02
        f01 = p01 - my * p12 + mx * a02
        f11 = p11 + mx * p12 + mx * a12
        # G Q_slip G^T, G = [[g00, g01, g02], [g10, g11, g12], [0, 0, 1]].
        k00 = g00 * g00 * q0 + g01 * g01 * q1 + g02 * g02 * q2
        k01 = g00 * g10 * q0 + g01 * g11 * q1 + g02 * g12 * q2
        k11 = g10 * g10 * q0 + g11 * g11 * q1 + g12 * g12 * q2
        k02, k12 = g02 * q2, g12 * q2
        # The reference reading's quantisation error now has its final effect (it entered
        # the previous increment with +, this one with -); the new reading's is pending:
        # settled N = F N_pending - G B, new N_pending = G B.
        n0, n1, n2 = self._pending_sensitivity.tolist()
        gb0 = [g00 * u + g01 * v + g02 * w for u, v, w in zip(self._B_rows[0], self._B_rows[1],
                                                                self._B_rows[2])]
        gb1 = [g10 * u + g11 * v + g12 * w for u, v, w in zip(self._B_rows[0], self._B_rows[1],
                                                                self._B_rows[2])]
        gb2 = self._B_rows[2]
        m0 = [a - my * c_ - g for a, c_, g in zip(n0, n2, gb0)]
        m1 = [b + mx * c_ - g for b, c_, g in zip(n1, n2, gb1)]
        m2 = [c_ - g for c_, g in zip(n2, gb2)]
        var_q = self._quantisation_var
        s00 = f00 + k00 + var_q * _dot4(m0, m0)
        s01 = f01 + k01 + var_q * _dot4(m0, m1)
        s02 = a02 + k02 + var_q * _dot4(m0, m2)
        s11 = f11 + k11 + var_q * _dot4(m1, m1)
        s12 = a12 + k12 + var_q * _dot4(m1, m2)
        s22 = p22 + q2 + var_q * _dot4(m2, m2)
        self._settled_covariance = np.array(((s00, s01, s02), (s01, s11, s12),
                                             (s02, s12, s22)))
        self._pending_sensitivity = np.array((gb0, gb1, gb2))

        body_delta = (dx, dy, da)
        self._twist = np.array((dx / dt, dy / dt, da / dt))
        twist_q = self._twist_quantisation.copy()
        twist_q[0, 0] += q0
        twist_q[1, 1] += q1
        twist_q[2, 2] += q2
        self._twist_covariance = twist_q / (dt * dt)
        return body_delta

    def _pose_covariance(self) -> np.ndarray:
        n = self._pending_sensitivity
        P = self._settled_covariance + self._quantisation_var * (n @ n.T)
        return 0.5 * (P + P.T)

    def _result(self, *, accepted, reason, initialised, rebased, stamp, dt, wheel_deltas,
                body_delta) -> OdometryUpdate:
        wheel_deltas = np.array(wheel_deltas, dtype=float)
        return OdometryUpdate(
            accepted=accepted, reason=reason, initialised=initialised, rebased=rebased,
            stamp=float(stamp), dt=float(dt), wheel_angle_deltas=wheel_deltas,
            body_delta=np.array(body_delta, dtype=float), twist=self._twist.copy(),
            twist_covariance=self._twist_covariance.copy(), pose=self._pose.copy(),
            covariance=self._pose_covariance(),
            slip_residual=(wheel_deltas[0] + wheel_deltas[1] - wheel_deltas[2]
                           - wheel_deltas[3]).item() if accepted else 0.0)

    def _rejected(self, reason: str, stamp: float, wheel_deltas=None) -> OdometryUpdate:
        return self._result(accepted=False, reason=reason, initialised=False, rebased=False,
                            stamp=stamp, dt=0.0,
                            wheel_deltas=np.zeros(4) if wheel_deltas is None else wheel_deltas,
                            body_delta=np.zeros(3))
