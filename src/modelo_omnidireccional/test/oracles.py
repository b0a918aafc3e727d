"""The plain forms the tests check the production code against, each written once: textbook
versions of what production computes in a faster or more specialised way. Production never
imports this module."""
from __future__ import annotations

import math

import numpy as np

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import wrap_angle
from modelo_omnidireccional.core.odometry import _arc_coefficient_derivatives, _step_terms


def positive_definite_cholesky(P) -> bool:
    """P is positive definite and finite, by numpy's Cholesky (the general test)."""
    # numpy's Cholesky does not refuse every NaN/inf entry: check them first.
    if not np.isfinite(P).all():
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


# --- odometry: the array forms of WheelOdometry's scalar per-reading step ----------------------
_INT32_MIN, _INT32_SPAN = -2 ** 31, 2 ** 32
INTEGRATIONS = ('exact', 'euler')


def tick_delta(prev, curr) -> np.ndarray:
    """Increment curr - prev [ticks] of int32 counters that may have wrapped around.

    Vectorised over any matching shapes of integer values in the int32 range; the result
    (int64) is the representative of curr - prev modulo 2**32 in [-2**31, 2**31), i.e.
    the right increment whenever the true one is smaller than 2**31 in magnitude
    (2**31 - 10 -> -2**31 + 5 gives +15)."""
    prev64 = np.asarray(prev, dtype=np.int64)
    curr64 = np.asarray(curr, dtype=np.int64)
    return (curr64 - prev64 - _INT32_MIN) % _INT32_SPAN + _INT32_MIN


def _arc_coefficients(a):
    """sin(a)/a and (1 - cos a)/a, the entries of the se(2) left Jacobian V(a)."""
    a = np.asarray(a, dtype=float)
    zero = a == 0.0
    safe = np.where(zero, 1.0, a)
    sin_over = np.where(zero, 1.0, np.sin(a) / safe)
    # 2 sin^2(a/2) is 1 - cos(a) without cancellation for small a.
    one_minus_cos_over = np.where(zero, 0.0, 2.0 * np.sin(0.5 * a) ** 2 / safe)
    return sin_over, one_minus_cos_over


def integrate_euler(pose, body_delta) -> np.ndarray:
    """The seed's Euler step: pose (x, y, theta) in odom plus R(theta) (dx, dy), theta + dtheta.

    pose [m, m, rad] and body_delta (dx [m], dy [m], dtheta [rad], in base_link at the start
    of the step) broadcast over leading axes; theta of the result is wrapped to (-pi, pi]."""
    pose = np.asarray(pose, dtype=float)
    delta = np.asarray(body_delta, dtype=float)
    theta = pose[..., 2]
    c, s = np.cos(theta), np.sin(theta)
    out = np.empty(np.broadcast_shapes(pose.shape, delta.shape))
    out[..., 0] = pose[..., 0] + c * delta[..., 0] - s * delta[..., 1]
    out[..., 1] = pose[..., 1] + s * delta[..., 0] + c * delta[..., 1]
    out[..., 2] = wrap_angle(theta + delta[..., 2])
    return out


def integrate_exact(pose, body_delta) -> np.ndarray:
    """Exact SE(2) step: pose composed with exp(body_delta), body_delta = constant twist * dt.

    The robot moves along the arc of constant body twist (dx, dy, dtheta)/dt for the step,
    so the translation in the start frame is V(dtheta) (dx, dy) with
    V(a) = [[sin a / a, -(1 - cos a)/a], [(1 - cos a)/a, sin a / a]] (V(0) = I, Euler's).
    Same shapes, units and wrapping as integrate_euler."""
    pose = np.asarray(pose, dtype=float)
    delta = np.asarray(body_delta, dtype=float)
    sin_over, one_minus_cos_over = _arc_coefficients(delta[..., 2])
    tx = sin_over * delta[..., 0] - one_minus_cos_over * delta[..., 1]
    ty = one_minus_cos_over * delta[..., 0] + sin_over * delta[..., 1]
    theta = pose[..., 2]
    c, s = np.cos(theta), np.sin(theta)
    out = np.empty(np.broadcast_shapes(pose.shape, delta.shape))
    out[..., 0] = pose[..., 0] + c * tx - s * ty
    out[..., 1] = pose[..., 1] + s * tx + c * ty
    out[..., 2] = wrap_angle(theta + delta[..., 2])
    return out


def integrate(pose, body_delta, integration: str = 'exact') -> np.ndarray:
    """integrate_exact or integrate_euler by name ('exact' | 'euler')."""
    if integration == 'exact':
        return integrate_exact(pose, body_delta)
    if integration == 'euler':
        return integrate_euler(pose, body_delta)
    raise ConfigError(f'integration must be one of {INTEGRATIONS}, got {integration!r}')


def step_jacobians(pose, body_delta, integration: str = 'exact') -> tuple[np.ndarray, np.ndarray]:
    """Jacobians (F, G) of one step pose' = step(pose, body_delta) for a single pose.

    F = d pose' / d pose (3x3), G = d pose' / d body_delta (3x3); pose in odom, body_delta
    in base_link, units as in integrate_exact. Used for P' = F P F^T + G Q G^T (the EKF's
    prediction can reuse them with body_delta = twist * dt)."""
    theta = float(pose[2])
    dx, dy, da = (float(v) for v in body_delta)
    c, s = math.cos(theta), math.sin(theta)
    # Scalar arithmetic: this runs on every reading and 3x3 numpy products cost more.
    if integration not in INTEGRATIONS:
        raise ConfigError(f'integration must be one of {INTEGRATIONS}, got {integration!r}')
    tx, ty, g00, g01, g10, g11, g02, g12 = _step_terms(integration == 'exact', dx, dy, da, c, s)
    mx, my = c * tx - s * ty, s * tx + c * ty            # step translation in odom
    F = np.array([[1.0, 0.0, -my], [0.0, 1.0, mx], [0.0, 0.0, 1.0]])
    G = np.array([[g00, g01, g02], [g10, g11, g12], [0.0, 0.0, 1.0]])
    return F, G


