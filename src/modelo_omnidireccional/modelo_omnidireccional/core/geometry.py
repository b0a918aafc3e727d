"""The planar (SE(2)) geometry, once for the whole package: angle wrapping, composition,
inverse, relative pose, the exact step along a constant-twist arc, quaternions of a yaw.
Poses are (x [m], y [m], theta [rad])."""
from __future__ import annotations

import math

import numpy as np


TWO_PI = 2.0 * math.pi


def wrap_angle(angle):
    """Normalise an angle (scalar or array) to (-pi, pi]. An angle already there is returned
    as it is: going through atan2(sin, cos) every time would add a rounding each call (the
    simulator wraps its true yaw every physics step)."""
    if isinstance(angle, (float, int)) and not isinstance(angle, bool):
        # Scalars (the common case, several per control and sensor step) through math:
        # ~10x cheaper than numpy's ufuncs on 0-d arrays.
        if -math.pi < angle <= math.pi:
            return angle
        wrapped = math.atan2(math.sin(angle), math.cos(angle))
        return wrapped + TWO_PI if wrapped <= -math.pi else wrapped
    angle = np.asarray(angle, dtype=float)
    wrapped = np.arctan2(np.sin(angle), np.cos(angle))
    # arctan2 returns -pi for sin = -0.0; the half-open interval keeps +pi.
    wrapped = np.where(wrapped <= -math.pi, wrapped + 2.0 * math.pi, wrapped)
    wrapped = np.where((angle > -math.pi) & (angle <= math.pi), angle, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def arc_terms(dtheta: float) -> tuple[float, float]:
    """(sin a / a, (1 - cos a) / a) for a = dtheta: the translation of a step of constant
    body twist is V(a) (dx, dy) with V = [[p, -q], [q, p]] (V(0) = I). 1 - cos a is written
    2 sin^2(a/2), which has no cancellation for small a."""
    if dtheta == 0.0:
        return 1.0, 0.0
    return math.sin(dtheta) / dtheta, 2.0 * math.sin(0.5 * dtheta) ** 2 / dtheta


def exact_step(x: float, y: float, theta: float, dx: float, dy: float, dtheta: float):
    """The pose after a body-frame displacement (dx, dy, dtheta) taken at constant twist
    (the arc), as three floats: pose (+) exp(displacement)."""
    p, q = arc_terms(dtheta)
    lx, ly = p * dx - q * dy, q * dx + p * dy
    c, s = math.cos(theta), math.sin(theta)
    return x + c * lx - s * ly, y + s * lx + c * ly, wrap_angle(theta + dtheta)


def arc_fraction(delta, fraction: float) -> np.ndarray:
    """The part of the pose increment delta (dx, dy, dtheta, in the frame where it starts)
    covered after `fraction` (0..1) of it, when delta was travelled at a constant body twist
    (a circular arc, or a straight line when dtheta = 0): exp(fraction * log(delta)) on SE(2).
    arc_fraction(delta, 1) is delta (to rounding) and arc_fraction(delta, 0) is zero."""
    dx, dy, dth = _floats(delta)
    f = float(fraction)
    along, across = arc_terms(dth)
    norm = along * along + across * across
    # The arc's body velocity times its duration: V(dth)^-1 (dx, dy).
    vx, vy = (along * dx + across * dy) / norm, (-across * dx + along * dy) / norm
    a = f * dth
    along, across = arc_terms(a)
    return np.array([f * (along * vx - across * vy), f * (across * vx + along * vy), a])


def rotation(theta: float) -> np.ndarray:
    """2x2 rotation matrix R(theta)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _floats(pose):
    """A pose as three Python floats (ndarray.tolist() is cheaper than unpacking numpy)."""
    return pose.tolist() if isinstance(pose, np.ndarray) else (float(v) for v in pose)


def compose(a, b) -> np.ndarray:
    """a ⊕ b: the pose b, given in the frame of pose a, expressed in a's parent frame."""
    ax, ay, ath = _floats(a)
    bx, by, bth = _floats(b)
    c, s = math.cos(ath), math.sin(ath)
    return np.array([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(ath + bth)])


def inverse(a) -> np.ndarray:
    """⊖a: the inverse transform, so compose(a, inverse(a)) is the identity."""
    ax, ay, ath = _floats(a)
    c, s = math.cos(ath), math.sin(ath)
    return np.array([-c * ax - s * ay, s * ax - c * ay, wrap_angle(-ath)])


def between(a, b) -> np.ndarray:
    """⊖a ⊕ b: pose b expressed in the frame of pose a."""
    # R(-th_a) (b - a) directly: compose(inverse(a), b) in one step, fewer roundings.
    ax, ay, ath = _floats(a)
    bx, by, bth = _floats(b)
    c, s = math.cos(ath), math.sin(ath)
    dx, dy = bx - ax, by - ay
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(bth - ath)])


def yaw_to_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by theta about +z."""
    return (0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0))


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw of a quaternion (rotation about +z; roll and pitch ignored)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
