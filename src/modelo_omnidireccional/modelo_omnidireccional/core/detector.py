"""LiDAR post detector: cluster a planar scan, fit circles of known radius to the clusters.

The seed took the centroid of the arc of points that hit a post. Beams spread uniformly
across the visible half of a cylinder put that centroid about pi/4 * R (≈ 3.9 cm for the
course's 0.05 m posts) in front of the centre, so it needed an inflated sensor noise to hide
the bias. Here the centre is the least-squares fit of a circle whose radius is FIXED at the
post radius (Gauss-Newton on the orthogonal distances), which is unbiased for noise-free
points and needs only two unknowns, so even the 4 beams a post returns at 4 m suffice.
The seed's centroid stays available (``method='centroid'``) for comparison; both methods
accept exactly the same clusters, only the reported centre and covariance differ.

Pipeline of :meth:`PostDetector.detect`, vectorised over beams and over clusters:

1. Drop invalid beams (NaN, inf, outside [range_min, range_max]); they never become points
   and they break clusters (an object seen through a dropout is two clusters, not one).
2. Link consecutive valid beams whose range jump and Euclidean gap stay under thresholds
   that grow with range: ``range_jump_base + range_jump_per_metre * r`` for the jump and the
   adaptive breakpoint of Borges & Aldon (2004), ``r sin(dphi) / sin(lambda - dphi) +
   k sigma``, for the gap. A scan whose beams cover 2 pi also links its last beam to its first.
3. Reject clusters whose beam count cannot be a post at that range (a post of radius R at
   distance d subtends 2 asin(R/d)), whose end-to-end extent exceeds a diameter, whose
   fixed-radius fit is degenerate, wanders off its seed, lies in front of its own points
   (concave), or leaves an RMS residual above the noise; then suppress duplicates (two
   pieces of one post split by a dropout fit the same centre).

Covariance of (range, bearing): for 'circle_fit', the Gauss-Newton sandwich
(J^T J)^-1 J^T W J (J^T J)^-1 of the centre, with W the range noise sigma projected on each
point's normal (sigma cos(incidence))^2, scaled up by the residual variance when that exceeds
the model, rotated to base_link and propagated to range/bearing; for 'centroid', sigma^2/n
per axis plus R^2 on the range for its bias. Both floored at min_range_std, min_bearing_std.
Against 1 cm noise the circle-fit figures match the spread of repeated fits within ~10-20 %
(on the conservative side with few beams).

Frames: beam angles and fitted centres are first expressed in the laser frame; outputs
(x, y, range, bearing, covariance) are in base_link (REP 103: x forward, y left), with the
laser pose (x [m], y [m], yaw [rad]) in base_link applied. Units: metres, radians.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .errors import ConfigError

METHODS = ('circle_fit', 'centroid')

# Cluster rejection reasons, in the order the checks run (a cluster gets the first it fails).
REASON_BELOW_MIN_POINTS = 'below_min_points'
REASON_TOO_MANY_POINTS = 'too_many_points_for_range'
REASON_TOO_FEW_POINTS = 'too_few_points_for_range'
REASON_WIDER_THAN_POST = 'wider_than_post'
REASON_AT_FOV_EDGE = 'at_fov_edge'
REASON_AT_RANGE_LIMIT = 'at_range_limit'
REASON_NEARER_NEIGHBOUR = 'nearer_neighbour'
REASON_DEGENERATE_FIT = 'degenerate_fit'
REASON_FIT_DIVERGED = 'fit_diverged'
REASON_CONCAVE = 'concave'
REASON_RESIDUAL = 'residual_too_large'
REASON_DUPLICATE = 'duplicate'
REJECTION_REASONS = (REASON_BELOW_MIN_POINTS, REASON_TOO_MANY_POINTS, REASON_TOO_FEW_POINTS,
                     REASON_WIDER_THAN_POST, REASON_AT_FOV_EDGE, REASON_AT_RANGE_LIMIT,
                     REASON_NEARER_NEIGHBOUR, REASON_DEGENERATE_FIT, REASON_FIT_DIVERGED,
                     REASON_CONCAVE, REASON_RESIDUAL, REASON_DUPLICATE)
# Index 0 means accepted; reason codes are 1 + index in REJECTION_REASONS.
_REASON_NAMES = np.array(('accepted',) + REJECTION_REASONS, dtype=object)
(_OK, _BELOW_MIN, _TOO_MANY, _TOO_FEW, _WIDE, _FOV_EDGE, _RANGE_LIMIT, _NEARER, _DEGENERATE,
 _DIVERGED, _CONCAVE, _RESIDUAL, _DUPLICATE) = range(len(_REASON_NAMES))

DEFAULT_LASER_POSE = (0.2736, 0.0, 0.0)   # base_link -> front_laser of the course scene
_TWO_PI = 2.0 * math.pi
# Mean depth of points spread uniformly across the visible half of a circle of radius R,
# behind its nearest point, is (1 - pi/4) R; so the centre is about pi/4 R behind their mean.
_ARC_DEPTH_FACTOR = math.pi / 4.0
_FIT_TOLERANCE = 1e-10   # [m] Gauss-Newton stops when no centre moves more than this


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class DetectorConfig:
    """Parameters of :class:`PostDetector`; defaults suit the course scene (0.1 m posts,
    Hokuyo-like scanner with 1 cm range noise)."""

    method: str = 'circle_fit'            # 'circle_fit' (fixed-radius LS) or 'centroid' (seed)
    post_radius: float = 0.05             # R [m]
    range_noise_std: float = 0.01         # sigma [m], 1-sigma range noise of the scanner
    # Clustering: consecutive beams i, i+1 join while both hold, r = the nearer range [m]:
    #   |r_i+1 - r_i| <= range_jump_base + range_jump_per_metre * r
    #   |p_i+1 - p_i| <= r sin(dphi) / sin(breakpoint_angle - dphi)
    #                    + breakpoint_sigmas * sqrt(2) * sigma
    range_jump_base: float = 0.05         # [m]
    range_jump_per_metre: float = 0.03    # [m/m]
    breakpoint_angle: float = math.radians(10.0)   # lambda [rad]: shallowest surface kept whole
    breakpoint_sigmas: float = 3.0        # [-]
    # Acceptance.
    min_points: int = 3                   # fewest beams a post may return (2 unknowns + 1 check)
    points_ratio_min: float = 0.5         # n >= ratio_min * n_expected - slack
    points_ratio_max: float = 1.5         # n <= ratio_max * n_expected + slack
    points_slack: float = 1.0             # [beams] for the discrete edges of the arc
    extent_margin: float = 0.03           # [m] end-to-end extent allowed beyond 2 R
    residual_sigmas: float = 2.5          # RMS fit residual <= max(floor, residual_sigmas * sigma)
    residual_floor: float = 0.005         # [m]
    fit_iterations: int = 8               # Gauss-Newton iterations (stops early on convergence)
    # Floors of the reported range / bearing standard deviations.
    min_range_std: float = 0.003          # [m]
    min_bearing_std: float = 0.001        # [rad]

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f'method must be one of {METHODS}, got {self.method!r}')
        positive = ('post_radius', 'range_noise_std', 'breakpoint_angle', 'residual_sigmas',
                    'points_ratio_max')
        non_negative = ('range_jump_base', 'range_jump_per_metre', 'breakpoint_sigmas',
                        'points_ratio_min', 'points_slack', 'extent_margin', 'residual_floor',
                        'min_range_std', 'min_bearing_std')
        for name in positive:
            value = getattr(self, name)
            if not (_is_number(value) and value > 0):
                raise ConfigError(f'{name} must be a positive finite number, got {value!r}')
        for name in non_negative:
            value = getattr(self, name)
            if not (_is_number(value) and value >= 0):
                raise ConfigError(f'{name} must be a finite number >= 0, got {value!r}')
        for name, lowest in (('min_points', 3), ('fit_iterations', 1)):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= lowest):
                raise ConfigError(f'{name} must be an integer >= {lowest}, got {value!r}')
        if self.breakpoint_angle >= math.pi / 2:
            raise ConfigError(
                f'breakpoint_angle must be below pi/2 rad, got {self.breakpoint_angle!r}')
        if self.points_ratio_min > 1.0:
            raise ConfigError(f'points_ratio_min must be <= 1 (a whole post would fail), '
                              f'got {self.points_ratio_min!r}')
        if self.points_ratio_max < 1.0:
            raise ConfigError(f'points_ratio_max must be >= 1 (a whole post would fail), '
                              f'got {self.points_ratio_max!r}')

    @property
    def max_residual_rms(self) -> float:
        """[m] largest RMS orthogonal residual of an accepted fit."""
        return max(self.residual_floor, self.residual_sigmas * self.range_noise_std)


@dataclass(frozen=True, eq=False)
class Detection:
    """One post, centre in base_link."""

    range: float                 # [m] base_link origin -> post centre
    bearing: float               # [rad] of the centre, in (-pi, pi], CCW from base_link +x
    x: float                     # [m] centre in base_link
    y: float                     # [m]
    covariance: np.ndarray       # 2x2 of (range [m], bearing [rad]), read-only
    n_points: int                # beams in the cluster
    residual_rms: float          # [m] RMS orthogonal distance of the points to the fitted circle
    first_beam: int              # index in the scan's ranges of the cluster's first beam
    last_beam: int               # ... and last beam (smaller than first_beam across a 360° seam)


@dataclass(frozen=True)
class DetectionResult:
    """Everything a node needs to publish and to log why clusters were dropped."""

    detections: tuple[Detection, ...]
    clusters_total: int = 0
    rejected: tuple[tuple[str, int], ...] = ()   # (reason, n_points), reason in REJECTION_REASONS
    valid_beams: int = 0
    scan_error: Optional[str] = None   # one-line reason when the whole scan was unusable

    @property
    def rejected_counts(self) -> dict[str, int]:
        """{reason: number of clusters} over the rejected clusters."""
        counts: dict[str, int] = {}
        for reason, _ in self.rejected:
            counts[reason] = counts.get(reason, 0) + 1
        return counts


def validate_scan(n_ranges: int, angle_min: float, angle_max: float,
                  angle_increment: float) -> Optional[str]:
    """One-line reason why a LaserScan's fields contradict each other, or None if they agree.

    The ranges array should hold round((angle_max - angle_min) / angle_increment) + 1 beams;
    one beam either way is tolerated because drivers round angle_max differently."""
    for name, value in (('angle_min', angle_min), ('angle_max', angle_max),
                        ('angle_increment', angle_increment)):
        if not _is_number(value):
            return f'{name} must be a finite number, got {value!r}'
    if angle_increment <= 0:
        return f'angle_increment must be positive, got {angle_increment!r}'
    if angle_max < angle_min:
        return f'angle_max {angle_max!r} is below angle_min {angle_min!r}'
    if isinstance(n_ranges, bool) or not isinstance(n_ranges, (int, np.integer)) or n_ranges < 0:
        return f'the number of ranges must be a whole number >= 0, got {n_ranges!r}'
    expected = int(round((angle_max - angle_min) / angle_increment)) + 1
    if abs(int(n_ranges) - expected) > 1:
        return (f'ranges has {int(n_ranges)} entries but angle_min/angle_max/angle_increment '
                f'imply {expected} (±1)')
    return None


class PostDetector:
    """Finds posts of known radius in planar laser scans; stateless between scans."""

    def __init__(self, config: DetectorConfig = DetectorConfig()):
        if not isinstance(config, DetectorConfig):
            raise ConfigError(f'config must be a DetectorConfig, got {type(config).__name__}')
        self.config = config
        # (angle_min, angle_increment, beams) -> read-only cos, sin of the beam angles: the
        # same for every scan of a scanner. A cache only; it never changes a result.
        self._beam_trig = None

    def _beam_directions(self, angle_min: float, inc: float, n: int):
        key = (angle_min, inc, n)
        cached = self._beam_trig
        if cached is None or cached[0] != key:
            theta = angle_min + inc * np.arange(n)
            cos, sin = np.cos(theta), np.sin(theta)
            cos.setflags(write=False)
            sin.setflags(write=False)
            cached = self._beam_trig = (key, cos, sin)
        return cached[1], cached[2]

    def detect(self, ranges, angle_min: float, angle_increment: float, range_min: float,
               range_max: float, laser_pose=DEFAULT_LASER_POSE) -> DetectionResult:
        """Detect posts in one scan.

        ranges [m] per beam, beam i at angle_min + i * angle_increment [rad] in the laser
        frame; range_min, range_max [m] bound the valid readings (range_max may be inf);
        laser_pose = (x [m], y [m], yaw [rad]) of the laser in base_link.
        Never raises on bad input: an unusable scan returns no detections and scan_error."""
        cfg = self.config
        try:
            r = np.asarray(ranges, dtype=float)
            angle_min, inc = float(angle_min), float(angle_increment)
            range_min, range_max = float(range_min), float(range_max)
            laser_x, laser_y, laser_yaw = (float(v) for v in laser_pose)
        except (TypeError, ValueError) as exc:
            return _scan_error(f'scan fields are not numbers: {exc}')
        if r.ndim != 1:
            return _scan_error(f'ranges must be one-dimensional, got shape {r.shape}')
        if not (math.isfinite(angle_min) and math.isfinite(inc)):
            return _scan_error(
                f'angle_min and angle_increment must be finite, got {angle_min}, {inc}')
        if inc <= 0:
            return _scan_error(f'angle_increment must be positive, got {inc}')
        if inc >= cfg.breakpoint_angle:
            return _scan_error(f'angle_increment {inc} rad is not finer than breakpoint_angle '
                               f'{cfg.breakpoint_angle} rad: too coarse to see posts')
        if not (math.isfinite(range_min) and not math.isnan(range_max) and range_min <= range_max):
            return _scan_error(
                f'range_min {range_min} / range_max {range_max} do not bound a range')
        if not all(math.isfinite(v) for v in (laser_x, laser_y, laser_yaw)):
            return _scan_error(f'laser_pose must be finite, got {tuple(laser_pose)}')

        n = r.size
        full_circle = n >= 2 and n * inc >= _TWO_PI - 0.5 * inc
        if full_circle:
            # Beams beyond one turn repeat earlier directions; keeping them would double-count.
            n = min(n, int(round(_TWO_PI / inc)))
            r = r[:n]
        finite = np.isfinite(r)
        valid = finite & (r >= range_min) & (r <= range_max)   # NaN compares False
        n_valid = int(np.count_nonzero(valid))
        if n_valid == 0:
            return DetectionResult(detections=(), valid_beams=0)
        # Rows range, x, y of every beam (0 for invalid ones), written in place: on a few
        # hundred beams the numpy call count, not the arithmetic, is the cost.
        cos, sin = self._beam_directions(angle_min, inc, n)
        rxy = np.empty((3, n))
        rxy[0] = np.where(valid, r, 0.0)
        r, px, py = rxy[0], rxy[1], rxy[2]
        np.multiply(r, cos, out=px)
        np.multiply(r, sin, out=py)

        # link[i]: beam i joins beam i + 1 (link[n-1]: the last beam joins the first).
        rxy_next = np.empty((3, n))
        rxy_next[:, :-1] = rxy[:, 1:]
        rxy_next[:, -1] = rxy[:, 0]
        r_next = rxy_next[0]
        step = rxy_next - rxy                  # rows: range jump, x gap, y gap
        valid_next = np.empty(n, dtype=bool)
        valid_next[:-1] = valid[1:]
        valid_next[-1] = valid[0]
        near = np.minimum(r, r_next)
        jump_limit = cfg.range_jump_base + cfg.range_jump_per_metre * near
        # sqrt(2): the noise of the difference of two independent ranges.
        gap_limit = (near * (math.sin(inc) / math.sin(cfg.breakpoint_angle - inc))
                     + cfg.breakpoint_sigmas * math.sqrt(2.0) * cfg.range_noise_std)
        link = (valid & valid_next
                & (np.abs(step[0]) <= jump_limit)
                & (np.hypot(step[1], step[2]) <= gap_limit))
        order = None
        if not full_circle:
            link[-1] = False
        elif link.all():
            link[-1] = False   # one closed ring of points: cut it anywhere, it is no post
        elif link[-1]:
            # A cluster straddles the seam: rotate the scan to start just after a break, so
            # every cluster is a contiguous run of the rotated arrays.
            start = int(np.flatnonzero(~link)[0]) + 1
            order = np.roll(np.arange(n), -start)
            rxy, valid, link = rxy[:, order], valid[order], link[order]
            r, px, py = rxy[0], rxy[1], rxy[2]

        prev_link = np.empty_like(link)
        prev_link[0] = False
        prev_link[1:] = link[:-1]
        starts = (valid & ~prev_link).nonzero()[0]
        ends = (valid & ~link).nonzero()[0]
        counts = ends - starts + 1
        n_clusters = starts.size

        # Per-cluster sums of range, x, y over [start, end] from cumulative sums.
        cumulative = rxy.cumsum(axis=1)
        at_starts = rxy.take(starts, axis=1)
        sums = cumulative.take(ends, axis=1) - cumulative.take(starts, axis=1) + at_starts
        means = sums / counts                  # rows: mean range, centroid x, centroid y
        mean_range, centroid_x, centroid_y = means[0], means[1], means[2]

        R = cfg.post_radius
        centre_distance_guess = mean_range + _ARC_DEPTH_FACTOR * R
        # The ratio is > 0, so clipping it to [0, 1] is np.minimum(ratio, 1) (cheaper).
        expected = (2.0 * np.arcsin(np.minimum(R / np.maximum(centre_distance_guess, 1e-9), 1.0))
                    / inc)
        end_to_start = rxy.take(ends, axis=1) - at_starts
        extent = np.hypot(end_to_start[1], end_to_start[2])

        # A cluster may be only the visible part of something larger when it touches the end
        # of the field of view, when a beam just beyond range_max could have continued it, or
        # when the beam right outside it is valid and nearer (a foreground object hides part
        # of it, or it is a receding piece of a surface seen at grazing incidence). A short
        # flat piece of wall cut like that fits a post within the noise at long range, so the
        # whole extent of a cluster must be seen before it is believed.
        before, after = (starts - 1) % n, (ends + 1) % n
        if full_circle:
            at_fov_edge = np.zeros(n_clusters, dtype=bool)
            has_before, has_after = before != ends, after != starts   # False only for a ring
        else:
            has_before, has_after = starts > 0, ends < n - 1
            at_fov_edge = ~has_before | ~has_after
        nearer = ((has_before & valid.take(before) & (r.take(before) < at_starts[0]))
                  | (has_after & valid.take(after) & (r.take(after) < r.take(ends))))
        farthest = np.maximum.reduceat(r, starts)   # invalid beams between clusters are 0
        at_range_limit = (farthest + cfg.range_jump_base + cfg.range_jump_per_metre * farthest
                          > range_max)

        most = cfg.points_ratio_max * expected + cfg.points_slack
        fewest = cfg.points_ratio_min * expected - cfg.points_slack
        code = np.zeros(n_clusters, dtype=np.int8)
        # Written last check first, so the first check a cluster fails is the one that stays.
        for failed, reason in ((nearer, _NEARER),
                               (at_range_limit, _RANGE_LIMIT),
                               (at_fov_edge, _FOV_EDGE),
                               (extent > 2.0 * R + cfg.extent_margin, _WIDE),
                               (counts < fewest, _TOO_FEW),
                               (counts > most, _TOO_MANY),
                               (counts < cfg.min_points, _BELOW_MIN)):
            code[failed] = reason

        candidates = (code == _OK).nonzero()[0]
        detections = []
        if candidates.size:
            fit = _fit_fixed_radius(rxy[1:], starts[candidates], counts[candidates],
                                    centroid_x[candidates], centroid_y[candidates], R,
                                    cfg.fit_iterations, cfg.range_noise_std)
            cand_code = np.zeros(candidates.size, dtype=np.int8)
            for failed, reason in ((fit.residual_rms > cfg.max_residual_rms, _RESIDUAL),
                                   (np.hypot(fit.cx, fit.cy) <= mean_range[candidates], _CONCAVE),
                                   (fit.shift > R, _DIVERGED),
                                   (fit.degenerate, _DEGENERATE)):   # last check first, as above
                cand_code[failed] = reason
            _suppress_duplicates(cand_code, fit.cx, fit.cy, counts[candidates], R)
            code[candidates] = cand_code

            keep = cand_code == _OK
            if keep.any():
                detections = self._detections(
                    fit, keep, candidates, counts, centroid_x, centroid_y, starts, ends, order,
                    (laser_x, laser_y, laser_yaw))

        rejected_idx = (code != _OK).nonzero()[0]
        rejected = tuple(zip(_REASON_NAMES[code[rejected_idx]].tolist(),
                             counts[rejected_idx].tolist()))
        return DetectionResult(detections=tuple(detections), clusters_total=int(n_clusters),
                               rejected=rejected, valid_beams=n_valid)

    def _detections(self, fit, keep, candidates, counts, centroid_x, centroid_y, starts, ends,
                    order, laser_pose):
        """Turn the accepted clusters into Detection objects in base_link."""
        cfg = self.config
        sel = candidates[keep]
        n_points = counts[sel]
        if cfg.method == 'circle_fit':
            cx, cy, cov_laser = fit.cx[keep], fit.cy[keep], fit.covariance[keep]
        else:
            # The seed's centroid; its spread is the mean of n noisy points, and its bias
            # (up to R towards the sensor) is added to the range variance below.
            cx, cy = centroid_x[sel], centroid_y[sel]
            cov_laser = (cfg.range_noise_std ** 2 / n_points)[:, None, None] * np.eye(2)
        laser_x, laser_y, laser_yaw = laser_pose
        c, s = math.cos(laser_yaw), math.sin(laser_yaw)
        rot = np.array([[c, -s], [s, c]])
        x = laser_x + c * cx - s * cy
        y = laser_y + s * cx + c * cy
        rng = np.hypot(x, y)
        bearing = np.arctan2(y, x)
        # d(range, bearing)/d(x, y) in base_link.
        jac = np.empty((sel.size, 2, 2))
        jac[:, 0, 0], jac[:, 0, 1] = x / rng, y / rng
        jac[:, 1, 0], jac[:, 1, 1] = -y / rng ** 2, x / rng ** 2
        cov = jac @ (rot @ cov_laser @ rot.T) @ jac.transpose(0, 2, 1)
        if cfg.method == 'centroid':
            cov[:, 0, 0] += cfg.post_radius ** 2
        # Raising the diagonal keeps the matrix positive semi-definite.
        cov[:, 0, 0] = np.maximum(cov[:, 0, 0], cfg.min_range_std ** 2)
        cov[:, 1, 1] = np.maximum(cov[:, 1, 1], cfg.min_bearing_std ** 2)
        first = starts[sel] if order is None else order[starts[sel]]
        last = ends[sel] if order is None else order[ends[sel]]
        # Each detection's covariance is a read-only view of this (K, 2, 2) array.
        cov.setflags(write=False)
        # tolist(): Python floats and ints in one call each, instead of K scalar reads.
        return [Detection(*fields) for fields in zip(
            rng.tolist(), bearing.tolist(), x.tolist(), y.tolist(), cov, n_points.tolist(),
            fit.residual_rms[keep].tolist(), first.tolist(), last.tolist())]


def _scan_error(reason: str) -> DetectionResult:
    return DetectionResult(detections=(), scan_error=reason)


@dataclass(frozen=True)
class _CircleFit:
    cx: np.ndarray            # [m] centres in the laser frame, one per cluster
    cy: np.ndarray
    shift: np.ndarray         # [m] distance from the seed to the final centre
    residual_rms: np.ndarray  # [m]
    degenerate: np.ndarray    # bool: normal equations singular (points give no 2-D fix)
    covariance: np.ndarray    # (K, 2, 2) of the centre in the laser frame [m^2]


def _fit_fixed_radius(points, starts, counts, centroid_x, centroid_y, radius, iterations,
                      range_std) -> _CircleFit:
    """Fixed-radius least-squares circle fit of K clusters at once (Gauss-Newton).

    Minimises sum_i (|p_i - c| - R)^2 per cluster. Clusters are the runs
    [starts[k], starts[k] + counts[k]) of the columns of points, (2, beams) rows x, y [m] in
    the laser frame. The seed is the centroid
    pushed back by R along its ray, which puts it on the far side of the arc, so the fit
    converges to the centre behind the visible surface rather than its mirror image."""
    k = counts.size
    total = int(counts.sum())
    offsets = counts.cumsum() - counts
    index = np.arange(total) + (starts - offsets).repeat(counts)
    cluster = np.arange(k).repeat(counts)
    xy = points.take(index, axis=1)           # (2, total): x and y rows, one op for both
    x, y = xy
    norm = np.maximum(np.hypot(centroid_x, centroid_y), 1e-12)
    seed_x = centroid_x * (1.0 + radius / norm)
    seed_y = centroid_y * (1.0 + radius / norm)
    centre = np.stack((seed_x, seed_y))       # (2, K), updated in place
    n_points = counts.astype(float)
    # det ~ 0 when all normals are parallel (a + c = n).
    singular = 1e-9 * n_points ** 2
    # The iterations work on (2, ...) arrays (x and y rows together), call ufuncs and array
    # methods directly and write into preallocated buffers: with a handful of clusters the
    # cost is the number of numpy calls, not the arithmetic. Every value is computed by the
    # same operations, in the same order, as the one-array-per-axis form (bit-identical).
    d, j = np.empty((2, total)), np.empty((2, total))
    rho, residual = np.empty(total), np.empty(total)
    terms = np.empty((4, total))              # per point: jx^2, jx r, jy r, jx jy
    # Per cluster, rows c, c, a, gx, gy, b (a, b, c: J^T J; gx, gy: J^T r; the loop holds
    # -gx, -gy, see there) laid out so that rows 0-2 times rows 2-4, minus b times rows 5-3,
    # give det and both numerators.
    normal = np.empty((6, k))
    products, cross = np.empty((3, k)), np.empty((3, k))
    step, work, degenerate = np.empty((2, k)), np.empty(k), np.empty(k, dtype=bool)
    jx, jy = j
    c, a, b = normal[0], normal[2], normal[5]
    det = products[0]
    # Every view the loop reads or writes, made once (each slicing is a Python-level call).
    d_x, d_y, step_x, step_y, c_copy = d[0], d[1], step[0], step[1], normal[1]
    squares_out, residual_terms_out, sums_out = terms[::3], terms[1:3], normal[2:]
    left, right, b_partners = normal[:3], normal[2:5], normal[5:2:-1]
    numerators = products[1:]
    converged = False
    iteration = 0
    while True:
        np.subtract(xy, centre.take(cluster, axis=1), out=d)
        np.hypot(d_x, d_y, out=rho)
        np.maximum(rho, 1e-12, out=rho)
        # j holds -J = d / rho, not J = -d / rho: negation is exact in floating point, so
        # carrying the sign through (g and the numerators come out negated, and the step is
        # numerators / det) gives the same bits with one call less per iteration.
        np.divide(d, rho, out=j)
        np.subtract(rho, radius, out=residual)
        np.multiply(jx, j, out=squares_out)
        np.multiply(j, residual, out=residual_terms_out)
        np.add.reduceat(terms, offsets, axis=1, out=sums_out)
        np.subtract(n_points, a, out=c)        # jx^2 + jy^2 = 1
        c_copy[...] = c
        np.multiply(left, right, out=products)          # c a, -c gx, -a gy
        np.multiply(b, b_partners, out=cross)           # b b, -b gy, -b gx
        np.subtract(products, cross, out=products)      # det, -(c gx - b gy), -(a gy - b gx)
        np.less_equal(det, singular, out=degenerate)
        if converged or iteration == iterations:
            break   # J and the residual above are those of the final centre
        if np.count_nonzero(degenerate):
            np.divide(numerators, np.where(degenerate, 1.0, det), out=step)
            step[:, degenerate] = 0.0
        else:
            np.divide(numerators, det, out=step)
        np.add(centre, step, out=centre)
        np.absolute(step, out=step)
        converged = float(np.maximum.reduce(np.add(step_x, step_y, out=work))) \
            < _FIT_TOLERANCE
        iteration += 1
    np.negative(j, out=j)                     # J itself, for the covariance below
    cx, cy = centre
    # Centre covariance (J^T J)^-1 J^T W J (J^T J)^-1: unweighted fit, range noise sigma along
    # each beam, whose component along the circle's normal is sigma * cos(incidence).
    safe = np.where(degenerate, 1.0, det) if np.count_nonzero(degenerate) else det
    inv = np.empty((k, 4))                    # rows of (K, 2, 2), filled in place
    np.divide(c, safe, out=inv[:, 0])
    np.divide(np.negative(b), safe, out=inv[:, 1])
    inv[:, 2] = inv[:, 1]
    np.divide(a, safe, out=inv[:, 3])
    inv = inv.reshape(k, 2, 2)
    cos_incidence = -(x * jx + y * jy) / np.maximum(np.hypot(x, y), 1e-12)
    w = (range_std * cos_incidence) ** 2
    w_jx = w * jx
    # Columns w jx^2, w jx jy, w jy^2, w, r^2 (the (total, 5) layout np.stack(axis=1) gave).
    weighted = np.empty((total, 5))
    np.multiply(w_jx, jx, out=weighted[:, 0])
    np.multiply(w_jx, jy, out=weighted[:, 1])
    np.multiply(w * jy, jy, out=weighted[:, 2])
    weighted[:, 3] = w
    np.square(residual, out=weighted[:, 4])
    m = np.add.reduceat(weighted, offsets, axis=0)
    meat = np.empty((counts.size, 2, 2))
    meat[:, 0, 0], meat[:, 0, 1], meat[:, 1, 1] = m[:, 0], m[:, 1], m[:, 2]
    meat[:, 1, 0] = meat[:, 0, 1]
    cov = inv @ meat @ inv
    # Inflate by the observed residual when it exceeds the noise model (unmodelled shape or
    # noise): ratio of the residual variance (n - 2 dof) to the predicted mean variance.
    predicted = np.maximum(m[:, 3] / counts, 1e-30)
    observed = m[:, 4] / np.maximum(counts - 2, 1)
    cov *= np.maximum(1.0, observed / predicted)[:, None, None]
    return _CircleFit(cx=cx, cy=cy, shift=np.hypot(cx - seed_x, cy - seed_y),
                      residual_rms=np.sqrt(m[:, 4] / counts), degenerate=degenerate,
                      covariance=cov)


def _suppress_duplicates(code, cx, cy, counts, radius) -> None:
    """Mark as duplicates accepted fits within one radius of an accepted fit with more points
    (a dropout inside a post splits it into clusters that fit the same centre); in place."""
    ok = np.flatnonzero(code == _OK)
    if ok.size < 2:
        return
    close = np.hypot(cx[ok, None] - cx[None, ok], cy[ok, None] - cy[None, ok]) < radius
    if np.count_nonzero(close) == np.count_nonzero(close.diagonal()):
        return   # the usual case: no fit is close to another, nothing to mark
    # Visit from most points to fewest; a kept fit silences every close one after it.
    for i in ok[np.argsort(-counts[ok], kind='stable')]:
        if code[i] != _OK:
            continue
        pos = int(np.flatnonzero(ok == i)[0])
        others = ok[close[pos] & (ok != i)]
        code[others[code[others] == _OK]] = _DUPLICATE
