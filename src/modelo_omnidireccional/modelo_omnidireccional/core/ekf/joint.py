"""Joint association of one scan: which detection is which post, decided for the scan as a
whole, with clutter, for landmarks closer together than the noise.

A nearest-neighbour rule with an ambiguity margin drops every detection that two posts could
explain; with real sensor noise (range sigma 0.15 m) and landmarks 0.15-0.25 m apart that is
every detection, and picking the nearest one is right only about three times in four. Here a
detection that fits two close posts still informs the pose, by as much as the ambiguity
allows, and an outlier or a false landmark pulls it by as little as its likelihood says.

The model (the JPDA model of the tracking literature, with the joint Gaussian that JCBB
tests, i.e. the correlation of the innovations through the shared pose error kept):

- each post that could be seen is detected with probability P_D (detection_probability);
- false detections (clutter, outliers, objects not in the map) fall uniformly over the
  sensor's range x bearing window with density lambda (clutter_density) [1 / (m rad)];
- an *event* e assigns each detection of a cluster either to one post (no post twice) or to
  clutter. With A_e its pairs, y_e the stacked innovations and S_e = H P H^T + blockdiag(R)
  their joint covariance (2|A| square), its likelihood against "every detection is clutter
  and every candidate post was missed" is

      L_e = prod over pairs [P_D / (lambda (1 - P_D))] * N(y_e; 0, S_e);

- the posterior is the mixture over events of the EKF updates x_e, P_e (each the batch
  update with its pairs), with weights w_e = L_e / sum L; it is collapsed to one Gaussian by
  moment matching, x = sum w_e x_e, P = sum w_e (P_e + (x_e - x)(x_e - x)^T): the spread
  between the events enters P, so the covariance stays honest when the scan cannot say
  which of two close posts a detection is.

Clusters: detections are linked through the posts inside their individual chi^2 gates
(gate_probability); a detection with no post in its gate is clutter (REJECTED). Clusters are
independent given the pose, so they are applied one after another: those with a single
dominant event (a detection with one post in its gate and no rival: nearly every detection
with a LiDAR among well-spaced posts) first, as the sequential EKF updates they are (the same
arithmetic as LandmarkEkf's single update), then the ambiguous ones, each from the state the
unambiguous ones left, their gates recomputed on it: a pose tightened by the easy posts is
what resolves the close ones (JCBB's insight). A cluster with more than ``MAX_EVENTS``
events is not applied (its detections AMBIGUOUS_POST, the state untouched): only reachable with
a pose uncertainty so large that many posts fall in every gate.

Per detection the outcome is its marginal: ACCEPTED (post = the post with marginal >= 0.5),
AMBIGUOUS_POST (it informed the pose but no single post reaches 0.5), REJECTED (clutter marginal
>= 0.5, or no post in the gate).

``scan_log_ratio`` of the last scan: log of the scan's likelihood under the filter's pose
against every detection being clutter and every candidate post missed, summed over the
clusters, log sum_e L_e (the marginal likelihood the JPDA weights are normalised by; the
evidence a hypothesis collects, hypotheses.py).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..geometry import wrap_angle
from .models import MIN_POST_DISTANCE

TWO_PI = 2.0 * math.pi
LOG_TWO_PI = math.log(TWO_PI)
MAX_EVENTS = 512          # joint events enumerated per cluster at most
DOMINANT = 1.0 - 1e-6     # an event this probable is applied alone (no mixture)
NEGLIGIBLE = 1e-9         # events below this weight are dropped before their update


class Candidate(NamedTuple):
    """A post inside one detection's individual gate, at the cluster's prior."""
    post: int
    y: tuple            # innovation (range [m], bearing [rad] wrapped)
    H: tuple            # (a, b, c, e): H = [[a, b, 0], [c, e, -1]] on the pose
    d2: float           # individual squared Mahalanobis distance
    log_likelihood: float   # log N(y; 0, S) of the detection alone


def candidates(x, P33, posts, detections, R_rows, gate: float, excluded=()) -> list:
    """For each detection (M, 2), the posts inside its individual gate: a list (per
    detection) of Candidate, best first. R_rows: (M, 2, 2). Vectorised over detections and
    posts: one set of numpy calls for the scan."""
    x0, x1, th = float(x[0]), float(x[1]), float(x[2])
    dx = posts[:, 0] - x0
    dy = posts[:, 1] - x1
    q = dx * dx + dy * dy
    valid = q > MIN_POST_DISTANCE ** 2
    q = np.where(valid, q, 1.0)
    rho = np.sqrt(q)
    bearing = np.arctan2(dy, dx) - th
    a, b, c, e = -dx / rho, -dy / rho, dy / q, -dx / q
    (p00, p01, p02), (_, p11, p12), (_, _, p22) = P33.tolist()
    w0, w1, w2 = c * p00 + e * p01 - p02, c * p01 + e * p11 - p12, c * p02 + e * p12 - p22
    h00 = a * (a * p00 + b * p01) + b * (a * p01 + b * p11)       # H P H^T, per post
    h01 = a * w0 + b * w1
    h11 = c * w0 + e * w1 - w2
    s00 = h00[None, :] + R_rows[:, 0, 0][:, None]                 # (M, N)
    s01 = h01[None, :] + R_rows[:, 0, 1][:, None]
    s11 = h11[None, :] + R_rows[:, 1, 1][:, None]
    det = s00 * s11 - s01 * s01
    yr = detections[:, 0][:, None] - rho[None, :]
    yb = np.mod(detections[:, 1][:, None] - bearing[None, :] + math.pi, TWO_PI) - math.pi
    with np.errstate(divide='ignore', invalid='ignore'):
        d2 = (s11 * yr * yr - 2.0 * s01 * yr * yb + s00 * yb * yb) / det
    inside = (d2 <= gate) & valid[None, :] & (det > 0.0)
    if len(excluded):
        inside[:, list(excluded)] = False
    out = []
    rows, cols = inside.nonzero()
    per = [[] for _ in range(len(detections))]
    if rows.size:
        log_norm = -LOG_TWO_PI - 0.5 * np.log(det[rows, cols])
        for i, j, d, ln, r, br in zip(rows.tolist(), cols.tolist(), d2[rows, cols].tolist(),
                                      log_norm.tolist(), yr[rows, cols].tolist(),
                                      yb[rows, cols].tolist()):
            per[i].append(Candidate(j, (r, br), (float(a[j]), float(b[j]), float(c[j]),
                                                 float(e[j])), d, ln - 0.5 * d))
    for options in per:
        options.sort(key=lambda k: k.d2)
        out.append(options)
    return out


def clusters(options: list) -> list:
    """Connected components of detections linked by shared candidate posts: lists of
    detection indices (detections without candidates are left out)."""
    parent = {}

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    owner = {}
    for i, opts in enumerate(options):
        if not opts:
            continue
        parent.setdefault(i, i)
        for k in opts:
            if k.post in owner:
                ri, rj = find(i), find(owner[k.post])
                if ri != rj:
                    parent[ri] = rj
            else:
                owner[k.post] = i
    groups: dict = {}
    for i in parent:
        groups.setdefault(find(i), []).append(i)
    return [sorted(g) for g in groups.values()]


def enumerate_events(cluster: list, options: list, limit: int = MAX_EVENTS):
    """Every event of a cluster: tuples of (detection, candidate index or -1 for clutter),
    no post twice. None when there are more than `limit`."""
    events = []
    assignment = [None] * len(cluster)

    def walk(k, used):
        if len(events) > limit:
            return
        if k == len(cluster):
            events.append(tuple(assignment))
            return
        i = cluster[k]
        assignment[k] = (i, -1)
        walk(k + 1, used)
        for n, cand in enumerate(options[i]):
            if cand.post not in used:
                assignment[k] = (i, n)
                walk(k + 1, used | {cand.post})
        assignment[k] = None

    walk(0, frozenset())
    return None if len(events) > limit else events


def event_terms(event, options, x, P, R_rows, log_pair_prior: float):
    """(log L_e, pairs, update) of one event: the batch EKF update with its pairs from (x, P)
    (dx (n,), P_e (n, n), joint NIS), or None for the all-clutter event."""
    pairs = [(i, options[i][n]) for i, n in event if n >= 0]
    if not pairs:
        return 0.0, pairs, None
    k = len(pairs)
    n_state = x.shape[0]
    H = np.zeros((2 * k, n_state))
    y = np.empty(2 * k)
    Rb = np.zeros((2 * k, 2 * k))
    for row, (i, cand) in enumerate(pairs):
        a, b, c, e = cand.H
        H[2 * row, 0], H[2 * row, 1] = a, b
        H[2 * row + 1, 0], H[2 * row + 1, 1], H[2 * row + 1, 2] = c, e, -1.0
        y[2 * row], y[2 * row + 1] = cand.y
        Rb[2 * row:2 * row + 2, 2 * row:2 * row + 2] = R_rows[i]
    PHt = P.dot(H.T)
    S = H.dot(PHt) + Rb
    S = 0.5 * (S + S.T)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return -math.inf, pairs, None
    v = np.linalg.solve(L, y)
    nis = float(v.dot(v))
    log_det = 2.0 * float(np.log(np.diag(L)).sum())
    log_l = k * (log_pair_prior - LOG_TWO_PI) - 0.5 * (nis + log_det)
    K = np.linalg.solve(S, PHt.T).T                     # P H^T S^-1
    dx = K.dot(y)
    I_KH = np.eye(n_state) - K.dot(H)
    P_e = I_KH.dot(P).dot(I_KH.T) + K.dot(Rb).dot(K.T)
    return log_l, pairs, (dx, 0.5 * (P_e + P_e.T), nis)


def collapse(weights, P_prior, updates):
    """Moment matching of the mixture sum_e w_e N(x + dx_e, P_e) (P_e = P_prior for the
    all-clutter event): (dx, P)."""
    n = P_prior.shape[0]
    shifts = [np.zeros(n) if u is None else u[0] for u in updates]
    mean = sum(w * d for w, d in zip(weights, shifts))
    P = np.zeros((n, n))
    for w, u, d in zip(weights, updates, shifts):
        spread = d - mean
        P += w * ((P_prior if u is None else u[1]) + np.outer(spread, spread))
    return mean, 0.5 * (P + P.T)


def log_sum_exp(values) -> float:
    top = max(values)
    if top == -math.inf:
        return -math.inf
    return top + math.log(sum(math.exp(v - top) for v in values))


def wrap_state(x):
    x = np.array(x, dtype=float)
    x[2] = wrap_angle(x[2])
    return x
