"""The simulator: fixed-step physics of the Mecanum platform and its sensors.

Per physics step [t_n, t_n+1] (dt = 1 / physics_rate):
  1. each wheel motor tracks its command (motors.py); the true wheel angles advance;
  2. the body moves by the slipped forward kinematics of the wheel angle increments
     (slip.py), integrated exactly on SE(2) (constant body twist over the step);
  3. kicks due by t_n+1 displace the true pose (the wheels do not see them);
  4. encoder readings (every steps_per_encoder steps) and scans (every steps_per_scan
     steps) are taken at t_n+1, with stamps k / rate exactly; a scan is delivered in the
     StepOutput of the first step at or after stamp + lidar_latency;
  5. with the landmark sensor enabled (landmarks.py), its scans (every
     steps_per_landmark_scan steps) are taken at t_n+1 too, stamp k / rate, no latency.

Determinism: everything is a function of (config, seed, command sequence). The random
numbers come from four independent streams spawned from the seed (slip, range noise,
scan faults, the landmark sensor; the first three are those of a simulator without the
landmark sensor, so adding it changes nothing else), and each stream draws the same amount every step or scan whatever happens,
so switching a fault on or off never changes the robot's trajectory or the range noise.

Frames: map (world), odom (fixed: map -> odom = the start pose, so the robot starts at
odom (0, 0, 0)), base_link (robot), laser (mounted on base_link).
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Iterator

import numpy as np

from ..core.errors import ConfigError
from ..core.geometry import between, compose, exact_step, wrap_angle
from ..core import validation as chk
from .config import FaultConfig, Kick, EncoderGlitch, SimConfig, check_faults_against_lidar
from .landmarks import LandmarkScan, UNMAPPED, measure as measure_landmarks
from .lidar import Scan, cast_rays, measured_ranges
from .motors import WheelMotors
from .slip import SlipModel

_TIME_TOLERANCE = 1e-9   # [s] for comparing event times with step times
_INT32_SPAN = 2 ** 32


@dataclass(frozen=True, eq=False)
class EncoderReading:
    """Absolute encoder counts at one instant (robmovil_msgs/MultiEncoderTicks)."""

    stamp: float           # [s] sim time, exactly k / encoder rate
    ticks: np.ndarray      # (4,) int32, FL, FR, RL, RR


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """True state at the end of a physics step."""

    stamp: float               # [s] sim time
    pose_map: np.ndarray       # (x [m], y [m], yaw [rad]) of base_link in map
    pose_odom: np.ndarray      # base_link in odom = between(map->odom, pose_map): base_link_gt
    twist_body: np.ndarray     # (vx [m/s], vy [m/s], wz [rad/s]) in base_link, see below
    wheel_speeds: np.ndarray   # (4,) actual wheel speeds [rad/s]
    wheel_angles: np.ndarray   # (4,) true wheel angles [rad] (0 at start)

    # twist_body is the systematic part, scales * FK(wheel_speeds): the random slip is a
    # Wiener process, which has no velocity; it is in the poses, not in the twist.


@dataclass(frozen=True, eq=False)
class StepOutput:
    """What one physics step produced; encoders and scan are None when none is due."""

    time: float                          # [s] sim time at the end of the step
    ground_truth: GroundTruth
    encoders: EncoderReading | None = None
    scan: Scan | None = None
    landmarks: LandmarkScan | None = None   # the landmark sensor's scan, when one is due


@dataclass(frozen=True)
class CommandResult:
    """Outcome of a run-time request: rejected requests leave the state unchanged."""

    accepted: bool
    reason: str = ''


def angles_to_ticks(angles, radians_per_tick: float) -> np.ndarray:
    """Absolute encoder ticks of wheel angles [rad]: floor(angle / (2 pi / ticks_per_rev)),
    wrapped to int32 like a hardware counter."""
    return wrap_int32(_tick_counts(angles, radians_per_tick))


def _tick_counts(angles, radians_per_tick: float) -> np.ndarray:
    return np.floor(np.asarray(angles, dtype=float) / radians_per_tick).astype(np.int64)


def wrap_int32(counts) -> np.ndarray:
    """Two's-complement wrap of integer counts into int32."""
    counts = np.asarray(counts, dtype=np.int64)
    return ((counts + 2 ** 31) % _INT32_SPAN - 2 ** 31).astype(np.int32)


def _forward_values(rows, wheels) -> tuple:
    """T+ @ wheels in Python floats (per physics step: numpy's overhead on a 3x4 product
    costs more than the arithmetic). Each row is summed as (w0 + w2) + (w1 + w3), the
    pairing numpy's matmul uses for this product on our platform, so the result is
    bit-identical to the array form (elsewhere it could differ by one rounding)."""
    w0, w1, w2, w3 = wheels
    (x0, x1, x2, x3), (y0, y1, y2, y3), (z0, z1, z2, z3) = rows
    return ((x0 * w0 + x2 * w2) + (x1 * w1 + x3 * w3),
            (y0 * w0 + y2 * w2) + (y1 * w1 + y3 * w3),
            (z0 * w0 + z2 * w2) + (z1 * w1 + z3 * w3))


def _in_intervals(t: float, intervals) -> bool:
    return any(start - _TIME_TOLERANCE <= t <= end + _TIME_TOLERANCE for start, end in intervals)


class Simulator:
    """Fixed-step simulator of the course scene (see the module docstring).

    Typical use by a node: ``set_wheel_command`` from each wheel's cmd_vel callback, then
    ``step()`` at the physics rate (real time or faster) and publish what it returns."""

    def __init__(self, config: SimConfig | None = None, seed: int | None = None):
        config = SimConfig() if config is None else config
        if not isinstance(config, SimConfig):
            raise ConfigError(f'config must be a SimConfig, got {type(config).__name__}')
        self._config = config
        self._seed = config.seed if seed is None else chk.integer('seed', seed, minimum=0)
        # spawn(4)'s first three children are spawn(3)'s: the streams of the other sensors
        # are those of a simulator without the landmark sensor.
        slip_seed, noise_seed, fault_seed, landmark_seed = \
            np.random.SeedSequence(self._seed).spawn(4)
        self._slip_rng = np.random.default_rng(slip_seed)
        self._noise_rng = np.random.default_rng(noise_seed)
        self._fault_rng = np.random.default_rng(fault_seed)
        self._landmark_rng = np.random.default_rng(landmark_seed)

        self._dt = config.dt
        self._physics_rate = config.physics_rate
        self._steps = 0
        self._steps_per_encoder = config.steps_per_encoder
        self._steps_per_scan = config.steps_per_scan
        self._motors = WheelMotors(config.motors, self._dt)
        self._forward = config.geometry.forward_matrix
        self._forward_rows = tuple(tuple(row) for row in self._forward.tolist())
        self._radians_per_tick = config.geometry.radians_per_tick
        self._slip = SlipModel(config.slip, self._dt)
        self._slip_scales = tuple(self._slip.scales.tolist())
        self._moving_threshold = config.slip.moving_threshold
        self._map_to_odom = np.array(config.initial_pose, dtype=float)
        self._odom_origin = tuple(config.initial_pose)
        self._pose = tuple(float(v) for v in config.initial_pose)
        self._circles = config.world.circles()
        self._segments = config.world.segments()
        self._static_segments = self._segments
        self._beam_angles = config.lidar.beam_angles()
        # The landmark sensor's objects: the posts (truth: their index), then the cylinders
        # (post-like objects that are not posts: UNMAPPED).
        posts = config.world.post_array
        self._landmark_truth = np.concatenate([
            np.arange(len(posts)), np.full(len(config.world.cylinders), UNMAPPED)]).astype(int)
        self._steps_per_landmark_scan = config.steps_per_landmark_scan
        self._landmark_scan: LandmarkScan | None = None
        self._encoder_offsets = np.zeros(4, dtype=np.int64)   # permanent glitches [ticks]
        self._pending_scans: deque[tuple[float, Scan]] = deque()
        self._processed_until = -math.inf     # events up to this time have been handled
        self._faults = config.faults
        self._pending_kicks: list[Kick] = list(config.faults.kicks)
        self._pending_glitches: list[EncoderGlitch] = list(config.faults.encoder_glitches)

    # ---------------------------------------------------------------- properties
    @property
    def config(self) -> SimConfig:
        return self._config

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def dt(self) -> float:
        """Physics step [s]."""
        return self._dt

    @property
    def step_count(self) -> int:
        return self._steps

    @property
    def time(self) -> float:
        """Sim time [s] = step_count / physics_rate (exact rational, correctly rounded)."""
        return self._steps / self._physics_rate

    @property
    def pose(self) -> np.ndarray:
        """True pose of base_link in map (x [m], y [m], yaw [rad])."""
        return np.array(self._pose)

    @property
    def pose_odom(self) -> np.ndarray:
        """True pose of base_link in odom (base_link_gt): between(map_to_odom, pose)."""
        return between(self._odom_origin, self._pose)

    @property
    def map_to_odom(self) -> np.ndarray:
        """Constant map -> odom transform (x, y, yaw): the robot's start pose in map."""
        return self._map_to_odom.copy()

    @property
    def laser_pose(self) -> np.ndarray:
        """Laser pose in base_link (x [m], y [m], yaw [rad]): base_link -> front_laser."""
        return self._config.lidar.mount

    @property
    def posts(self) -> np.ndarray:
        """(N, 2) landmark post centres in map [m]."""
        return self._config.world.post_array

    @property
    def post_diameters(self) -> np.ndarray:
        """(N,) post diameters [m]."""
        return np.array(self._config.world.post_diameters)

    @property
    def wheel_speeds(self) -> np.ndarray:
        """(4,) actual wheel speeds [rad/s]."""
        return self._motors.speeds   # a fresh array

    @property
    def wheel_angles(self) -> np.ndarray:
        """(4,) true wheel angles [rad]."""
        return self._motors.angles   # a fresh array

    @property
    def faults(self) -> FaultConfig:
        return self._faults

    @property
    def landmarks(self) -> LandmarkScan | None:
        """The landmark sensor's scan taken at the end of the last step (None if none was)."""
        return self._landmark_scan

    # ---------------------------------------------------------------- run-time inputs
    def set_wheel_commands(self, speeds, stamp: float | None = None) -> CommandResult:
        """Command all four wheels [rad/s] (FL, FR, RL, RR), stamped in sim time [s].

        The stamp (default: now) starts the command timeout; a stamp in the future is
        taken as now, so a command cannot outlive the watchdog. Non-finite values or a
        wrong length are rejected and the previous commands stay in force."""
        if isinstance(speeds, np.ndarray) and speeds.dtype.kind == 'f' and speeds.shape == (4,):
            # A float array (every control tick of offline.pipeline): the same checks and the
            # same stored values in Python floats, without _command's array calls.
            values = speeds.tolist()
            if not all(map(math.isfinite, values)):
                return CommandResult(False, 'non-finite wheel speed')
            return self._command_values(values, stamp)
        speeds = np.asarray(speeds, dtype=float) if _is_numeric(speeds) else None
        if speeds is None or speeds.shape != (4,):
            return CommandResult(False, 'need 4 wheel speeds (FL, FR, RL, RR)')
        return self._command(slice(None), speeds, stamp)

    def set_wheel_command(self, wheel: int, speed: float, stamp: float | None = None
                          ) -> CommandResult:
        """Command one wheel (0 FL, 1 FR, 2 RL, 3 RR) [rad/s]: one cmd_vel topic each."""
        if isinstance(wheel, bool) or not isinstance(wheel, (int, np.integer)) \
                or not 0 <= wheel <= 3:
            return CommandResult(False, f'wheel must be 0..3, got {wheel!r}')
        if not chk.is_number(speed) and not isinstance(speed, np.floating):
            return CommandResult(False, f'speed must be a number, got {speed!r}')
        return self._command(int(wheel), np.array([float(speed)]), stamp)

    def _command_values(self, values: list, stamp) -> CommandResult:
        """_command for all four wheels given as finite Python floats."""
        def store(stamp):
            for wheel, value in enumerate(values):
                self._motors.set_command(wheel, value, stamp)
        return self._stamped_command(store, stamp)

    def _command(self, wheel, speeds: np.ndarray, stamp) -> CommandResult:
        if not np.all(np.isfinite(speeds)):
            return CommandResult(False, 'non-finite wheel speed')
        return self._stamped_command(lambda stamp: self._motors.set_command(
            wheel, speeds if isinstance(wheel, slice) else speeds[0], stamp), stamp)

    def _stamped_command(self, store, stamp) -> CommandResult:
        """Check the stamp (default now, clamped to now) and store(stamp) the command."""
        now = self.time
        if stamp is None:
            stamp = now
        elif not (chk.is_number(stamp) or isinstance(stamp, np.floating)) \
                or not math.isfinite(stamp):
            return CommandResult(False, f'non-finite stamp {stamp!r}')
        stamp = min(float(stamp), now)
        store(stamp)
        if now - stamp > self._config.motors.command_timeout:
            return CommandResult(True, 'stale: older than command_timeout, acts as zero')
        return CommandResult(True)

    def set_obstacles(self, segments) -> None:
        """Segments (K, 4) (x1, y1, x2, y2) [m] in map that the LiDAR sees besides the world's
        walls until the next call: the bodies of other robots (fleet.py). An empty array:
        the world alone."""
        extra = np.asarray(segments, dtype=float).reshape(-1, 4)
        if not np.isfinite(extra).all():
            raise ConfigError('obstacle segments must be finite')
        self._segments = (np.vstack((self._static_segments, extra)) if len(extra)
                          else self._static_segments)

    def kick(self, dx: float, dy: float, dyaw: float) -> CommandResult:
        """Displace the true pose now by (dx, dy) [m] in map and dyaw [rad]."""
        values = (dx, dy, dyaw)
        if not all(chk.is_number(v) or isinstance(v, np.floating) for v in values) \
                or not all(math.isfinite(v) for v in values):
            return CommandResult(False, f'kick must be finite numbers, got {values!r}')
        self._apply_kick(float(dx), float(dy), float(dyaw))
        return CommandResult(True)

    def inject_encoder_glitch(self, wheel: int, offset: int, permanent: bool = False
                              ) -> CommandResult:
        """Glitch the next published encoder reading (see EncoderGlitch)."""
        try:
            glitch = EncoderGlitch(time=max(self.time, 0.0), wheel=wheel, offset=offset,
                                   permanent=permanent)
        except ConfigError as error:
            return CommandResult(False, str(error))
        bisect.insort(self._pending_glitches, glitch, key=lambda g: g.time)
        return CommandResult(True)

    def set_faults(self, faults: FaultConfig) -> None:
        """Replace the fault knobs now. Kicks and glitches of the new set timed at or before
        the last completed step are ignored (use kick() / inject_encoder_glitch() for
        immediate ones); scans already measured keep their delivery time. Raises
        ConfigError if the faults do not fit the LiDAR (a configuration call, not a hot
        path)."""
        if not isinstance(faults, FaultConfig):
            raise ConfigError(f'faults must be a FaultConfig, got {type(faults).__name__}')
        check_faults_against_lidar(faults, self._config.lidar)
        self._faults = faults
        self._pending_kicks = [k for k in faults.kicks
                               if k.time > self._processed_until + _TIME_TOLERANCE]
        self._pending_glitches = [g for g in faults.encoder_glitches
                                  if g.time > self._processed_until + _TIME_TOLERANCE]

    def update_faults(self, **changes) -> None:
        """set_faults(replace(faults, **changes)), e.g. update_faults(nan_fraction=0.1)."""
        self.set_faults(replace(self._faults, **changes))

    # ---------------------------------------------------------------- stepping
    def step(self) -> StepOutput:
        """Advance one physics step and return what it produced."""
        now, encoders, scan = self.advance()
        return StepOutput(time=now, ground_truth=self.ground_truth(), encoders=encoders,
                          scan=scan, landmarks=self._landmark_scan)

    def advance(self):
        """step() without the StepOutput: (time [s], EncoderReading or None, Scan or None);
        the landmark sensor's scan of the step, if any, is ``landmarks``.

        For in-process loops (offline.pipeline) that read the truth (pose, wheel_speeds) only
        on the few steps that need it: building GroundTruth's arrays every step costs more
        than the physics."""
        # Scalar floats throughout the per-step physics (see WheelMotors, _forward_values).
        motors = self._motors
        start = self.time
        previous_speeds = motors.speed_values
        increments = motors.advance(start)
        moving = max(map(abs, previous_speeds + motors.speed_values)) > self._moving_threshold
        # Drawn even when parked: see module doc.
        normals = self._slip_rng.standard_normal(3).tolist()
        dx, dy, dyaw = self._slip.increment_values(
            _forward_values(self._forward_rows, increments), moving, normals)
        self._pose = exact_step(*self._pose, dx, dy, dyaw)

        self._steps += 1
        now = self.time
        while self._pending_kicks and self._pending_kicks[0].time <= now + _TIME_TOLERANCE:
            kick = self._pending_kicks.pop(0)
            self._apply_kick(kick.dx, kick.dy, kick.dyaw)
        self._processed_until = now

        encoders = None
        if self._steps % self._steps_per_encoder == 0:
            encoders = self._read_encoders(
                (self._steps // self._steps_per_encoder) / self._config.encoders.rate)
        lidar = self._config.lidar
        if lidar.enabled and self._steps % self._steps_per_scan == 0:
            stamp = (self._steps // self._steps_per_scan) / lidar.rate
            scan = self._measure_scan(stamp)   # measured even if dropped: keeps RNG aligned
            if not _in_intervals(stamp, self._faults.scan_dropouts):
                self._pending_scans.append((stamp + self._faults.lidar_latency, scan))
        self._landmark_scan = None
        sensor = self._config.landmark_sensor
        if sensor.enabled and self._steps % self._steps_per_landmark_scan == 0:
            stamp = (self._steps // self._steps_per_landmark_scan) / sensor.rate
            # One draw per scan seeds that scan's own generator (landmarks.py).
            rng = np.random.default_rng(int(self._landmark_rng.integers(2 ** 63)))
            self._landmark_scan = measure_landmarks(sensor, self._pose, self._circles,
                                                    self._landmark_truth, stamp, rng)
        scan = None
        # At most one delivery per step, in stamp order (two can only fall due together
        # if the latency was lowered at run time; the later one then waits a step).
        if self._pending_scans and self._pending_scans[0][0] <= now + _TIME_TOLERANCE:
            scan = self._pending_scans.popleft()[1]
        return now, encoders, scan

    def run_until(self, t: float) -> Iterator[StepOutput]:
        """Step until sim time reaches t [s] (the last step ends at the first physics time
        >= t), yielding every StepOutput."""
        target = math.ceil(float(t) * self._config.physics_rate - 1e-6)
        while self._steps < target:
            yield self.step()

    def ground_truth(self) -> GroundTruth:
        """True state now."""
        speeds = self._motors.speed_values
        (sx, sy, sw), (fx, fy, fw) = self._slip_scales, _forward_values(self._forward_rows,
                                                                        speeds)
        return GroundTruth(
            stamp=self.time, pose_map=np.array(self._pose), pose_odom=self.pose_odom,
            twist_body=np.array((sx * fx, sy * fy, sw * fw)),
            wheel_speeds=np.array(speeds), wheel_angles=np.array(self._motors.angle_values))

    def true_ranges(self, pose_map=None) -> np.ndarray:
        """Exact, noise-free ranges [m] (float64, +inf no return) of every beam from the
        laser of a robot at pose_map (default: the true pose now)."""
        pose = self._pose if pose_map is None else tuple(float(v) for v in pose_map)
        x, y, yaw = compose(pose, self._config.lidar.mount)
        return cast_rays((x, y), yaw + self._beam_angles, self._circles, self._segments,
                         self._config.lidar.range_max)

    # ---------------------------------------------------------------- internals
    def _apply_kick(self, dx: float, dy: float, dyaw: float) -> None:
        x, y, yaw = self._pose
        self._pose = (x + dx, y + dy, wrap_angle(yaw + dyaw))

    def _read_encoders(self, stamp: float) -> EncoderReading | None:
        if _in_intervals(stamp, self._faults.encoder_dropouts):
            return None   # pending glitches wait for the next published reading
        if self._pending_glitches and \
                self._pending_glitches[0].time <= stamp + _TIME_TOLERANCE:
            counts = _tick_counts(self._motors.angles, self._radians_per_tick)
            transient = np.zeros(4, dtype=np.int64)
            while self._pending_glitches and \
                    self._pending_glitches[0].time <= stamp + _TIME_TOLERANCE:
                glitch = self._pending_glitches.pop(0)
                target = self._encoder_offsets if glitch.permanent else transient
                target[glitch.wheel] += glitch.offset
            return EncoderReading(stamp=stamp,
                                  ticks=wrap_int32(counts + self._encoder_offsets + transient))
        # No glitch due (the usual case): the same floor, offsets and int32 wrap in Python
        # integers, cheaper than numpy on four values.
        per_tick = self._radians_per_tick
        offsets = self._encoder_offsets.tolist()
        ticks = [(math.floor(angle / per_tick) + offset + 2 ** 31) % _INT32_SPAN - 2 ** 31
                 for angle, offset in zip(self._motors.angle_values, offsets)]
        return EncoderReading(stamp=stamp, ticks=np.array(ticks, dtype=np.int32))

    def _measure_scan(self, stamp: float) -> Scan:
        lidar, faults = self._config.lidar, self._faults
        count = lidar.num_beams
        ranges = measured_ranges(self.true_ranges(), lidar,
                                 self._noise_rng.standard_normal(count))
        draws = self._fault_rng.random((3, count))   # drawn even when unused: keeps RNG aligned
        # A zero fraction selects no beam (draws are in [0, 1)): skip the no-op masks.
        if faults.spurious_fraction > 0.0:
            spurious = draws[0] < faults.spurious_fraction
            short = lidar.range_min + draws[1] * (faults.spurious_max_range - lidar.range_min)
            ranges = np.where(spurious, short, ranges)
        if faults.nan_fraction > 0.0:
            ranges = np.where(draws[2] < faults.nan_fraction, math.nan, ranges)
        return Scan(stamp=stamp, angle_min=lidar.angle_min, angle_max=lidar.angle_max,
                    angle_increment=lidar.angle_increment, time_increment=0.0,
                    scan_time=lidar.scan_time, range_min=lidar.range_min,
                    range_max=lidar.range_max, ranges=ranges.astype(np.float32))


def _is_numeric(values) -> bool:
    try:
        array = np.asarray(values)
    except (TypeError, ValueError):
        return False
    return array.dtype.kind in 'iuf'
