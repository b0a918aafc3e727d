"""The filter's models, each written once: the motion f(x, delta) and its Jacobian F, the
measurement h(x) of a post and its Jacobian H, and the process noise rotated into map (see
the package doc for the formulas).

The filter calls the scalar forms (``motion_terms``, ``range_bearing``,
``measurement_jacobian_terms``, ``body_to_map_noise_terms``) on its hot path: on 3- and
6-vectors each numpy call costs more than the arithmetic. The array forms below them
(``motion_model``, ``motion_jacobian``, ...) are the textbook interface, built on the same
scalars, for references such as filterpy (bench) and for tests.
"""
from __future__ import annotations

import math

import numpy as np

from ..geometry import wrap_angle

# Posts closer than this to the estimated position have an undefined bearing (H ~ 1/rho^2):
# they are never candidates. The robot cannot stand on a post, so no real match is lost.
MIN_POST_DISTANCE = 1e-6  # [m]


# --- scalar forms (the filter's) -----------------------------------------------------------
def motion_terms(x0: float, x1: float, th: float, d0: float, d1: float, d2: float):
    """f(x, delta) for the pose and the two non-constant entries of its F, with cos and sin
    of th: (x', y', th', F[0, 2], F[1, 2], c, s)."""
    c, s = math.cos(th), math.sin(th)
    return (x0 + d0 * c - d1 * s, x1 + d0 * s + d1 * c, wrap_angle(th + d2),
            -d0 * s - d1 * c, d0 * c - d1 * s, c, s)


def range_bearing(dx: float, dy: float, th: float):
    """h: (range [m], bearing [rad] in (-pi, pi]) of a post at (dx, dy) = post - position,
    seen from heading th."""
    return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - th)


def measurement_jacobian_terms(dx: float, dy: float):
    """H = [[a, b, 0], [c, e, -1]] for a post at (dx, dy) = post - position: (a, b, c, e)."""
    q = dx * dx + dy * dy
    rho = math.sqrt(q)
    return -dx / rho, -dy / rho, dy / q, -dx / q


def body_to_map_noise_terms(c: float, s: float, a: float, b: float, v_th: float):
    """G diag(a, b, v_th) G^T with G = blockdiag(R(theta), 1), (c, s) = cos, sin theta: a
    body-frame covariance of the increment rotated into map, as rows."""
    cs = c * s * (a - b)
    return ((c * c * a + s * s * b, cs, 0.0), (cs, s * s * a + c * c * b, 0.0), (0.0, 0.0, v_th))


def innovation_terms(P, R, dx: float, dy: float, y_range: float, y_bearing: float):
    """(d2, terms) of a detection against one post, d = post - position [m], P and R as
    nested lists: the squared Mahalanobis distance of the innovation and what the update
    needs (innovation, H entries, S). Scalar arithmetic with the closed-form 2x2 inverse:
    for three states this is several times cheaper than numpy calls or np.linalg.inv."""
    (p00, p01, p02), (_, p11, p12), (_, _, p22) = P
    (r00, r01), (_, r11) = R
    a, b, c, e = measurement_jacobian_terms(dx, dy)
    w0, w1, w2 = c * p00 + e * p01 - p02, c * p01 + e * p11 - p12, c * p02 + e * p12 - p22
    s00 = a * (a * p00 + b * p01) + b * (a * p01 + b * p11) + r00   # S = H P H^T + R
    s01 = a * w0 + b * w1 + r01
    s11 = c * w0 + e * w1 - w2 + r11
    d2 = (s11 * y_range * y_range - 2.0 * s01 * y_range * y_bearing
          + s00 * y_bearing * y_bearing) / (s00 * s11 - s01 * s01)
    return d2, (y_range, y_bearing, a, b, c, e, s00, s01, s11)


# --- array forms (the textbook interface) ---------------------------------------------------
def motion_model(x, delta) -> np.ndarray:
    """f(x, delta): pose in map after a body-frame increment delta (see the package doc)."""
    return np.array(motion_terms(x[0], x[1], x[2], delta[0], delta[1], delta[2])[:3])


def motion_jacobian(x, delta) -> np.ndarray:
    """F = df/dx at (x, delta)."""
    f02, f12 = motion_terms(x[0], x[1], x[2], delta[0], delta[1], delta[2])[3:5]
    return np.array([[1.0, 0.0, f02], [0.0, 1.0, f12], [0.0, 0.0, 1.0]])


def scaled_motion_model(x, delta) -> np.ndarray:
    """f for the scale-augmented state x = (x, y, theta, s_x, s_y, s_theta): the pose composed
    with the scaled increment (s_x dx, s_y dy, s_theta dtheta); the scales are carried over."""
    scaled = (x[3] * delta[0], x[4] * delta[1], x[5] * delta[2])
    return np.concatenate((motion_model(x, scaled), x[3:6]))


def scaled_motion_jacobian(x, delta) -> np.ndarray:
    """F = df/dx (6x6) of scaled_motion_model at (x, delta)."""
    dx, dy, dth = delta[0], delta[1], delta[2]
    f02, f12, c, s = motion_terms(x[0], x[1], x[2], x[3] * dx, x[4] * dy, x[5] * dth)[3:7]
    F = np.eye(6)
    F[0, 2], F[1, 2] = f02, f12
    F[0, 3], F[0, 4] = c * dx, -s * dy
    F[1, 3], F[1, 4] = s * dx, c * dy
    F[2, 5] = dth
    return F


def velocity_increment(twist, dt: float) -> np.ndarray:
    """The seed's Euler control: delta = (vx, vy, w) * dt, twist in base_link [m/s, rad/s]."""
    return np.asarray(twist, dtype=float) * dt


def measurement_model(x, post) -> np.ndarray:
    """h(x) = (range [m], bearing [rad] in (-pi, pi]) of a post (map) seen from pose x."""
    return np.array(range_bearing(post[0] - x[0], post[1] - x[1], x[2]))


def measurement_jacobian(x, post) -> np.ndarray:
    """H = dh/dx at x for one post."""
    a, b, c, e = measurement_jacobian_terms(post[0] - x[0], post[1] - x[1])
    return np.array([[a, b, 0.0], [c, e, -1.0]])


def body_to_map_noise(theta: float, body_variances) -> np.ndarray:
    """G diag(body_variances) G^T with G = blockdiag(R(theta), 1), as an array."""
    return np.array(body_to_map_noise_terms(math.cos(theta), math.sin(theta),
                                            *body_variances))


def invariant_pose_covariance(pose, P) -> np.ndarray:
    """The pose covariance the filter means, when its error is the right-invariant one on
    SE(2) (EkfConfig.invariant_update): the second moment about the estimate X_est of
    X = Exp(-xi) X_est, xi ~ N(0, M^-1 P M^-T), M^-1 = [[-I, J p], [0, -1]] the additive
    error's map to xi = (v, omega) at p (J the rotation by +90 deg; LandmarkEkf.carry).

    That distribution is a property of the pose, not of the map's frame (a rigid motion of
    the map maps xi linearly), so it is computed in the estimate's own frame, where
    M^-1 = -I and xi is the additive error with its position rotated into base_link: the
    sigma points then do not depend on where the map's origin is. The unscented transform:
    the 2n points +-sqrt(n) along xi's principal axes, n = 3, weights 1/6 (exact to the
    fourth moment of a Gaussian along each axis), mapped exactly through Exp and rotated
    back into map.

    To first order this is P itself. When the heading is uncertain (tenths of a radian, after
    a stretch with one landmark or none), the poses the filter holds possible lie on an arc
    (about the landmark seen, or where the heading became uncertain) and the arc's
    curvature, which P's ellipse leaves out, is in this one; the heading's variance is P's.
    pose (3,) [m, m, rad], P (3, 3) the pose block; returns (3, 3), symmetric PSD."""
    c0, s0 = math.cos(float(pose[2])), math.sin(float(pose[2]))
    to_body = np.array(((c0, s0, 0.0), (-s0, c0, 0.0), (0.0, 0.0, 1.0)))
    P_xi = to_body.dot(P).dot(to_body.T)       # xi = -(additive error in base_link)
    w, V = np.linalg.eigh(0.5 * (P_xi + P_xi.T))
    L = V * np.sqrt(3.0 * np.clip(w, 0.0, None))
    xi = np.concatenate((L.T, -L.T))           # (6, 3): the sigma points
    vx, vy, omega = -xi[:, 0], -xi[:, 1], -xi[:, 2]   # Exp(-xi) = (R(omega), V(omega) v)
    small = np.abs(omega) < 1e-9
    safe = np.where(small, 1.0, omega)
    a = np.where(small, 1.0, np.sin(omega) / safe)    # V(omega) = [[a, -b], [b, a]]
    b = np.where(small, 0.0, (1.0 - np.cos(omega)) / safe)
    bx, by = a * vx - b * vy, b * vx + a * vy         # the displacement in base_link
    d = np.stack((c0 * bx - s0 * by, s0 * bx + c0 * by, omega), axis=1)
    C = d.T.dot(d) / 6.0
    return 0.5 * (C + C.T)
