"""2D LiDAR: exact ray casting against circles and segments, and the LaserScan-like output.

Conventions (REP 103/117): beam i points at angle_min + i * angle_increment in the laser
frame (counter-clockwise from its x axis); a beam with no return within range_max reads
+inf; a return closer than range_min reads -inf ("too close to quantify"); NaN marks an
invalid reading (only produced by the NaN-beam fault).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import validation as chk


@dataclass(frozen=True)
class LidarConfig:
    """Scanner model and its mount on base_link; defaults: a Hokuyo-like 240° scanner."""

    enabled: bool = True
    mount_x: float = 0.2736                  # base_link -> laser [m]
    mount_y: float = 0.0                     # [m]
    mount_yaw: float = 0.0                   # [rad]
    angle_min: float = -math.radians(120.0)  # first beam, laser frame [rad]
    angle_max: float = math.radians(120.0)   # last beam [rad]
    num_beams: int = 683
    range_min: float = 0.02                  # [m]
    range_max: float = 5.6                   # [m]
    rate: float = 10.0                       # scans per second [Hz]
    range_noise_std: float = 0.01            # Gaussian range noise sigma [m]

    def __post_init__(self):
        chk.set_field(self, 'enabled', chk.boolean('enabled', self.enabled))
        chk.sensor_mount_and_field_of_view(self)
        chk.set_field(self, 'num_beams', chk.integer('num_beams', self.num_beams, minimum=2))
        chk.set_field(self, 'range_min', chk.number('range_min', self.range_min, minimum=0.0))
        chk.set_field(self, 'range_max', chk.number('range_max', self.range_max,
                                                    minimum=self.range_min, strict=True))
        chk.set_field(self, 'rate', chk.number('rate', self.rate, minimum=0.0, strict=True))
        chk.set_field(self, 'range_noise_std', chk.number('range_noise_std',
                                                          self.range_noise_std, minimum=0.0))

    @property
    def angle_increment(self) -> float:
        """[rad] between beams: fov / (num_beams - 1), so the last beam is at angle_max."""
        return (self.angle_max - self.angle_min) / (self.num_beams - 1)

    @property
    def scan_time(self) -> float:
        """[s] between scans."""
        return 1.0 / self.rate

    @property
    def mount(self) -> np.ndarray:
        """Laser pose in base_link (x [m], y [m], yaw [rad])."""
        return np.array([self.mount_x, self.mount_y, self.mount_yaw])

    def beam_angles(self) -> np.ndarray:
        """(num_beams,) beam angles in the laser frame [rad]."""
        return self.angle_min + self.angle_increment * np.arange(self.num_beams)


@dataclass(frozen=True, eq=False)
class Scan:
    """One scan: exactly the fields of sensor_msgs/LaserScan (no intensities).

    stamp is the measurement time [s] (all beams are cast at once from the pose at that
    time, hence time_increment = 0); with a latency fault it is delivered later."""

    stamp: float             # [s] sim time of the measurement
    angle_min: float         # [rad]
    angle_max: float         # [rad]
    angle_increment: float   # [rad]
    time_increment: float    # [s] between beams
    scan_time: float         # [s] between scans
    range_min: float         # [m]
    range_max: float         # [m]
    ranges: np.ndarray       # (num_beams,) float32 [m]; +inf none, -inf too close, NaN invalid


def cast_rays(origin_xy, angles, circles=None, segments=None, max_range: float = math.inf,
              return_hits: bool = False):
    """Exact distances from origin_xy along each angle to the nearest circle or segment.

    origin_xy: (2,) ray origin [m]; angles: (N,) ray directions in the same frame [rad];
    circles: (M, 3) rows (cx, cy, radius) [m]; segments: (K, 4) rows (x1, y1, x2, y2) [m].
    Returns ranges (N,) float64 [m], +inf where nothing is hit within max_range; with
    return_hits, also (N,) int indices of the object hit: 0..M-1 the circles, M..M+K-1 the
    segments, -1 none. The nearest hit wins, so nearer objects occlude farther ones.

    A ray starting inside a circle (or on its boundary, heading in) is blocked at range
    0: a sensor inside an obstacle sees nothing beyond it (the caller reports -inf,
    "too close"), rather than the phantom exit arc of the circle. A ray starting on a
    circle's boundary and heading out does not hit it. Exactly tangent rays and rays
    through a segment's end point hit (closed sets); rays parallel to a segment never
    do. Vectorised over beams x objects: O(N * (M + K)) memory, except that for evenly
    spaced angles (a scan) only the beams within each circle's angular extent are cast
    against it, with the same arithmetic (identical results, see _circle_candidates).
    """
    ox, oy = (float(v) for v in origin_xy)
    angles = np.asarray(angles, dtype=float).reshape(-1)
    cos, sin = np.cos(angles), np.sin(angles)
    dx, dy = cos[:, None], sin[:, None]                            # (N, 1)
    n = angles.size
    best = np.full(n, math.inf)
    hits = np.full(n, -1, dtype=np.int64)
    offset = 0
    with np.errstate(divide='ignore', invalid='ignore'):
        if circles is not None and len(circles):
            circles = np.asarray(circles, dtype=float).reshape(-1, 3)
            ocx, ocy = ox - circles[:, 0], oy - circles[:, 1]        # (M,) origin - centre
            outside = ocx * ocx + ocy * ocy - circles[:, 2] ** 2      # |o - c|^2 - r^2
            pairs = _circle_candidates(angles, ocx, ocy, circles[:, 2], outside)
            if pairs is None:
                b = dx * ocx + dy * ocy                                # (N, M) d . (o - c)
                disc = b * b - outside
                # The near root of t^2 + 2bt + outside = 0 as outside / (-b + sqrt(disc)):
                # no cancellation, unlike -b - sqrt(disc) when the origin is near the surface.
                far = -b + np.sqrt(np.maximum(disc, 0.0))
                t = np.where(outside < 0.0, 0.0, outside / far)
                valid = (outside < 0.0) | ((disc >= 0.0) & (far > 0.0))
                t = np.where(valid, t, math.inf)
                best, hits = _keep_nearer(t, offset, best, hits)
            else:
                # The same formulas on the (P,) candidate (beam, circle) pairs only. best is
                # still all +inf (circles come first) and t is in [0, inf], so the per-beam
                # minimum goes straight into best, as the dense form's where() would put it.
                beam, column = pairs
                outside = outside.take(column)
                b = cos.take(beam) * ocx.take(column) + sin.take(beam) * ocy.take(column)
                disc = b * b - outside
                far = -b + np.sqrt(np.maximum(disc, 0.0))
                inside = outside < 0.0
                t = np.where(inside, 0.0, outside / far)
                valid = inside | ((disc >= 0.0) & (far > 0.0))
                t = np.where(valid, t, math.inf)
                np.minimum.at(best, beam, t)
                # argmin's rule: the lowest circle index among those at the minimum.
                first = t == best.take(beam)
                lowest = np.full(n, circles.shape[0], dtype=np.int64)
                np.minimum.at(lowest, beam[first], column[first])
                hits = np.where(best < math.inf, lowest + offset, hits)
            offset += circles.shape[0]
        if segments is not None and len(segments):
            segments = np.asarray(segments, dtype=float).reshape(-1, 4)
            ex, ey = segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1]
            ax, ay = segments[:, 0] - ox, segments[:, 1] - oy          # start - origin
            # o + t d = a + s e  =>  t = (ap x e) / (d x e),  s = (ap x d) / (d x e)
            denom = dx * ey - dy * ex                                  # (N, K)
            t = (ax * ey - ay * ex) / denom
            s = (ax * dy - ay * dx) / denom
            valid = (denom != 0.0) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
            t = np.where(valid, t, math.inf)
            best, hits = _keep_nearer(t, offset, best, hits)
    beyond = best > max_range
    best[beyond] = math.inf
    hits[beyond] = -1
    return (best, hits) if return_hits else best


# Windowed casting pays off only with enough beams; below this the dense form is as fast.
_WINDOWED_MIN_BEAMS = 32
_LINE_CACHE: dict = {}   # (beams, increment) -> increment * arange(beams), read-only


def _keep_nearer(t, offset: int, best, hits):
    """Per beam, the nearer of best and the smallest t over this group of objects (N, M),
    with its object index (offset + column); earlier objects win ties."""
    column = np.argmin(t, axis=1)
    nearest = t[np.arange(t.shape[0]), column]
    better = nearest < best
    return np.where(better, nearest, best), np.where(better, column + offset, hits)


def _even_line(n: int, increment: float) -> np.ndarray:
    key = (n, increment)
    line = _LINE_CACHE.get(key)
    if line is None:
        if len(_LINE_CACHE) > 16:   # a scanner has one; do not grow without bound
            _LINE_CACHE.clear()
        line = increment * np.arange(n)
        line.setflags(write=False)
        _LINE_CACHE[key] = line
    return line


def _circle_candidates(angles, ocx, ocy, radius, outside):
    """(beam, circle) index pairs that can hit, for evenly increasing angles; None to cast
    densely (few beams, uneven or non-finite angles).

    A ray from outside a circle of radius r at distance d can only hit it within asin(r/d)
    of the centre's bearing, and only forward (the backward root has far <= 0, which the
    caller rejects). Every pair left out here therefore gets t = inf in the dense form too,
    so results are identical. Margins: 1e-6 on sin(asin(r/d)) dwarfs the rounding of the
    discriminant (~1e-15 d^2), and two beam increments plus the measured deviation from even
    spacing cover the beam positions. Circles containing (or touching) the origin, or seen
    so close that the window reaches +-90 degrees, get every beam. Called inside the
    caller's np.errstate."""
    n = angles.size
    if n < _WINDOWED_MIN_BEAMS:
        return None
    start = float(angles[0])
    increment = (float(angles[-1]) - start) / (n - 1)
    if not (math.isfinite(start) and increment > 0.0 and math.isfinite(increment)):
        return None
    offset_from_line = angles - _even_line(n, increment)       # start + deviation
    deviation = max(float(offset_from_line.max()) - start, start - float(offset_from_line.min()))
    if not deviation <= increment:   # also catches NaN
        return None
    sin_half = radius / np.hypot(ocx, ocy)
    sin_half += 1e-6
    every_beam = ~((outside > 0.0) & (sin_half < 1.0))   # NaN included
    any_every_beam = np.count_nonzero(every_beam)
    if any_every_beam:
        sin_half[every_beam] = 0.0
    half = np.arcsin(sin_half)
    half += 2.0 * increment + deviation
    bearing = np.arctan2(-ocy, -ocx)
    bearing -= start
    bearing %= 2.0 * math.pi                                    # from beam 0, [0, 2 pi]
    turns = np.arange(-1, int(increment * (n - 1) // (2.0 * math.pi)) + 2) * (2.0 * math.pi)
    centre = bearing[:, None] + turns                           # (M, turns)
    low = np.ceil((centre - half[:, None]) / increment)
    high = np.floor((centre + half[:, None]) / increment)
    np.maximum(low, 0.0, out=low)
    np.minimum(high, n - 1.0, out=high)
    # Windows of one circle cannot overlap (half < pi); a circle that sees every beam gets
    # one window [0, n - 1] and none else.
    if any_every_beam:
        low[every_beam] = n
        low[every_beam, 0], high[every_beam, 0] = 0, n - 1
    counts = high - low
    counts += 1.0
    np.maximum(counts, 0.0, out=counts)
    counts = counts.astype(np.int64).ravel()
    low = low.astype(np.int64).ravel()
    total = int(counts.sum())
    offsets = counts.cumsum() - counts
    beam = np.arange(total) + (low - offsets).repeat(counts)
    circle = np.arange(ocx.size).repeat(turns.size).repeat(counts)
    return beam, circle


def measured_ranges(true_ranges, config: LidarConfig, normals) -> np.ndarray:
    """Sensor reading (float64) of exact ranges: add N(0, sigma^2) noise to the returns,
    keep them within [range_min, range_max], -inf for returns closer than range_min,
    +inf for none. normals: (N,) standard normal draws (drawn for every beam by the
    caller, so the noise of a beam does not depend on what the other beams hit)."""
    true_ranges = np.asarray(true_ranges, dtype=float)
    noisy = true_ranges + config.range_noise_std * np.asarray(normals, dtype=float)
    ranges = np.clip(noisy, config.range_min, config.range_max)
    ranges = np.where(np.isfinite(true_ranges), ranges, math.inf)
    return np.where(true_ranges < config.range_min, -math.inf, ranges)
