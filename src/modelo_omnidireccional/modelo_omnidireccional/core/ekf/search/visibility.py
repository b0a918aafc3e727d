"""What the sensor should see from a pose (negative information): the sensor model
(ScannerModel), its fast form for one map (Visibility), and the window the sensor shows it
really covers (SensorExtent)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ...errors import ConfigError
from .common import TWO_PI, _check_positive


@dataclass(frozen=True)
class ScannerModel:
    """Which posts the detector should report from a pose: in range, inside the field of
    view and not hidden behind a nearer post. Conservative on purpose (a post counted as
    visible that the detector cannot report would penalise the true pose): the margins are
    where the detector's recall, measured on the simulator's 683-beam, 240 deg, 5.6 m scanner
    with 1 cm noise, is still ~100 %. Defaults: the course scene."""

    laser_x: float = 0.2736                     # base_link -> laser [m]
    laser_y: float = 0.0                        # [m]
    laser_yaw: float = 0.0                      # [rad]
    angle_min: float = -math.radians(120.0)     # field of view, laser frame [rad]
    angle_max: float = math.radians(120.0)      # [rad]
    angle_increment: float = math.radians(240.0) / 682.0   # [rad] between beams
    # Range from the laser [m]: recall measured 100 % up to 5.2 m, 99.3 % at 5.2-5.4 m and 8 %
    # beyond (the detector refuses clusters near range_max 5.6 m).
    visible_range_min: float = 0.1
    visible_range_max: float = 5.2
    # Kept inside the field of view by this much [rad]: recall 100 % to 115 deg, 96 % at
    # 117-118 deg, 16 % at 119-120 deg (a cluster touching the first or last beam is refused).
    fov_margin: float = math.radians(5.0)
    # A post is hidden when a nearer post's angular extent comes within this many beams of
    # its own (the detector refuses a cluster next to a nearer return).
    occlusion_margin_beams: float = 3.0
    post_radius: float = 0.05                   # [m]

    def __post_init__(self):
        for name in ('laser_x', 'laser_y', 'laser_yaw', 'angle_min', 'angle_max'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ConfigError(f'{name} must be a finite number, got {value!r}')
            object.__setattr__(self, name, float(value))
        if not self.angle_max > self.angle_min:
            raise ConfigError(f'angle_max must exceed angle_min, got {self.angle_max!r}')
        for name in ('angle_increment', 'visible_range_max', 'post_radius'):
            _check_positive(self, name)
        for name in ('visible_range_min', 'fov_margin', 'occlusion_margin_beams'):
            _check_positive(self, name, allow_zero=True)
        if not self.visible_range_max > self.visible_range_min:
            raise ConfigError('visible_range_max must exceed visible_range_min')

    @classmethod
    def for_scanner(cls, angle_min: float, angle_max: float, angle_increment: float,
                    range_max: float, laser_pose=(0.2736, 0.0, 0.0), **changes):
        """The model for a scanner's LaserScan fields and mount (x, y, yaw) in base_link:
        visible up to range_max - 0.4 m (the default's margin), the other margins kept."""
        values = dict(laser_x=laser_pose[0], laser_y=laser_pose[1], laser_yaw=laser_pose[2],
                      angle_min=angle_min, angle_max=angle_max,
                      angle_increment=angle_increment,
                      visible_range_max=max(range_max - 0.4, 0.5 * range_max))
        values.update(changes)
        return cls(**{k: float(v) if isinstance(v, (int, float, np.floating)) else v
                      for k, v in values.items()})

    @property
    def field_of_view(self) -> float:
        """[rad] covered by the beams."""
        return self.angle_max - self.angle_min

    def visible(self, pose, posts) -> np.ndarray:
        """(N,) bool: the posts (N, 2) in map the detector should report from pose
        (x, y, theta) of base_link in map."""
        return Visibility(self, posts).visible(pose)

    def missed(self, pose, posts, seen) -> int:
        """How many posts the detector should report from pose that are not among seen
        (indices of the posts the scan's detections were paired with)."""
        return Visibility(self, posts).missed(pose, seen)


class Visibility:
    """ScannerModel.visible / missed for one map, with the map's columns kept: missed runs on
    every scan of every hypothesis, so it is written to make few numpy calls. The field of
    view is tested against its centre line (angle <= half-width iff the projection on the
    centre line >= cos(half-width) x distance, no angle wrapping), and the occlusion test
    (pairwise) only runs for the posts in view that no detection explains."""

    def __init__(self, scanner: ScannerModel, posts):
        self.scanner = scanner
        posts = np.asarray(posts, dtype=float)
        self.n = len(posts)
        # Posts as complex numbers x + iy: one subtraction and one rotation by e^(-i axis)
        # give every post's position along and across the view's centre line.
        self.points = posts[:, 0] + 1j * posts[:, 1]
        self._point_list = self.points.tolist()     # the same, for the per-scan test
        centre = 0.5 * (scanner.angle_min + scanner.angle_max)
        half = 0.5 * scanner.field_of_view - scanner.fov_margin
        self._centre = centre
        self._half = min(max(half, 0.0), math.pi)
        self._cos_half = math.cos(self._half)
        self._range = (scanner.visible_range_min, scanner.visible_range_max)
        self._reach_margin = scanner.occlusion_margin_beams * scanner.angle_increment

    def _view_frame(self, x: float, y: float, th: float) -> tuple:
        """The sensor's position in map from base_link's pose, and the rotation by
        e^(-i axis) onto the view's centre line (complex numbers)."""
        sc = self.scanner
        c, s = math.cos(th), math.sin(th)
        laser = complex(x + c * sc.laser_x - s * sc.laser_y, y + s * sc.laser_x + c * sc.laser_y)
        axis = th + sc.laser_yaw + self._centre
        return laser, complex(math.cos(axis), -math.sin(axis))

    def _relative(self, pose) -> tuple:
        """Every post from the sensor at pose, along and across the view's centre line
        (complex), and its distance."""
        x, y, th = pose[:3].tolist() if isinstance(pose, np.ndarray) else pose[:3]
        laser, turn = self._view_frame(x, y, th)
        relative = (self.points - laser) * turn
        return relative, np.abs(relative)

    def _in_view(self, pose):
        relative, distance = self._relative(pose)
        low, high = self._range
        in_view = ((distance >= low) & (distance <= high)
                   & (relative.real >= self._cos_half * distance))
        return in_view, relative, distance

    def visible(self, pose) -> np.ndarray:
        in_view, relative, distance = self._in_view(pose)
        rows = in_view.nonzero()[0]
        if rows.size > 1:
            hidden = self._hidden(rows, rows, relative, distance)
            in_view[rows[hidden]] = False
        return in_view

    def _view_frames(self, poses) -> np.ndarray:
        """(P, 2) complex: ``_view_frame`` of each of poses ((P, 3) rows of x, y, theta): the
        trigonometry once per heading, with math as _view_frame's, and the sums elementwise
        in _view_frame's order (the same roundings)."""
        sc = self.scanner
        poses = np.asarray(poses, dtype=float).reshape(len(poses), -1)
        headings, which = np.unique(poses[:, 2], return_inverse=True)
        trig = np.array([(math.cos(th), math.sin(th), math.cos(th + sc.laser_yaw + self._centre),
                          -math.sin(th + sc.laser_yaw + self._centre))
                         for th in headings.tolist()]).reshape(-1, 4)[which.reshape(-1)]
        c, s, x, y = trig[:, 0], trig[:, 1], poses[:, 0], poses[:, 1]
        frames = np.empty((len(poses), 2), dtype=complex)
        frames[:, 0].real = x + c * sc.laser_x - s * sc.laser_y
        frames[:, 0].imag = y + s * sc.laser_x + c * sc.laser_y
        frames[:, 1].real, frames[:, 1].imag = trig[:, 2], trig[:, 3]
        return frames

    def sensor_positions(self, poses) -> np.ndarray:
        """(P,) complex: the sensor's position in map from each of poses ((P, 3))."""
        return self._view_frames(poses)[:, 0] if len(poses) else np.zeros(0, dtype=complex)

    def occluders(self, lasers, range_max: float = math.inf, pairs: int = 1 << 20) -> tuple:
        """Which post hides which from each sensor position of lasers ((P,) complex, map):
        (pose, post, cover) index arrays, the cover nearer and (nearly) overlapping the post
        in angle (``_hidden``'s test), both within range_max [m] of the sensor (a hair more:
        what no window reaching only that far can see plays no part). Only positions and the
        posts' size enter, not the window: a table for every window (``count_visible``),
        built a block of positions at a time (at most about `pairs` pairs of posts each)."""
        radius, margin = self.scanner.post_radius, self._reach_margin
        lasers = np.asarray(lasers, dtype=complex).reshape(-1)
        reach_max = range_max * (1.0 + 1e-9) + 1e-9
        chunk = max(1, pairs // max(1, self.n * self.n))
        out_pose, out_post, out_cover = [], [], []
        for start in range(0, len(lasers), chunk):
            relative = self.points[None, :] - lasers[start:start + chunk, None]     # (B, N)
            distance = np.abs(relative)
            # The posts within reach (pose-major), and every ordered pair of them from one
            # pose: entry a, entry b of the same pose's run of entries.
            pose, post = (distance <= reach_max).nonzero()
            counts = np.bincount(pose, minlength=len(relative))
            sizes = counts[pose]
            first = (np.cumsum(counts) - counts)[pose]
            a = np.repeat(np.arange(pose.size), sizes)
            b = np.repeat(first - (np.cumsum(sizes) - sizes), sizes) + np.arange(a.size)
            d = distance[pose, post]
            nearer = d[b] < d[a]
            a, b = a[nearer], b[nearer]
            points = relative[pose, post]
            cos_angle = (points[a] * points[b].conj()).real / np.maximum(d[a] * d[b], 1e-18)
            half = np.arcsin(np.minimum(radius / np.maximum(d, 1e-9), 1.0))
            reach = np.minimum(half[a] + (half[b] + margin), math.pi)
            hidden = cos_angle > np.cos(reach)
            a, b = a[hidden], b[hidden]
            out_pose.append(pose[a] + start)
            out_post.append(post[a])
            out_cover.append(post[b])
        if not out_pose:
            return (np.zeros(0, dtype=np.intp),) * 3
        return np.concatenate(out_pose), np.concatenate(out_post), np.concatenate(out_cover)

    def count_visible(self, poses, occluders=None) -> int:
        """How many posts are visible (``visible``) from each of poses ((P, 3) rows of x, y,
        theta), summed over them: each pose's frame as ``_view_frame`` gives it and the
        in-view test of ``_in_view`` on all of them at once; a post in view is hidden when
        its cover (``occluders`` of the poses' sensor positions, which may be given: they do
        not depend on the window) is in view too."""
        low, high = self._range
        if not len(poses):
            return 0
        frames = self._view_frames(poses)
        relative = (self.points[None, :] - frames[:, :1]) * frames[:, 1:]          # (P, N)
        distance = np.abs(relative)
        in_view = ((distance >= low) & (distance <= high)
                   & (relative.real >= self._cos_half * distance))
        pose, post, cover = (self.occluders(frames[:, 0], high) if occluders is None
                             else occluders)
        both = in_view[pose, post] & in_view[pose, cover]
        hidden = np.zeros_like(in_view)
        hidden[pose[both], post[both]] = True
        return int(np.count_nonzero(in_view)) - int(np.count_nonzero(hidden))

    def missed(self, pose, seen, covariance=None, sigmas: float = 0.0,
               measurement_std=(0.0, 0.0)) -> int:
        """How many posts ``unseen`` gives."""
        return len(self.unseen(pose, seen, covariance, sigmas, measurement_std)[0])

    def unseen(self, pose, seen, covariance=None, sigmas: float = 0.0,
               measurement_std=(0.0, 0.0)) -> tuple:
        """The posts in view from pose that are not among seen (and not hidden behind a
        nearer post). With a pose covariance (3x3 or larger, the pose block first), a post
        counts only if it is in view by `sigmas` standard deviations of where the sensor
        would report it: its predicted range and bearing (range std ~ the position std,
        bearing std ~ sqrt(var theta + position variance / distance^2)) with the sensor's own
        noise measurement_std (range [m], bearing [rad]) on top, so posts an uncertain pose,
        or a noisy sensor at the edge of its window, cannot be sure to see are not held
        against the pose. Returns (missed, seen_in_view): the indices of those posts (a list)
        and how many posts of seen are in view too (what a detection rate is learned from:
        seen_in_view / (seen_in_view + missed))."""
        # _in_view's test on the few posts of the map in Python complex numbers and floats
        # (the operations and comparisons of _relative's arrays): this runs on every scan.
        x, y, th = pose[:3].tolist() if isinstance(pose, np.ndarray) else pose[:3]
        laser, turn = self._view_frame(x, y, th)
        low, high = self._range
        cos_half = self._cos_half
        flags = []
        for point in self._point_list:
            along = (point - laser) * turn
            d = abs(along)
            flags.append(low <= d <= high and along.real >= cos_half * d)
        total = sum(flags)
        if total == 0:
            return [], 0
        n = self.n
        seen = {j for j in map(int, seen) if 0 <= j < n}
        seen_in_view = sum(flags[j] for j in seen)
        if seen_in_view == total:
            return [], seen_in_view       # the usual case when tracking: nothing to test
        relative, distance = self._relative(pose)
        in_view = np.array(flags, dtype=bool)
        unseen = in_view.copy()
        unseen[list(seen)] = False
        rows = unseen.nonzero()[0]
        if covariance is not None and sigmas > 0.0:
            # The margins, on the few posts in view that nobody detected (scalars).
            P = covariance
            position_var = max(float(P[0][0]) + float(P[1][1]), 0.0)
            yaw_var = max(float(P[2][2]), 0.0) + measurement_std[1] ** 2
            range_margin = sigmas * math.sqrt(position_var + measurement_std[0] ** 2)
            low, high = self._range
            keep = []
            for j, point, d in zip(rows.tolist(), relative[rows].tolist(),
                                   distance[rows].tolist()):
                d = max(d, 1e-9)
                bearing_std = math.sqrt(yaw_var + position_var / (d * d))
                if (abs(math.atan2(point.imag, point.real)) <= self._half - sigmas * bearing_std
                        and low + range_margin <= d <= high - range_margin):
                    keep.append(j)
            if not keep:
                return [], seen_in_view
            rows = np.array(keep)
        hidden = self._hidden(rows, in_view.nonzero()[0], relative, distance)
        return rows[~hidden].tolist(), seen_in_view

    def _hidden(self, rows, columns, relative, distance) -> np.ndarray:
        """For each post of rows: is one of columns nearer and (nearly) overlapping it in
        angle? cos(angle between them) > cos(half-widths + margin), the cosine being
        Re(a conj(b)) / (|a| |b|)."""
        dj, dk = distance[rows], distance[columns]
        cos_angle = ((relative[rows][:, None] * relative[columns].conj()[None, :]).real
                     / np.maximum(np.multiply.outer(dj, dk), 1e-18))
        radius = self.scanner.post_radius
        half_j = np.arcsin(np.minimum(radius / np.maximum(dj, 1e-9), 1.0))
        half_k = np.arcsin(np.minimum(radius / np.maximum(dk, 1e-9), 1.0))
        reach = np.minimum(half_j[:, None] + (half_k + self._reach_margin), math.pi)
        return ((cos_angle > np.cos(reach)) & (dk[None, :] < dj[:, None])).any(axis=1)


class AverageView:
    """The posts in view from an average pose of the arena (the posts' bounding box grown by
    a metre): the mean over a cells x cells grid of positions and `headings` headings, for
    any window of one sensor reaching at most range_max. The grid's sensor positions and which
    post hides which from them do not depend on the window: kept, for the map and the
    sensor's mount, post size and reach they were made for (``fits``), so a new window costs
    one in-view test of the grid."""

    def __init__(self, visibility: Visibility, posts, range_max: float = math.inf,
                 cells: int = 12, headings: int = 8):
        posts = np.asarray(posts, dtype=float)
        low, high = posts.min(axis=0) - 1.0, posts.max(axis=0) + 1.0
        xs = np.linspace(low[0], high[0], cells)
        ys = np.linspace(low[1], high[1], cells)
        turns = 2.0 * math.pi * np.arange(headings) / headings
        self.poses = np.column_stack([np.repeat(xs, cells * headings),
                                      np.tile(np.repeat(ys, headings), cells),
                                      np.tile(turns, cells * cells)])
        self._key = self._mount(visibility.scanner)
        self._posts = posts.copy()
        self.range_max = max(float(range_max), visibility.scanner.visible_range_max)
        self._occluders = visibility.occluders(visibility.sensor_positions(self.poses),
                                               self.range_max)

    @staticmethod
    def _mount(scanner: ScannerModel) -> tuple:
        return (scanner.laser_x, scanner.laser_y, scanner.laser_yaw, scanner.post_radius,
                scanner.occlusion_margin_beams * scanner.angle_increment)

    def fits(self, scanner: ScannerModel, posts) -> bool:
        """Made for this sensor's mount, post size and reach and for these posts."""
        posts = np.asarray(posts, dtype=float)
        return (self._mount(scanner) == self._key and scanner.visible_range_max <= self.range_max
                and posts.shape == self._posts.shape
                and bool(np.array_equal(posts, self._posts)))

    def mean(self, visibility: Visibility) -> float:
        """Posts in view from the average pose through visibility's window."""
        return visibility.count_visible(self.poses, self._occluders) / len(self.poses)


class _Histogram:
    """Whole counts in bins, and where their cumulative share crosses a level: the
    np.searchsorted(cumsum / total, level) of the bins, with the same divisions, followed from
    one call to the next (each crossing kept with the count below it) instead of summed over
    every bin again: between two scans it moves a bin or two."""

    def __init__(self, bins: int):
        self.counts = [0] * bins
        self._crossings: dict = {}          # (level, side) -> [bin, count below it]

    def add(self, bins) -> None:
        counts = self.counts
        crossings = tuple(self._crossings.values())
        for k in bins:
            counts[k] += 1
            for crossing in crossings:
                if k < crossing[0]:
                    crossing[1] += 1

    def crossing(self, total: int, level: float, side: str) -> int:
        """np.searchsorted(np.cumsum(counts) / total, level, side): how many bins have a
        cumulative share <= level ('right'), or < level ('left')."""
        counts = self.counts
        state = self._crossings.setdefault((level, side), [0, 0])
        k, under = state
        if side == 'right':
            while k > 0 and under / total > level:        # the bin before is not below
                k -= 1
                under -= counts[k]
            while k < len(counts) and (under + counts[k]) / total <= level:
                under += counts[k]
                k += 1
        else:
            while k > 0 and under / total >= level:
                k -= 1
                under -= counts[k]
            while k < len(counts) and (under + counts[k]) / total < level:
                under += counts[k]
                k += 1
        state[0], state[1] = k, under
        return k


class SensorExtent:
    """Where the sensor really reports landmarks, learned from what it reports.

    A sensor reports a landmark only where it can see: every detection, right or wrong,
    post or clutter, lies inside its true field of view and range. So the window (bearing
    from the configured window's centre line, in the sensor frame, and range) that holds the
    detections so far lies inside the true one, grows towards it, and needs no pose. Its
    edges are the `quantile` and 1 - `quantile` of the detections (histograms of 1 deg and
    5 cm), not their extremes, so a few odd detections (a reading next to the sensor, where a
    mount a few centimetres off turns the bearing) do not widen it. The model used for
    negative information ("a post I should see and do not") is the configured one cut down to
    that window: a sensor narrower or shorter than configured (a forward camera given the
    course LiDAR's 240 deg and 5.2 m) then never counts the posts it cannot see against the
    true pose. Until `min_detections` detections have been seen the window is not trusted
    (``learned`` False): the caller counts no post as missed for a tracked pose, and the
    global search keeps the configured model.

    The window moves in steps of `angle_step` [rad] and `range_step` [m] (``observe`` says when
    it did), so the models built on it are rebuilt a bounded number of times."""

    BEARING_BIN = math.radians(1.0)     # [rad]
    RANGE_BIN = 0.05                    # [m]

    def __init__(self, scanner: ScannerModel, min_detections: int, quantile: float = 0.01,
                 angle_step: float = math.radians(3.0), range_step: float = 0.25):
        self.configured = scanner
        self.min_detections = int(min_detections)
        self.quantile = float(quantile)
        self.angle_step, self.range_step = float(angle_step), float(range_step)
        self._centre = 0.5 * (scanner.angle_min + scanner.angle_max)
        self._half = 0.5 * scanner.field_of_view
        self._bearings = _Histogram(int(math.ceil(2.0 * self._half / self.BEARING_BIN)) + 1)
        self._ranges = _Histogram(int(math.ceil(scanner.visible_range_max / self.RANGE_BIN)) + 2)
        self.count = 0
        self._built = None                    # the window the current model was built for
        self._model = scanner

    @property
    def learned(self) -> bool:
        return self.min_detections > 0 and self.count >= self.min_detections

    @property
    def scanner(self) -> ScannerModel:
        """The configured model cut down to the learned window (the configured one until
        the window is learned)."""
        return self._model if self.learned else self.configured

    def window(self) -> tuple:
        """(low, high) bearing from the centre line [rad], (near, far) range [m] of the
        detections' quantiles (NaN before any detection)."""
        if not self.count:
            return (math.nan,) * 4
        q = self.quantile

        def edges(histogram):
            first = histogram.crossing(self.count, q, 'right')
            last = histogram.crossing(self.count, 1.0 - q, 'left')
            return first, min(last, len(histogram.counts) - 1)
        b0, b1 = edges(self._bearings)
        r0, r1 = edges(self._ranges)
        return (-self._half + b0 * self.BEARING_BIN, -self._half + (b1 + 1) * self.BEARING_BIN,
                r0 * self.RANGE_BIN, (r1 + 1) * self.RANGE_BIN)

    def observe(self, detections) -> bool:
        """Take a scan's detections ((M, 2) range [m], bearing [rad] in base_link; non-finite
        rows are skipped). True when the model changed (rebuild what depends on it)."""
        if self.min_detections <= 0:
            return False
        sc = self.configured
        offset_x, offset_y, yaw, centre = sc.laser_x, sc.laser_y, sc.laser_yaw, self._centre
        half, bearing_bin, range_bin = self._half, self.BEARING_BIN, self.RANGE_BIN
        last_b, last_r = len(self._bearings.counts) - 1, len(self._ranges.counts) - 1
        cos, sin, atan2, hypot, isfinite = math.cos, math.sin, math.atan2, math.hypot, \
            math.isfinite
        b_bins, r_bins = [], []
        # A scan holds a few detections: Python floats, row by row (this runs on every scan).
        # Each into the sensor frame (the mount), then its bearing from the centre line; the
        # bins as a float -> int cast (towards zero; both quotients are >= 0), clipped.
        for r, b in np.asarray(detections, dtype=float).reshape(-1, 2).tolist():
            if not (isfinite(r) and isfinite(b) and r > 0.0):
                continue
            px, py = r * cos(b) - offset_x, r * sin(b) - offset_y
            rel = (atan2(py, px) - yaw - centre + math.pi) % TWO_PI - math.pi
            if abs(rel) <= half:
                k = int((rel + half) / bearing_bin)
                b_bins.append(k if k < last_b else last_b)
                k = int(hypot(px, py) / range_bin)
                r_bins.append(k if k < last_r else last_r)
        if not b_bins:
            return False
        was_learned = self.learned
        self.count += len(b_bins)
        self._bearings.add(b_bins)
        self._ranges.add(r_bins)
        if not self.learned:
            return False
        low, high, near, far = self.window()
        # The window in whole steps, outwards.
        a, step = self.angle_step, self.range_step
        window = (math.floor(low / a), math.ceil(high / a), math.floor(near / step),
                  math.ceil(far / step))
        if was_learned and window == self._built:
            return False
        self._built = window
        low = max(-self._half, window[0] * a)
        high = min(self._half, max(window[1] * a, low + 1e-3))
        far = min(sc.visible_range_max, max(window[3] * step, sc.visible_range_min + 2e-3))
        near = min(max(sc.visible_range_min, window[2] * step), far - 1e-3)
        self._model = dataclasses.replace(
            sc, angle_min=self._centre + low, angle_max=self._centre + high,
            visible_range_min=near, visible_range_max=far)
        return True
