"""Global localization: the robot's pose from one scan alone, against the map of posts.

The detector fits each post's centre with the known radius to about 5 mm, so the distance
between two detected posts is measured directly in the scan, whatever the robot's pose,
and only a few pairs of map posts are that far apart: the geometry of the constellation
identifies the pose. ``GlobalSearch.search`` (one scan; detections z_k = (range, bearing)
of post centres in base_link, k = 1..m):

1. Pair index (built once per map, ``PairIndex``): the distance D_ij of every pair of map
   posts, sorted, so the pairs near a distance are found by bisection.
2. Candidates: every pair of detections (a, b) with a baseline d_ab >= min_pair_baseline is
   matched to the map pairs with |D_ij - d_ab| <= pair_tolerance_sigmas * sigma_d +
   pair_tolerance_margin (sigma_d: the detections' noise projected on the baseline). Each
   match, in both orders, fixes the rigid transform that carries (p_a, p_b) onto
   (M_i, M_j): a candidate pose of base_link in map, kept if it lies in the arena (the
   posts' bounding box grown by region_margin).
3. Pairing: each candidate maps every detection into the map and pairs it with the nearest
   post within a radius that grows with the candidate's heading uncertainty times the lever
   arm (a short baseline gives a poor heading). Candidates with the same pairing are one;
   only those with nearly the most pairings (inlier_slack) are refined, best bound first,
   and none whose score bound (every paired detection fitting perfectly, no post missed)
   falls more than ambiguity_log_ratio below the best refined score.
4. Refinement and joint compatibility (the test JCBB applies to a pairing): Gauss-Newton
   least squares of the pose on all paired (range, bearing) with their R; re-pairing with
   the refined pose and the individual chi^2 gate (innovation covariance H P H^T + R);
   then the joint test of the whole pairing, its residual chi^2 against
   chi2.ppf(joint_probability, 2n - 3). A failing pairing loses its worst member and is
   refined again (a greedy form of JCBB's search for the largest jointly compatible set),
   down to min_pairings.
5. Score (``scan_log_likelihood``): the log-likelihood ratio of the scan under the candidate
   against "every detection is clutter": each paired detection log(P_D / lambda) +
   log N(r; 0, R); each post the scanner should see from that pose (``ScannerModel``) that
   no detection explains, log(1 - P_D) (negative information: it is what tells apart two
   poses of a nearly symmetric ring that see the same few posts).
6. Ambiguity: every candidate within ambiguity_log_ratio of the best is returned, best first,
   poses closer than merge_distance / merge_angle merged. Several candidates mean the scan
   fits several poses about equally well; the caller must keep them all (hypotheses.py).

Frames and units: REP 103/105, metres, radians. Numpy only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple, Optional

import numpy as np

from ...errors import ConfigError
from ...metrics import chi2_ppf
from .common import LOG_TWO_PI, _check_count, _check_positive, _check_probability, _wrap
from .pairs import PairIndex
from .scoring import ScoringConfig, _inverse_2x2, predict_measurements, scan_log_likelihood
from .visibility import ScannerModel, Visibility

# Candidate x detection x post distances computed at once, at most (~16 MB of floats).
_BLOCK_ELEMENTS = 2_000_000


@dataclass(frozen=True)
class SearchConfig:
    """Parameters of GlobalSearch (units in the comments)."""

    # Detection noise (1 sigma) assumed for detections given without covariances, measured
    # on the simulator against the truth: range std 2.4 mm at 0.5 m, 4.3 mm at 2.5 m, 6.4 mm
    # at 5 m (so base + per_metre * range); bearing std 1.3-2.8 mrad.
    range_std: float = 0.002                    # [m]
    range_std_per_metre: float = 0.001          # [m/m]
    bearing_std: float = 0.003                  # [rad]
    # A detection pair matches a map pair when |D - d| <= sigmas * sigma_d + margin [-, m].
    pair_tolerance_sigmas: float = 4.0
    pair_tolerance_margin: float = 0.01         # [m]: map error, unmodelled noise
    # Detection pairs closer than this give a heading too poor to pair the rest [m].
    min_pair_baseline: float = 0.3
    # Pairing radius of a raw candidate: radius + sigmas * (detection std + lever x heading std).
    pairing_radius: float = 0.05                # [m]
    pairing_sigmas: float = 4.0                 # [-]
    # Only pairings within this many pairs of the most-paired candidate are refined [-].
    inlier_slack: int = 1
    max_refinements: int = 64                   # refinements per scan at most [-]
    max_raw_candidates: int = 20000             # candidate poses per scan at most [-]
    refine_iterations: int = 6                  # Gauss-Newton iterations per refinement
    # Individual (2 DoF) and joint (2n - 3 DoF) chi^2 test probabilities [-].
    individual_probability: float = 0.999
    joint_probability: float = 0.999
    min_pairings: int = 2                       # fewest paired detections of a candidate
    # Candidates closer than this are one (the better kept) [m, rad].
    merge_distance: float = 0.1
    merge_angle: float = 0.05
    max_candidates: int = 32                    # candidates returned at most [-]
    # Where the robot can be: the posts' bounding box grown by region_margin [m], or an
    # explicit region (x_min, y_min, x_max, y_max) [m] when the posts do not span the arena.
    # A pose far outside the arena that sees two posts from behind is not a candidate.
    region_margin: float = 1.0
    region: Optional[tuple] = None

    def __post_init__(self):
        for name in ('range_std', 'bearing_std', 'pair_tolerance_sigmas', 'pairing_radius',
                     'pairing_sigmas', 'merge_distance', 'merge_angle', 'region_margin'):
            _check_positive(self, name)
        for name in ('range_std_per_metre', 'pair_tolerance_margin', 'min_pair_baseline'):
            _check_positive(self, name, allow_zero=True)
        for name in ('individual_probability', 'joint_probability'):
            _check_probability(self, name)
        if self.region is not None:
            try:
                region = tuple(float(v) for v in self.region)
            except (TypeError, ValueError):
                region = ()
            if len(region) != 4 or not all(map(math.isfinite, region)) \
                    or region[2] <= region[0] or region[3] <= region[1]:
                raise ConfigError('region must be (x_min, y_min, x_max, y_max) with '
                                  f'x_max > x_min and y_max > y_min, got {self.region!r}')
            object.__setattr__(self, 'region', region)
        _check_count(self, 'inlier_slack', 0)
        for name, lowest in (('max_refinements', 1), ('max_raw_candidates', 1),
                             ('refine_iterations', 1), ('min_pairings', 2),
                             ('max_candidates', 1)):
            _check_count(self, name, lowest)

    @classmethod
    def from_mapping(cls, values) -> 'SearchConfig':
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f'unknown search parameter(s) {", ".join(unknown)}')
        return cls(**dict(values))


class Candidate(NamedTuple):
    """One pose that explains the scan. pairing[k]: the map post detection k is paired with,
    -1 for clutter."""
    pose: np.ndarray            # (3,) base_link in map [m, m, rad]
    covariance: np.ndarray      # (3, 3) least-squares covariance [m^2, m rad, rad^2]
    pairing: np.ndarray         # (m,) int
    chi2: float                 # residual sum r^T R^-1 r at the optimum [-]
    dof: int                    # 2 n - 3 [-]
    missed: int                 # visible posts no detection explains
    log_likelihood: float       # scan_log_likelihood [-]

    @property
    def n_paired(self) -> int:
        return int(np.count_nonzero(self.pairing >= 0))


class SearchResult(NamedTuple):
    candidates: tuple           # Candidate, best first, all within ambiguity_log_ratio
    raw_candidates: int         # poses generated from pairs
    refined: int                # pairings refined and tested
    truncated: bool             # a limit (raw candidates, refinements, returned) was hit


EMPTY_RESULT = SearchResult((), 0, 0, False)


class GlobalSearch:
    """Global localization against a fixed map of posts; see the module doc."""

    def __init__(self, posts, config: SearchConfig = SearchConfig(),
                 scanner: ScannerModel = ScannerModel(),
                 scoring: ScoringConfig = ScoringConfig()):
        for value, kind in ((config, SearchConfig), (scanner, ScannerModel),
                            (scoring, ScoringConfig)):
            if not isinstance(value, kind):
                raise ConfigError(f'expected a {kind.__name__}, got {type(value).__name__}')
        posts = np.asarray(posts, dtype=float)
        if posts.ndim != 2 or posts.shape[1] != 2 or len(posts) < 2 \
                or not np.isfinite(posts).all():
            raise ConfigError(f'posts must be a finite (N >= 2, 2) array, got {posts.shape}')
        self.posts = posts
        self.config, self.scanner, self.scoring = config, scanner, scoring
        self.index = PairIndex(posts)
        self.visibility = Visibility(scanner, posts)
        if config.region is None:
            self.region = (posts.min(axis=0) - config.region_margin,
                           posts.max(axis=0) + config.region_margin)
        else:
            self.region = (np.array(config.region[:2]), np.array(config.region[2:]))
        self._individual_gate = chi2_ppf(config.individual_probability, 2)
        # dof -> chi2.ppf(joint_probability, dof): up to 24 pairings now (~1 ms each), more
        # when first needed, so that no search pays for them.
        self._joint_gate = {dof: chi2_ppf(config.joint_probability, dof)
                            for dof in range(1, 2 * 24 - 2)}
        self._warm_up()

    def set_scanner(self, scanner: ScannerModel) -> None:
        """Use another sensor model (SensorExtent's learned window) from the next search."""
        self.scanner = scanner
        self.visibility = Visibility(scanner, self.posts)

    def _warm_up(self) -> None:
        """One search on noise-free detections from the middle of the map: numpy's first
        calls of each routine cost ~20 ms more than the later ones; paid here, not by the
        first scan."""
        centre = np.append(self.posts.mean(axis=0), 0.0)
        seen = np.flatnonzero(self.visibility.visible(centre))
        if seen.size >= 2:
            self.search(predict_measurements(centre, self.posts[seen])[0])

    # --- noise ------------------------------------------------------------------------------

    def measurement_covariances(self, detections, covariances=None) -> np.ndarray:
        """(m, 2, 2) R of each (range, bearing) detection: the given ones (where finite and
        positive definite), else the model."""
        cfg = self.config
        R = np.zeros((len(detections), 2, 2))
        R[:, 0, 0] = (cfg.range_std + cfg.range_std_per_metre * np.abs(detections[:, 0])) ** 2
        R[:, 1, 1] = cfg.bearing_std ** 2
        if covariances is not None:
            given = np.asarray(covariances, dtype=float).reshape(-1, 2, 2)
            if len(given) == len(R):
                det = given[:, 0, 0] * given[:, 1, 1] - given[:, 0, 1] * given[:, 1, 0]
                good = (np.isfinite(given).all(axis=(1, 2)) & (given[:, 0, 0] > 0.0)
                        & (det > 0.0) & np.isclose(given[:, 0, 1], given[:, 1, 0]))
                R[good] = given[good]
        return R

    def joint_gate(self, dof: int) -> float:
        gate = self._joint_gate.get(dof)
        if gate is None:
            gate = self._joint_gate[dof] = chi2_ppf(self.config.joint_probability, dof)
        return gate

    # --- the search -------------------------------------------------------------------------

    def search(self, detections, covariances=None) -> SearchResult:
        """Candidate poses of base_link in map from one scan's detections (m, 2) of
        (range [m], bearing [rad]) in base_link, optionally with (m, 2, 2) covariances."""
        z = np.asarray(detections, dtype=float).reshape(-1, 2)
        keep = np.isfinite(z).all(axis=1) & (z[:, 0] > 0.0)
        R_all = self.measurement_covariances(z, covariances)
        if not keep.all():
            # Invalid detections take no part; pairings still index the original rows.
            rows = np.flatnonzero(keep)
        else:
            rows = np.arange(len(z))
        if rows.size < self.config.min_pairings:
            return EMPTY_RESULT
        z_used, R_used = z[rows], R_all[rows]
        raw = self._raw_candidates(z_used, R_used)
        if raw is None:
            return EMPTY_RESULT
        poses, pairings, truncated = raw
        candidates, refined, truncated_refine = self._refine_all(z_used, R_used, poses,
                                                                 pairings)
        if len(rows) != len(z):
            candidates = [c._replace(pairing=_expand(c.pairing, rows, len(z)))
                          for c in candidates]
        candidates, truncated_out = self._select(candidates)
        return SearchResult(tuple(candidates), len(poses), refined,
                            truncated or truncated_refine or truncated_out)

    def _raw_candidates(self, z, R):
        """Poses from pairs of detections matched to pairs of posts by distance, and each
        pose's nearest-post pairing of every detection (-1: none within its radius)."""
        cfg, index = self.config, self.index
        m = len(z)
        c, s = np.cos(z[:, 1]), np.sin(z[:, 1])
        p = np.stack((z[:, 0] * c, z[:, 0] * s), axis=1)            # base_link [m]
        # Cartesian covariance of each detection: J R J^T, J = d(x, y)/d(range, bearing).
        J = np.zeros((m, 2, 2))
        J[:, 0, 0], J[:, 0, 1] = c, -z[:, 0] * s
        J[:, 1, 0], J[:, 1, 1] = s, z[:, 0] * c
        C = J @ R @ J.transpose(0, 2, 1)
        position_std = np.sqrt(np.trace(C, axis1=1, axis2=2))

        a, b = np.triu_indices(m, 1)
        delta = p[b] - p[a]
        baseline = np.hypot(delta[:, 0], delta[:, 1])
        usable = baseline >= max(cfg.min_pair_baseline, 1e-6)
        a, b, delta, baseline = a[usable], b[usable], delta[usable], baseline[usable]
        if a.size == 0:
            return None
        u = delta / baseline[:, None]                                # along the baseline
        n = np.stack((-u[:, 1], u[:, 0]), axis=1)                     # across it
        C_pair = C[a] + C[b]
        var_along = np.einsum('ki,kij,kj->k', u, C_pair, u)
        var_across = np.einsum('ki,kij,kj->k', n, C_pair, n)
        tolerance = cfg.pair_tolerance_sigmas * np.sqrt(var_along) + cfg.pair_tolerance_margin
        start, stop = index.within(baseline - tolerance, baseline + tolerance)
        counts = stop - start
        truncated = False
        if 2 * counts.sum() > cfg.max_raw_candidates:
            # Longest baselines first: they give the best headings.
            order = np.argsort(-baseline, kind='stable')
            budget = np.cumsum(2 * counts[order]) <= cfg.max_raw_candidates
            chosen = order[budget]
            a, b, delta, baseline = a[chosen], b[chosen], delta[chosen], baseline[chosen]
            var_across, start, counts = var_across[chosen], start[chosen], counts[chosen]
            truncated = True
        total = int(counts.sum())
        if total == 0:
            return None
        pair = np.repeat(np.arange(a.size), counts)                   # detection pair
        offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        map_pair = start[pair] + offsets
        # Both orders: (a -> first, b -> second) and (a -> second, b -> first).
        pair = np.concatenate((pair, pair))
        map_pair = np.concatenate((map_pair, map_pair))
        flip = np.repeat((0.0, math.pi), total)
        theta = _wrap(index.direction[map_pair] + flip
                      - np.arctan2(delta[pair, 1], delta[pair, 0]))
        mid = 0.5 * (p[a[pair]] + p[b[pair]])
        ct, st = np.cos(theta), np.sin(theta)
        tx = index.midpoint[map_pair, 0] - (ct * mid[:, 0] - st * mid[:, 1])
        ty = index.midpoint[map_pair, 1] - (st * mid[:, 0] + ct * mid[:, 1])
        poses = np.stack((tx, ty, theta), axis=1)
        inside = ((tx >= self.region[0][0]) & (tx <= self.region[1][0])
                  & (ty >= self.region[0][1]) & (ty <= self.region[1][1]))
        if not inside.all():
            poses, pair, mid = poses[inside], pair[inside], mid[inside]
            tx, ty, ct, st = tx[inside], ty[inside], ct[inside], st[inside]
            if poses.shape[0] == 0:
                return None

        # Nearest post of every detection from every candidate pose, (C, m, N) distances
        # in blocks of candidates so that a large map cannot exhaust the memory.
        qx = tx[:, None] + ct[:, None] * p[None, :, 0] - st[:, None] * p[None, :, 1]
        qy = ty[:, None] + st[:, None] * p[None, :, 0] + ct[:, None] * p[None, :, 1]
        posts = self.posts
        block = max(1, _BLOCK_ELEMENTS // (m * len(posts)))
        nearest = np.empty(qx.shape, dtype=np.intp)
        distance = np.empty(qx.shape)
        for start in range(0, qx.shape[0], block):
            rows = slice(start, start + block)
            d2 = (qx[rows, :, None] - posts[None, None, :, 0]) ** 2 \
                + (qy[rows, :, None] - posts[None, None, :, 1]) ** 2
            nearest[rows] = d2.argmin(axis=2)
            distance[rows] = np.sqrt(np.take_along_axis(d2, nearest[rows, :, None],
                                                        axis=2)[:, :, 0])
        heading_std = np.sqrt(var_across[pair]) / baseline[pair]
        lever = np.hypot(p[None, :, 0] - mid[:, None, 0], p[None, :, 1] - mid[:, None, 1])
        radius = cfg.pairing_radius + cfg.pairing_sigmas * (
            position_std[None, :] + lever * heading_std[:, None])
        pairings = np.where(distance <= radius, nearest, -1)
        return poses, pairings, truncated

    def _refine_all(self, z, R, poses, pairings):
        """Refine and test the distinct pairings that pair nearly the most detections, most
        pairings first, until the rest cannot come within ambiguity_log_ratio of the best:
        a pairing's score is at most the sum over its detections of the explained-detection
        term at chi^2 = 0 with no post missed."""
        cfg = self.config
        counts = (pairings >= 0).sum(axis=1)
        eligible = counts >= max(cfg.min_pairings, counts.max() - cfg.inlier_slack)
        if not eligible.any():
            return [], 0, False
        rows = np.flatnonzero(eligible)
        unique, first = np.unique(pairings[rows], axis=0, return_index=True)
        scoring = self.scoring
        per_detection = (math.log(scoring.detection_probability
                                  / scoring.clutter_density(self.scanner))
                         - LOG_TWO_PI - 0.5 * np.log(_inverse_2x2(R)[1]))
        bound = np.where(unique >= 0, per_detection[None, :], 0.0).sum(axis=1)
        order = np.argsort(-bound, kind='stable')
        candidates, refined, best = [], 0, -math.inf
        truncated = False
        for k in order:
            if bound[k] < best - scoring.ambiguity_log_ratio:
                break               # neither this pairing nor any after it can compete
            if refined == cfg.max_refinements:
                truncated = True
                break
            refined += 1
            candidate = self.refine(z, R, poses[rows[first[k]]], unique[k])
            if candidate is not None:
                candidates.append(candidate)
                best = max(best, candidate.log_likelihood)
        return candidates, refined, truncated

    def refine(self, z, R, pose, pairing) -> Optional[Candidate]:
        """Least squares, re-pairing with the individual gate, and the joint test of one
        candidate; drops the worst pairing until the joint test passes. None when fewer than
        min_pairings remain."""
        cfg = self.config
        pairing = _unique_posts(np.array(pairing), z, self.posts, pose)
        pose = np.array(pose, dtype=float)
        fit = None
        for _ in range(2):
            # Refine on the current pairing, then pair again with the refined pose: a
            # detection the raw pose missed is gained, one it mispaired is lost. When the
            # pairing stays the same the fit is final for it.
            if np.count_nonzero(pairing >= 0) < cfg.min_pairings:
                return None
            pose, P, chi2_each = self._least_squares(z, R, pose, pairing, cfg.refine_iterations)
            if pose is None:
                return None
            repaired = self._pair(z, R, pose, P)
            if np.array_equal(repaired, pairing):
                fit = (pose, P, chi2_each)
                break
            pairing = repaired
        while True:
            used = np.flatnonzero(pairing >= 0)
            if used.size < cfg.min_pairings:
                return None
            if fit is None:
                pose, P, chi2_each = self._least_squares(z, R, pose, pairing,
                                                         cfg.refine_iterations)
                if pose is None:
                    return None
            fit = None
            dof = 2 * used.size - 3
            chi2 = float(chi2_each.sum())
            if chi2 <= self.joint_gate(dof):
                break
            # Not jointly compatible: the worst-fitting member goes (JCBB would search
            # every subset; the greedy choice is enough when one member is wrong).
            pairing = pairing.copy()
            pairing[used[int(np.argmax(chi2_each))]] = -1
        missed = self.visibility.missed(pose, pairing[pairing >= 0])
        log_det_R = float(np.log(_inverse_2x2(R[used])[1]).sum())
        score = scan_log_likelihood(used.size, chi2, log_det_R, missed, self.scoring,
                                    self.scanner)
        return Candidate(pose, P, pairing, chi2, dof, missed, score)

    def _least_squares(self, z, R, pose, pairing, iterations):
        """Gauss-Newton on (x, y, theta) minimising sum_k r_k^T R_k^-1 r_k, r_k = z_k -
        h(pose, post of k). Returns (pose, covariance (H^T W H)^-1, chi2 of each paired
        detection), or (None, None, None) when the geometry does not fix the pose."""
        used = np.flatnonzero(pairing >= 0)
        targets = self.posts[pairing[used]]
        zk = z[used]
        W, _ = _inverse_2x2(R[used])
        x = np.array(pose, dtype=float)
        A = None
        for iteration in range(iterations + 1):
            h, H = predict_measurements(x, targets)
            r = zk - h
            r[:, 1] = _wrap(r[:, 1])
            WH = W @ H                                             # (k, 2, 3)
            A = np.einsum('kai,kaj->ij', H, WH)                    # H^T W H
            if iteration == iterations:
                break
            g = np.einsum('kai,ka->i', WH, r)                      # H^T W r
            try:
                step = np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                return None, None, None
            x = x + step
            x[2] = float(_wrap(x[2]))
            if abs(step[0]) + abs(step[1]) + abs(step[2]) < 1e-10:
                h, H = predict_measurements(x, targets)
                r = zk - h
                r[:, 1] = _wrap(r[:, 1])
                WH = W @ H
                A = np.einsum('kai,kaj->ij', H, WH)
                break
        if not np.isfinite(A).all():
            return None, None, None
        eigenvalues = np.linalg.eigvalsh(A)
        if not eigenvalues[0] > 1e-12 * eigenvalues[-1]:
            return None, None, None      # the paired posts do not fix the pose
        P = np.linalg.inv(A)
        P = 0.5 * (P + P.T)
        chi2_each = np.einsum('ka,kab,kb->k', r, W, r)
        return x, P, chi2_each

    def _pair(self, z, R, pose, P) -> np.ndarray:
        """Pair each detection with the post of least squared Mahalanobis distance inside the
        individual gate, innovation covariance H P H^T + R; one detection per post (the
        nearer keeps it)."""
        h, H = predict_measurements(pose, self.posts)
        HPH = H @ P @ H.transpose(0, 2, 1)                          # (N, 2, 2)
        S = HPH[None, :, :, :] + R[:, None, :, :]                   # (m, N, 2, 2)
        S_inv, _ = _inverse_2x2(S)
        y = z[:, None, :] - h[None, :, :]
        y[..., 1] = _wrap(y[..., 1])
        d2 = np.einsum('mna,mnab,mnb->mn', y, S_inv, y)
        best = d2.argmin(axis=1)
        best_d2 = d2[np.arange(len(z)), best]
        pairing = np.where(best_d2 <= self._individual_gate, best, -1)
        # One detection per post: the smallest d2 keeps it.
        for post in np.unique(pairing[pairing >= 0]):
            holders = np.flatnonzero(pairing == post)
            if holders.size > 1:
                keep = holders[np.argmin(best_d2[holders])]
                pairing[holders[holders != keep]] = -1
        return pairing

    def _select(self, candidates):
        """Best first; within ambiguity_log_ratio of the best; near-duplicates merged."""
        if not candidates:
            return [], False
        candidates = sorted(candidates, key=lambda c: -c.log_likelihood)
        best = candidates[0].log_likelihood
        kept = []
        for candidate in candidates:
            if candidate.log_likelihood < best - self.scoring.ambiguity_log_ratio:
                break
            if any(same_pose(candidate.pose, other.pose, self.config.merge_distance,
                             self.config.merge_angle) for other in kept):
                continue
            kept.append(candidate)
        truncated = len(kept) > self.config.max_candidates
        return kept[:self.config.max_candidates], truncated


def same_pose(a, b, distance: float, angle: float) -> bool:
    """Poses a and b (x, y, theta) within distance [m] and angle [rad] of each other."""
    return (math.hypot(a[0] - b[0], a[1] - b[1]) < distance
            and abs(float(_wrap(a[2] - b[2]))) < angle)


def _unique_posts(pairing, z, posts, pose) -> np.ndarray:
    """One detection per post: the detection nearest the post (from pose) keeps it."""
    paired = pairing[pairing >= 0]
    if paired.size == np.unique(paired).size:
        return pairing
    c, s = math.cos(pose[2]), math.sin(pose[2])
    qx = pose[0] + c * z[:, 0] * np.cos(z[:, 1]) - s * z[:, 0] * np.sin(z[:, 1])
    qy = pose[1] + s * z[:, 0] * np.cos(z[:, 1]) + c * z[:, 0] * np.sin(z[:, 1])
    for post in np.unique(paired):
        holders = np.flatnonzero(pairing == post)
        if holders.size > 1:
            distance = np.hypot(qx[holders] - posts[post, 0], qy[holders] - posts[post, 1])
            keep = holders[np.argmin(distance)]
            pairing[holders[holders != keep]] = -1
    return pairing


def _expand(pairing, rows, m) -> np.ndarray:
    full = np.full(m, -1, dtype=int)
    full[rows] = pairing
    return full
