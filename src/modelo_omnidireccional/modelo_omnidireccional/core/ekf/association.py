"""Data association: which post of the map a detection is, with a chi^2 gate on the
innovation's Mahalanobis distance (or the seed's ungated L1 score)."""
from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np

from .models import MIN_POST_DISTANCE, innovation_terms

TWO_PI = 2.0 * math.pi

# Update outcomes (UpdateResult.status, Association.status).
ACCEPTED = 'accepted'
REJECTED = 'rejected'      # outside the chi^2 gate
AMBIGUOUS_POST = 'ambiguous'    # more than one post compatible, or post already used in this scan
INVALID = 'invalid'        # NaN / impossible input, or no map


def chi2_threshold_2dof(probability: float) -> float:
    """chi^2 quantile with 2 degrees of freedom: the CDF is 1 - exp(-d2/2), so
    ppf(p) = -2 ln(1 - p), in closed form (no scipy at run time)."""
    return -2.0 * math.log1p(-probability)


class Association(NamedTuple):
    """Which post a detection was matched to; post = -1 when none."""
    status: str                             # ACCEPTED / REJECTED / AMBIGUOUS_POST / INVALID
    post: int = -1
    mahalanobis2: Optional[float] = None    # squared Mahalanobis distance of the match
    reason: str = ''


def associate(ekf, z_range: float, z_bearing: float, R, R_list):
    """Match a valid detection (range [m], bearing [rad] in base_link) to a post of the
    filter's map (LandmarkEkf.associate documents the rule): (Association, the matched post's
    innovation_terms + (R,), or None)."""
    posts = ekf.posts
    if posts is not ekf._columns_of:
        ekf._post_x, ekf._post_y = posts[:, 0].copy(), posts[:, 1].copy()
        ekf._columns_of = posts
    x0, x1, th = ekf.x[:3].tolist()
    # Innovations to every post at once: the cheap part, vectorised over the map.
    dx = ekf._post_x - x0
    dy = ekf._post_y - x1
    q = dx * dx + dy * dy
    y_range = z_range - np.sqrt(q)
    # H is zero on the scales, so S and d2 depend on the pose block of P only.
    P, min_q = ekf.P[:3, :3].tolist(), MIN_POST_DISTANCE ** 2
    # (a + pi) mod 2 pi - pi is in [-pi, pi); the matched post's is re-wrapped to (-pi, pi].
    bearing_offset = z_bearing + th + math.pi

    if ekf._l1:
        y_bearing = np.mod(bearing_offset - np.arctan2(dy, dx), TWO_PI) - math.pi
        score = np.abs(y_range) + np.abs(y_bearing)
        score[q <= min_q] = np.inf
        best = int(np.argmin(score))
        if not math.isfinite(float(score[best])):
            return Association(INVALID, reason='every post is at the estimated position'), None
        d2, terms = innovation_terms(P, R_list, float(dx[best]), float(dy[best]),
                                      float(y_range[best]), float(y_bearing[best]))
        return Association(ACCEPTED, best, d2), terms + (R,)

    # Prefilter with bounds that never drop a post that could be the match or an
    # ambiguous runner-up: for PD S, d2 >= y_r^2 / S_rr and d2 >= y_b^2 / S_bb, where
    # S_rr <= tr(P_xy) + R_rr (the range row of H is a unit vector on x, y) and
    # S_bb <= tr(P) (1 + 1/q) + R_bb (the bearing row has squared norm 1 + 1/q).
    # The range bound is vectorised; the bearing bound and d2 are evaluated in scalars
    # on its few survivors (usually one or two posts of the map).
    limit = ekf._gate + ekf._margin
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
            d2, terms = innovation_terms(P, R_list, post_dx, post_dy, post_y_range,
                                          post_y_bearing)
            if d2 < best_d2:
                runner_up, runner_up_d2 = best, best_d2
                best, best_d2, best_terms = i, d2, terms
            elif d2 < runner_up_d2:
                runner_up, runner_up_d2 = i, d2
    if best < 0:
        return Association(REJECTED, reason='no post near the detection'), None
    if not best_d2 <= ekf._gate:
        return Association(REJECTED, best, best_d2,
                           f'outside the gate: d2 {best_d2:.3g} > {ekf._gate:.3g}'), None
    if runner_up_d2 < best_d2 + ekf._margin:
        return Association(AMBIGUOUS_POST, best, best_d2,
                           f'posts {best} and {runner_up} both compatible '
                           f'(d2 {best_d2:.3g} and {runner_up_d2:.3g})'), None
    return Association(ACCEPTED, best, best_d2), best_terms + (R,)
