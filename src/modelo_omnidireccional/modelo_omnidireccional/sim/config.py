"""Configuration of a simulated experiment: the world, the sensors, the faults, the seed.

All classes are frozen dataclasses validated on construction (ConfigError naming the
field); sequences are normalised to tuples of floats so configurations compare with ==.
Angles are in radians here (world files write degrees, see world.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.geometry import wrap_angle
from ..core.kinematics import MecanumGeometry
from ..core import validation as chk
from .landmarks import LandmarkSensorConfig
from .lidar import LidarConfig
from .motors import MotorConfig
from .slip import SlipConfig

# 16 posts (0.1 m) on a jittered ring 1.07-1.7 m outside the seed's square (corners ±2 m),
# irregular on purpose so that no rotation or mirror of the map matches itself (a symmetric
# layout would make a kidnapped robot's position ambiguous). From every waypoint of the
# square facing outwards the scanner sees >= 6 of them with >= 3 beams each, >= 4 from
# poses perturbed by ±0.5 m and ±0.5 rad (test_world.py proves it).
DEFAULT_POSTS = (
    (3.10, -2.57), (3.26, -1.14), (3.30, 1.36), (3.65, 2.70),
    (2.14, 3.62), (0.24, 3.70), (-1.08, 3.18), (-2.77, 3.01),
    (-3.38, 2.00), (-3.58, 1.08), (-3.47, -1.30), (-3.48, -2.61),
    (-2.58, -3.64), (-1.07, -3.48), (1.31, -3.58), (3.07, -3.57),
)
DEFAULT_POST_DIAMETER = 0.1   # [m]
# map -> odom, i.e. the start pose of base_link in map (the course scene's).
DEFAULT_INITIAL_POSE = (-2.0, 2.0, math.pi / 2.0)


def _rows(name: str, value, width: int, what: str) -> tuple:
    """Validate a sequence of fixed-width rows of finite numbers; return tuple of tuples."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise chk.FieldError(name, f'must be a list of {what}, got {type(value).__name__}')
    rows = []
    for index, row in enumerate(value):
        if isinstance(row, np.ndarray):
            row = row.tolist()
        if not isinstance(row, (list, tuple)) or len(row) != width:
            raise chk.FieldError(name, f'item {index} must be {what} ({width} numbers), '
                                       f'got {row!r}')
        rows.append(tuple(chk.number(f'{name}[{index}]', v) for v in row))
    return tuple(rows)


def _pose(name: str, value) -> tuple:
    (row,) = _rows(name, [value], 3, '(x, y, yaw)')
    return row


@dataclass(frozen=True)
class World:
    """Static geometry in map [m]: landmark posts, other cylinders, wall segments."""

    posts: tuple = DEFAULT_POSTS                 # ((x, y), ...) post centres
    post_diameters: tuple | None = None          # one per post [m]; None = all 0.1 m
    cylinders: tuple = ()                        # ((x, y, diameter), ...) distractors
    walls: tuple = ()                            # ((x1, y1, x2, y2), ...) segments

    def __post_init__(self):
        posts = _rows('posts', self.posts, 2, '[x, y]')
        chk.set_field(self, 'posts', posts)
        diameters = self.post_diameters
        if diameters is None:
            diameters = (DEFAULT_POST_DIAMETER,) * len(posts)
        if isinstance(diameters, np.ndarray):
            diameters = diameters.tolist()
        if not isinstance(diameters, (list, tuple)) or len(diameters) != len(posts):
            raise chk.FieldError('post_diameters', f'must give one diameter per post '
                                                   f'({len(posts)}), got {diameters!r}')
        chk.set_field(self, 'post_diameters', tuple(
            chk.number(f'post_diameters[{i}]', d, minimum=0.0, strict=True)
            for i, d in enumerate(diameters)))
        cylinders = _rows('cylinders', self.cylinders, 3, '[x, y, diameter]')
        for index, (_, _, diameter) in enumerate(cylinders):
            if not diameter > 0.0:
                raise chk.FieldError(f'cylinders[{index}]', f'diameter must be > 0, '
                                                            f'got {diameter!r}')
        chk.set_field(self, 'cylinders', cylinders)
        walls = _rows('walls', self.walls, 4, '[x1, y1, x2, y2]')
        for index, (x1, y1, x2, y2) in enumerate(walls):
            if x1 == x2 and y1 == y2:
                raise chk.FieldError(f'walls[{index}]', 'has zero length (both ends equal)')
        chk.set_field(self, 'walls', walls)

    @property
    def post_array(self) -> np.ndarray:
        """(N, 2) post centres in map [m]."""
        return np.array(self.posts, dtype=float).reshape(-1, 2)

    def circles(self) -> np.ndarray:
        """(N + M, 3) rows (cx, cy, radius) [m]: the posts first, then the cylinders."""
        posts = np.column_stack([self.post_array, 0.5 * np.array(self.post_diameters)])
        others = np.array(self.cylinders, dtype=float).reshape(-1, 3) * [1.0, 1.0, 0.5]
        return np.vstack([posts.reshape(-1, 3), others])

    def segments(self) -> np.ndarray:
        """(K, 4) wall segments (x1, y1, x2, y2) [m]."""
        return np.array(self.walls, dtype=float).reshape(-1, 4)


@dataclass(frozen=True)
class EncoderConfig:
    """Absolute wheel encoders; the resolution is MecanumGeometry.ticks_per_revolution."""

    rate: float = 20.0     # readings per second [Hz]; stamps are exactly k / rate

    def __post_init__(self):
        chk.set_field(self, 'rate', chk.number('rate', self.rate, minimum=0.0, strict=True))


@dataclass(frozen=True)
class EncoderGlitch:
    """At the first encoder reading stamped at or after ``time``, add ``offset`` ticks to one
    wheel: in that reading only (a corrupted message) or, if ``permanent``, in it and every
    later one (a counter jump that stays)."""

    time: float            # [s] sim time
    wheel: int             # 0 FL, 1 FR, 2 RL, 3 RR
    offset: int            # [ticks]
    permanent: bool = False

    def __post_init__(self):
        chk.set_field(self, 'time', chk.number('time', self.time, minimum=0.0))
        chk.set_field(self, 'wheel', chk.integer('wheel', self.wheel, minimum=0, maximum=3))
        chk.set_field(self, 'offset', chk.integer('offset', self.offset))
        chk.set_field(self, 'permanent', chk.boolean('permanent', self.permanent))


@dataclass(frozen=True)
class Kick:
    """At the first physics step ending at or after ``time``, displace the true pose by
    (dx, dy) in map and dyaw, without the wheels turning: encoders do not see it."""

    time: float            # [s] sim time
    dx: float = 0.0        # [m] along map x
    dy: float = 0.0        # [m] along map y
    dyaw: float = 0.0      # [rad]

    def __post_init__(self):
        chk.set_field(self, 'time', chk.number('time', self.time, minimum=0.0))
        for name in ('dx', 'dy', 'dyaw'):
            chk.set_field(self, name, chk.number(name, getattr(self, name)))


def _intervals(name: str, value) -> tuple:
    intervals = _rows(name, value, 2, '[t_start, t_end]')
    for index, (start, end) in enumerate(intervals):
        if end < start:
            raise chk.FieldError(f'{name}[{index}]', f'ends before it starts: {[start, end]}')
    return intervals


def _events(name: str, value, kind) -> tuple:
    if isinstance(value, kind):
        value = (value,)
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, kind) for v in value):
        raise chk.FieldError(name, f'must be a list of {kind.__name__}, got {value!r}')
    return tuple(sorted(value, key=lambda event: event.time))


@dataclass(frozen=True)
class FaultConfig:
    """Fault knobs for experiments; the defaults inject nothing.

    Intervals are closed, in sim time [s], and apply to measurement stamps. Fractions
    are per-beam probabilities drawn independently every scan (NaN wins over spurious)."""

    scan_dropouts: tuple = ()         # ((t_start, t_end), ...): no scan stamped inside
    nan_fraction: float = 0.0         # probability a beam reads NaN
    spurious_fraction: float = 0.0    # probability a beam reads a random short range
    spurious_max_range: float = 1.0   # spurious ranges are uniform in [range_min, this] [m]
    lidar_latency: float = 0.0        # [s] from a scan's stamp to its delivery
    encoder_dropouts: tuple = ()      # ((t_start, t_end), ...): no encoder reading inside
    encoder_glitches: tuple = ()      # (EncoderGlitch, ...)
    kicks: tuple = ()                 # (Kick, ...)

    def __post_init__(self):
        chk.set_field(self, 'scan_dropouts', _intervals('scan_dropouts', self.scan_dropouts))
        chk.set_field(self, 'encoder_dropouts',
                      _intervals('encoder_dropouts', self.encoder_dropouts))
        for name in ('nan_fraction', 'spurious_fraction'):
            chk.set_field(self, name, chk.number(name, getattr(self, name), minimum=0.0,
                                                 maximum=1.0))
        chk.set_field(self, 'spurious_max_range', chk.number(
            'spurious_max_range', self.spurious_max_range, minimum=0.0, strict=True))
        chk.set_field(self, 'lidar_latency', chk.number('lidar_latency', self.lidar_latency,
                                                        minimum=0.0))
        chk.set_field(self, 'encoder_glitches',
                      _events('encoder_glitches', self.encoder_glitches, EncoderGlitch))
        chk.set_field(self, 'kicks', _events('kicks', self.kicks, Kick))


def _steps_per(name: str, physics_rate: float, rate: float) -> int:
    ratio = physics_rate / rate
    steps = round(ratio)
    # Sensor samples must fall on physics steps so their stamps are exact.
    if steps < 1 or abs(ratio - steps) > 1e-9 * ratio:
        raise chk.FieldError('physics_rate', f'must be a whole multiple of {name} '
                                             f'({rate:g} Hz), got {physics_rate!r}')
    return steps


def check_faults_against_lidar(faults: FaultConfig, lidar: LidarConfig) -> None:
    """Spurious returns must be readings the scanner could give."""
    if faults.spurious_fraction > 0.0 and not (
            lidar.range_min < faults.spurious_max_range <= lidar.range_max):
        raise chk.FieldError('spurious_max_range', f'must lie in (lidar.range_min, '
                             f'lidar.range_max], got {faults.spurious_max_range!r}')


@dataclass(frozen=True)
class SimConfig:
    """Everything a Simulator needs; the defaults are the course scene's (default.yaml)."""

    world: World = field(default_factory=World)
    initial_pose: tuple = DEFAULT_INITIAL_POSE   # map -> odom = start pose in map (x, y, yaw)
    geometry: MecanumGeometry = field(default_factory=MecanumGeometry)
    motors: MotorConfig = field(default_factory=MotorConfig)
    slip: SlipConfig = field(default_factory=SlipConfig)
    encoders: EncoderConfig = field(default_factory=EncoderConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    # A range/bearing landmark sensor (disabled: the course scene has only the LiDAR).
    landmark_sensor: LandmarkSensorConfig = field(default_factory=LandmarkSensorConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    physics_rate: float = 200.0   # [Hz]; a whole multiple of the encoder and LiDAR rates
    seed: int = 0                 # default seed of the random streams

    def __post_init__(self):
        for name, kind in (('world', World), ('geometry', MecanumGeometry),
                           ('motors', MotorConfig), ('slip', SlipConfig),
                           ('encoders', EncoderConfig), ('lidar', LidarConfig),
                           ('landmark_sensor', LandmarkSensorConfig),
                           ('faults', FaultConfig)):
            if not isinstance(getattr(self, name), kind):
                raise chk.FieldError(name, f'must be a {kind.__name__}, '
                                           f'got {type(getattr(self, name)).__name__}')
        x, y, yaw = _pose('initial_pose', self.initial_pose)
        if not -math.pi < yaw <= math.pi:
            yaw = wrap_angle(yaw)
        chk.set_field(self, 'initial_pose', (x, y, yaw))
        chk.set_field(self, 'physics_rate', chk.number('physics_rate', self.physics_rate,
                                                       minimum=0.0, strict=True))
        chk.set_field(self, 'seed', chk.integer('seed', self.seed, minimum=0))
        _steps_per('encoders.rate', self.physics_rate, self.encoders.rate)
        _steps_per('lidar.rate', self.physics_rate, self.lidar.rate)
        _steps_per('landmark_sensor.rate', self.physics_rate, self.landmark_sensor.rate)
        check_faults_against_lidar(self.faults, self.lidar)

    @property
    def dt(self) -> float:
        """Physics step [s]."""
        return 1.0 / self.physics_rate

    @property
    def steps_per_encoder(self) -> int:
        return _steps_per('encoders.rate', self.physics_rate, self.encoders.rate)

    @property
    def steps_per_scan(self) -> int:
        return _steps_per('lidar.rate', self.physics_rate, self.lidar.rate)

    @property
    def steps_per_landmark_scan(self) -> int:
        return _steps_per('landmark_sensor.rate', self.physics_rate, self.landmark_sensor.rate)
