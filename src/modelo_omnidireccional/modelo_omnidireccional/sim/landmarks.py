"""A landmark sensor: range/bearing detections of post-like objects, reported in base_link.

What a camera with a landmark detector, or a radar with a tracker, gives a robot: per scan
a list of (range [m], bearing [rad]) of the objects it recognises, relative to base_link (the
content of robmovil_msgs/LandmarkArray on /landmarks). No ray casting and no detector: the
sensor decides which objects it sees and how wrongly it reports them.

Per scan, for every post-like object (the world's posts, then its cylinders: a sensor cannot
tell an unmapped post-like object from a post):
  1. visible: its centre lies in the sensor's field of view (angle_min..angle_max, sensor
     frame, mounted at (mount_x, mount_y, mount_yaw) in base_link) and range_min..range_max
     from the sensor; with ``occlusion``, not hidden: its centre's bearing is not inside the
     angular extent (asin(radius / distance)) of a nearer object. Walls never occlude.
  2. detected with probability ``detection_probability``;
  3. an outlier with probability ``outlier_probability``: the detection of a real object
     reported far off; one third of them get a range drawn uniformly in [range_min,
     range_max], one third a bearing uniform in the field of view, one third both (sensor
     frame); truth index -1;
  4. otherwise the true range and bearing from base_link's origin plus Gaussian noise
     (``range_std`` [m], ``bearing_std`` [rad]), added in base_link, so the noise a filter
     should assume in base_link is exactly this one whatever the mount.
Then Poisson(``false_per_scan``) false landmarks, uniform in bearing over the field of view
and uniform in range over [range_min, range_max] (sensor frame); truth index -1.
Detections are reported in increasing base_link bearing. Each keeps its truth: the index
of the world post it came from, -1 for a false landmark or an outlier, -2 for a cylinder
(an unmapped object).

Randomness: one draw per scan from the simulator's landmark stream seeds a generator for
that scan, so a scan's draws never shift another's (a run is a function of its seed, and
switching, say, outliers on leaves the other scans' noise as it was).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import validation as chk
from ..core.geometry import compose, wrap_angle

FALSE = -1       # truth index of a false landmark or an outlier
UNMAPPED = -2    # truth index of a detected post-like object that is not a world post


@dataclass(frozen=True)
class LandmarkSensorConfig:
    """A range/bearing landmark sensor; disabled by default (the course scene has none).
    The defaults when enabled: a forward camera-like sensor."""

    enabled: bool = False
    mount_x: float = 0.2                     # base_link -> sensor [m]
    mount_y: float = 0.0                     # [m]
    mount_yaw: float = 0.0                   # [rad]
    angle_min: float = -0.6                  # field of view, sensor frame [rad]
    angle_max: float = 0.6                   # [rad]
    range_min: float = 0.1                   # [m] from the sensor
    range_max: float = 8.0                   # [m]
    rate: float = 10.0                       # scans per second [Hz]
    range_std: float = 0.15                  # Gaussian range noise sigma [m] (base_link)
    bearing_std: float = 0.013               # Gaussian bearing noise sigma [rad] (base_link)
    detection_probability: float = 0.7       # per visible object and scan [-]
    outlier_probability: float = 0.03        # per detection [-]
    false_per_scan: float = 0.05             # expected false landmarks per scan (Poisson) [-]
    occlusion: bool = False                  # nearer objects hide the ones behind them

    def __post_init__(self):
        for name in ('enabled', 'occlusion'):
            chk.set_field(self, name, chk.boolean(name, getattr(self, name)))
        chk.sensor_mount_and_field_of_view(self)
        chk.set_field(self, 'range_min', chk.number('range_min', self.range_min, minimum=0.0))
        chk.set_field(self, 'range_max', chk.number('range_max', self.range_max,
                                                    minimum=self.range_min, strict=True))
        chk.set_field(self, 'rate', chk.number('rate', self.rate, minimum=0.0, strict=True))
        for name in ('range_std', 'bearing_std', 'false_per_scan'):
            chk.set_field(self, name, chk.number(name, getattr(self, name), minimum=0.0))
        for name in ('detection_probability', 'outlier_probability'):
            chk.set_field(self, name, chk.number(name, getattr(self, name), minimum=0.0,
                                                 maximum=1.0))

    @property
    def mount(self) -> np.ndarray:
        """Sensor pose in base_link (x [m], y [m], yaw [rad])."""
        return np.array([self.mount_x, self.mount_y, self.mount_yaw])


@dataclass(frozen=True, eq=False)
class LandmarkScan:
    """One scan of the landmark sensor: M detections in base_link."""

    stamp: float            # [s] sim time of the measurement (exactly k / rate)
    ranges: np.ndarray      # (M,) [m] from base_link's origin
    bearings: np.ndarray    # (M,) [rad] in base_link, in (-pi, pi], increasing
    truth: np.ndarray       # (M,) int: world post index, FALSE (-1) or UNMAPPED (-2)

    @property
    def detections(self) -> np.ndarray:
        """(M, 2) of (range [m], bearing [rad])."""
        return np.column_stack([self.ranges, self.bearings]).reshape(-1, 2)


def visible(config: LandmarkSensorConfig, pose_map, circles) -> np.ndarray:
    """(K,) bool: which of the circles (K, 3) of (cx, cy, radius) [m] in map the sensor of a
    robot at pose_map (x, y, yaw) sees (field of view, range, and occlusion if enabled)."""
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    sx, sy, syaw = compose(tuple(float(v) for v in pose_map), config.mount)
    dx, dy = circles[:, 0] - sx, circles[:, 1] - sy
    distance = np.hypot(dx, dy)
    bearing = wrap_angle(np.arctan2(dy, dx) - syaw)
    seen = (distance >= config.range_min) & (distance <= config.range_max) \
        & (bearing >= config.angle_min) & (bearing <= config.angle_max)
    if config.occlusion and seen.any():
        radius = circles[:, 2]
        extent = np.arcsin(np.clip(radius / np.maximum(distance, 1e-12), 0.0, 1.0))
        hidden = np.zeros(len(circles), dtype=bool)
        for j in np.flatnonzero(seen):
            nearer = distance < distance[j]
            gap = np.abs(wrap_angle(bearing - bearing[j]))
            hidden[j] = bool(np.any(nearer & (gap < extent)))
        seen &= ~hidden
    return seen


def measure(config: LandmarkSensorConfig, pose_map, circles, truth_index, stamp: float,
            rng: np.random.Generator) -> LandmarkScan:
    """One scan from a robot at pose_map, seeing circles (K, 3) whose truth indices are
    truth_index (K,); rng is this scan's own generator (see the module doc)."""
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    truth_index = np.asarray(truth_index, dtype=int).reshape(-1)
    count = len(circles)
    # Fixed draws per object (whatever is visible): keeps a scan's draws aligned.
    detect, outlier, mode = rng.random((3, count))
    noise = rng.standard_normal((2, count))
    wild = rng.random((2, count))
    pose = tuple(float(v) for v in pose_map)
    sensor = compose(pose, config.mount)
    seen = visible(config, pose, circles) & (detect < config.detection_probability)
    ranges, bearings, truth = [], [], []
    x, y, yaw = pose
    for k in np.flatnonzero(seen):
        if outlier[k] < config.outlier_probability:
            # Where the object is, in the sensor frame, then replaced in part or whole.
            dx, dy = circles[k, 0] - sensor[0], circles[k, 1] - sensor[1]
            r_s = math.hypot(dx, dy)
            b_s = wrap_angle(math.atan2(dy, dx) - sensor[2])
            if mode[k] < 2.0 / 3.0:
                r_s = config.range_min + wild[0, k] * (config.range_max - config.range_min)
            if mode[k] >= 1.0 / 3.0:
                b_s = config.angle_min + wild[1, k] * (config.angle_max - config.angle_min)
            r, b = _to_base(config, r_s, b_s)
            ranges.append(r)
            bearings.append(b)
            truth.append(FALSE)
            continue
        dx, dy = circles[k, 0] - x, circles[k, 1] - y
        ranges.append(math.hypot(dx, dy) + config.range_std * noise[0, k])
        bearings.append(wrap_angle(math.atan2(dy, dx) - yaw + config.bearing_std * noise[1, k]))
        truth.append(int(truth_index[k]))
    for _ in range(int(rng.poisson(config.false_per_scan))):
        r_s = rng.uniform(config.range_min, config.range_max)
        b_s = rng.uniform(config.angle_min, config.angle_max)
        r, b = _to_base(config, r_s, b_s)
        ranges.append(r)
        bearings.append(b)
        truth.append(FALSE)
    ranges, bearings = np.array(ranges, dtype=float), np.array(bearings, dtype=float)
    truth = np.array(truth, dtype=int)
    # A noisy range can go below zero only with absurd noise; keep the reading positive.
    ranges = np.abs(ranges)
    order = np.argsort(bearings, kind='stable')
    return LandmarkScan(stamp=float(stamp), ranges=ranges[order], bearings=bearings[order],
                        truth=truth[order])


def _to_base(config: LandmarkSensorConfig, r_s: float, b_s: float) -> tuple:
    """(range, bearing) in base_link of a point at (r_s, b_s) in the sensor frame."""
    px, py, _ = compose((config.mount_x, config.mount_y, config.mount_yaw),
                        (r_s * math.cos(b_s), r_s * math.sin(b_s), 0.0))
    return math.hypot(px, py), math.atan2(py, px)
