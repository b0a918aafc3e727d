"""The whole system in one process: simulator -> odometry -> detector -> EKF -> follower.

The objects are the ones the ROS nodes wrap, wired the way the nodes wire them, so a run
here is what the launched system would do with ideal (zero-latency, in-order) transport:

    wheel commands  = feasible_wheel_speeds(IK(twist), max_wheel_speed)    (omni_odometry_node)
    encoders        -> WheelOdometry.update(ticks, header stamp)           (omni_odometry_node)
                    -> EkfLocalizer.on_odometry(stamp, pose in odom, twist) (ekf node)
    scan            -> PostDetector.detect(..., laser_pose=base_link -> front_laser)
                    -> (range, bearing) rounded to float32 as in robmovil_msgs/Landmark
                    -> EkfLocalizer.on_landmarks(scan stamp, detections)    (ekf node)
    control tick    -> WaypointFollower.compute(pose in map, t) or a fixed twist schedule
                       (trajectory_follower_node), the twist held until the next tick

Frames (REP 105): the odometry pose is base_link in odom; map -> odom is the simulator's
constant start pose, so the odometry pose in map is map_to_odom (+) odometry pose. The EKF
starts at map_to_odom (+) the first published odometry pose (the start pose), unless an
explicit initial pose is given (the seed started at the map origin).

Order within one physics step, so runs are deterministic: physics step -> encoder reading
(odometry, then every EKF) -> scan (detector, then every EKF) -> control tick, if one is due
at the step's end time, on the estimates just updated (the first tick, at t = 0, comes
before the first step). The new command drives the following steps. Encoder and scan stamps
that coincide therefore reach the EKF odometry first, which is also the order the localizer
sorts them into, and the controller sees the freshest pose (no transport delay). The
odometry node only publishes integrated readings (not the first, which only sets the
encoder reference, nor rejected ones): the trace has one row per published odometry.
Not modelled: message round-offs other than the landmarks' float32 (stamps through
builtin_interfaces/Time, yaw through a quaternion: ~1e-10 s and ~1e-16 rad).

Several EKFs can run side by side on the same inputs (``extra_estimators``): the primary
one (named ``'ekf'``) is the one ``pose_source='ekf'`` feeds back; the others only record,
e.g. the seed's filter started at the start pose and at the map origin on the same run.
``replay_estimator`` runs one more on a finished Trace, offline, with the same result.

Everything is a function of the configuration and the seed (the simulator's random
streams); there is no other randomness.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from ..core.control import FollowerConfig, WaypointFollower
from ..core.detector import DetectorConfig, PostDetector
from ..core.ekf import ACCEPTED, AMBIGUOUS, INVALID, REJECTED, EkfConfig
from ..core import validation as check
from ..core.errors import ConfigError
from ..core.geometry import compose
from ..core.kinematics import feasible_wheel_speeds
from ..core.ekf.timeline import EkfLocalizer
from ..core.odometry import MOTOR_SPEED_LIMIT, OdometryConfig, WheelOdometry
from ..sim import SimConfig, Simulator, StepOutput
from ..core.trajectory import SquareConfig

__all__ = ['CONTROLS', 'POSE_SOURCES', 'PRIMARY', 'EstimatorSpec', 'EstimatorTrace',
           'Pipeline', 'PipelineConfig', 'Trace', 'replay_estimator', 'run_pipeline']

POSE_SOURCES = ('ekf', 'odom', 'truth')
CONTROLS = ('follower', 'schedule')
PRIMARY = 'ekf'   # name of the estimator the 'ekf' pose source follows


def _positive(name: str, value, unit: str) -> float:
    return check.number(name, value, minimum=0.0, strict=True)   # [unit]


def _pose_or_none(name: str, value):
    return check.pose(name, value)


def _schedule(value) -> tuple:
    """Rows (t_start [s], vx [m/s], vy [m/s], wz [rad/s]), starting at 0, times increasing."""
    try:
        rows = tuple(tuple(float(v) for v in row) for row in value)
    except (TypeError, ValueError):
        raise ConfigError('twist_schedule must be rows (t_start, vx, vy, wz) of numbers, '
                          f'got {value!r}') from None
    if not rows or any(len(row) != 4 for row in rows):
        raise ConfigError(f'twist_schedule must be a non-empty list of (t_start, vx, vy, wz), '
                          f'got {value!r}')
    if not all(math.isfinite(v) for row in rows for v in row):
        raise ConfigError(f'twist_schedule must be finite, got {value!r}')
    if rows[0][0] != 0.0:
        raise ConfigError(f'twist_schedule must start at t_start 0, got {rows[0][0]!r}')
    if any(b[0] <= a[0] for a, b in zip(rows, rows[1:])):
        raise ConfigError('twist_schedule start times must increase strictly, got '
                          f'{[row[0] for row in rows]}')
    return rows


@dataclass(frozen=True)
class EstimatorSpec:
    """An EKF run beside the primary one on the same odometry and landmarks (recorded only)."""

    name: str
    config: EkfConfig = field(default_factory=EkfConfig)
    # (x [m], y [m], theta [rad]) in map at the first odometry; None: the start pose.
    initial_pose: Optional[tuple] = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or self.name == PRIMARY:
            raise ConfigError(f'estimator name must be a non-empty string other than '
                              f'{PRIMARY!r}, got {self.name!r}')
        if not isinstance(self.config, EkfConfig):
            raise ConfigError(f'config of estimator {self.name!r} must be an EkfConfig, '
                              f'got {type(self.config).__name__}')
        object.__setattr__(self, 'initial_pose',
                           _pose_or_none(f'initial_pose of {self.name!r}', self.initial_pose))


@dataclass(frozen=True)
class PipelineConfig:
    """One in-process experiment; defaults: the course scene, the package's defaults, the
    follower on the EKF pose, one lap of the seed's square (at most ``duration``)."""

    sim: SimConfig = field(default_factory=SimConfig)    # world, sensors, faults
    seed: Optional[int] = None                           # None: sim.seed
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    ekf_initial_pose: Optional[tuple] = None             # map pose; None: the start pose
    extra_estimators: tuple = ()                         # (EstimatorSpec, ...)
    # 'follower': WaypointFollower on the square; 'schedule': twist_schedule, open loop.
    control: str = 'follower'
    square: SquareConfig = field(default_factory=SquareConfig)
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    # Rows (t_start [s], vx [m/s], vy [m/s], wz [rad/s]) in base_link; each holds until the
    # next row's t_start (the last one until the end).
    twist_schedule: tuple = ((0.0, 0.0, 0.0, 0.0),)
    pose_source: str = 'ekf'          # what the follower is fed: 'ekf', 'odom' or 'truth'
    control_rate: float = 20.0        # [Hz] trajectory_follower_node's control_rate
    max_wheel_speed: float = MOTOR_SPEED_LIMIT   # [rad/s] omni_odometry_node's limit
    duration: float = 200.0           # [s] of sim time at most
    stop_when_done: bool = True       # end the run at the tick the follower finishes the lap

    def __post_init__(self):
        for name, kind in (('sim', SimConfig), ('odometry', OdometryConfig),
                           ('detector', DetectorConfig), ('ekf', EkfConfig),
                           ('square', SquareConfig), ('follower', FollowerConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(f'{name} must be a {kind.__name__}, '
                                  f'got {type(getattr(self, name)).__name__}')
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(
                self.seed, (int, np.integer)) or self.seed < 0):
            raise ConfigError(f'seed must be a whole number >= 0 or None, got {self.seed!r}')
        object.__setattr__(self, 'ekf_initial_pose',
                           _pose_or_none('ekf_initial_pose', self.ekf_initial_pose))
        try:
            extras = tuple(self.extra_estimators)
        except TypeError:
            extras = None
        if extras is None or not all(isinstance(e, EstimatorSpec) for e in extras):
            raise ConfigError('extra_estimators must be EstimatorSpec objects, '
                              f'got {self.extra_estimators!r}')
        names = [e.name for e in extras]
        if len(set(names)) != len(names):
            raise ConfigError(f'extra_estimators names must be unique, got {names}')
        object.__setattr__(self, 'extra_estimators', extras)
        if self.control not in CONTROLS:
            raise ConfigError(f'control must be one of {CONTROLS}, got {self.control!r}')
        if self.pose_source not in POSE_SOURCES:
            raise ConfigError(f'pose_source must be one of {POSE_SOURCES}, '
                              f'got {self.pose_source!r}')
        object.__setattr__(self, 'twist_schedule', _schedule(self.twist_schedule))
        _positive('control_rate', self.control_rate, 'Hz')
        ratio = self.sim.physics_rate / self.control_rate
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ConfigError(f'control_rate must divide the physics rate '
                              f'{self.sim.physics_rate:g} Hz, got {self.control_rate!r}')
        _positive('max_wheel_speed', self.max_wheel_speed, 'rad/s')
        _positive('duration', self.duration, 's')
        if not isinstance(self.stop_when_done, bool):
            raise ConfigError(f'stop_when_done must be true or false, got {self.stop_when_done!r}')

    @property
    def steps_per_control(self) -> int:
        return int(round(self.sim.physics_rate / self.control_rate))


@dataclass(frozen=True, eq=False)
class EstimatorTrace:
    """One EKF over a run. Rows of pose/covariance match Trace.t (after each odometry step,
    and after the scan of the same physics step, if any: what the node publishes then)."""

    name: str
    pose: np.ndarray           # (N, 3) base_link in map [m, m, rad]
    covariance: np.ndarray     # (N, 3, 3) [m^2, m rad, rad^2]
    update_t: np.ndarray       # (U,) scan stamp [s] of each accepted landmark update
    nis: np.ndarray            # (U,) its normalised innovation squared y^T S^-1 y [-]
    update_post: np.ndarray    # (U,) index of the post it was matched to
    rejected: int              # detections outside the gate over the run
    ambiguous: int
    invalid: int
    initial_pose: np.ndarray   # (3,) the pose the filter started from [m, m, rad]
    # (N, 3) estimated odometry scales (ground truth / odometry: x, y, yaw) [-] per row; ones
    # when the filter does not estimate them.
    scales: Optional[np.ndarray] = None


@dataclass(frozen=True, eq=False)
class Trace:
    """Everything a run recorded, as arrays. Encoder rate (one row per published odometry,
    N rows): t and the columns below; scan rate (one row per delivered scan, S rows): the
    ``scan_*`` fields. Frames: map unless the name says odom or base_link."""

    t: np.ndarray              # (N,) odometry header stamp [s]
    truth: np.ndarray          # (N, 3) true base_link in map at t
    odom_pose: np.ndarray      # (N, 3) odometry pose, base_link in odom
    odom_twist: np.ndarray     # (N, 3) odometry twist (vx, vy, wz) in base_link
    odom_map: np.ndarray       # (N, 3) map_to_odom (+) odom_pose: odometry alone, in map
    command: np.ndarray        # (N, 3) commanded twist (base_link) that drove the motors
    #                            up to t (set at the last control tick before t)
    wheel_command: np.ndarray  # (N, 4) wheel speeds sent [rad/s] FL, FR, RL, RR
    command_scale: np.ndarray  # (N,) feasible_wheel_speeds scale (1 unless saturated)
    wheel_speeds: np.ndarray   # (N, 4) actual wheel speeds [rad/s]
    reached: np.ndarray        # (N,) waypoints reached by t (0 with a schedule)
    estimates: Mapping[str, EstimatorTrace]
    scan_t: np.ndarray         # (S,) scan stamp [s]
    scan_delivered: np.ndarray  # (S,) sim time [s] the scan reached the detector (= scan_t
    #                             unless the sim has lidar_latency)
    scan_truth: np.ndarray     # (S, 3) true pose when the scan was delivered (= at its
    #                            stamp unless the sim has lidar_latency)
    scan_detections: np.ndarray  # (S,) posts detected in each scan
    landmarks: tuple           # S arrays (M, 2) of (range [m], bearing [rad]) in base_link,
    #                            as sent to the EKF (float32-rounded like the message)
    map_to_odom: np.ndarray    # (3,) the constant map -> odom (the start pose)
    posts: np.ndarray          # (P, 2) post centres in map [m]
    waypoints: np.ndarray      # (W, 3) the follower's waypoints in map
    total_waypoints: int       # waypoints to reach in the lap(s)
    started_at: Optional[float]   # [s] first control tick with a pose (follower)
    finished_at: Optional[float]  # [s] tick that reached the last waypoint, None if not
    reached_at: tuple          # [s] time each waypoint was reached
    duration: float            # [s] sim time run
    pose_source: str
    control: str

    @property
    def ekf(self) -> EstimatorTrace:
        """The primary EKF (the one pose_source 'ekf' follows)."""
        return self.estimates[PRIMARY]

    @property
    def done(self) -> bool:
        """The follower reached every waypoint of the lap(s)."""
        return self.finished_at is not None

    @property
    def lap_time(self) -> Optional[float]:
        """[s] from the first control tick with a pose to the last waypoint; None if unfinished."""
        if self.finished_at is None or self.started_at is None:
            return None
        return self.finished_at - self.started_at

    @property
    def feedback(self) -> np.ndarray:
        """(N, 3) the pose the follower was fed (map), per pose_source."""
        if self.pose_source == 'ekf':
            return self.ekf.pose
        return self.odom_map if self.pose_source == 'odom' else self.truth


class _Estimator:
    """An EkfLocalizer and its recording, created at the first published odometry."""

    def __init__(self, name: str, config: EkfConfig, initial_pose):
        self.name, self.config, self.initial_pose = name, config, initial_pose
        self.localizer: Optional[EkfLocalizer] = None
        self.start_pose = np.full(3, np.nan)   # what the filter started from, once started
        self.poses, self.covariances, self.scales = [], [], []
        self.update_t, self.nis, self.update_post = [], [], []
        self.counts = {REJECTED: 0, AMBIGUOUS: 0, INVALID: 0}

    def start(self, start_pose, posts) -> None:
        pose = start_pose if self.initial_pose is None else self.initial_pose
        self.localizer = EkfLocalizer(self.config, pose, posts=posts)
        self.start_pose = self.localizer.pose

    def on_landmarks(self, stamp: float, detections) -> None:
        result = self.localizer.on_landmarks(stamp, detections)
        for update in result.updates:
            if update.status == ACCEPTED:
                self.update_t.append(stamp)
                self.nis.append(update.nis)
                self.update_post.append(update.post)
            else:
                self.counts[update.status] = self.counts.get(update.status, 0) + 1

    def record(self) -> None:
        filt = self.localizer.filter   # the current state, without the copies of .pose
        self.poses.append(filt.x[:3].copy())
        self.covariances.append(filt.P[:3, :3].copy())
        self.scales.append(filt.scales)

    def trace(self) -> EstimatorTrace:
        return EstimatorTrace(
            name=self.name, pose=_stack(self.poses, (3,)),
            covariance=_stack(self.covariances, (3, 3)),
            update_t=np.array(self.update_t, dtype=float), nis=np.array(self.nis, dtype=float),
            update_post=np.array(self.update_post, dtype=int),
            rejected=self.counts[REJECTED], ambiguous=self.counts[AMBIGUOUS],
            invalid=self.counts[INVALID], initial_pose=self.start_pose.copy(),
            scales=_stack(self.scales, (3,)))


def _stack(rows, shape) -> np.ndarray:
    return np.array(rows, dtype=float) if rows else np.zeros((0,) + shape)


class Pipeline:
    """Steps the simulator and feeds odometry, detector, EKF(s) and the controller.

    ``step()`` advances one physics step; ``run()`` runs to the end (``duration``, or the
    follower's last waypoint with ``stop_when_done``) and returns the Trace; ``trace()``
    snapshots what was recorded so far. Not thread-safe."""

    def __init__(self, config: PipelineConfig | None = None):
        config = PipelineConfig() if config is None else config
        if not isinstance(config, PipelineConfig):
            raise ConfigError(f'config must be a PipelineConfig, got {type(config).__name__}')
        self.config = config
        self.sim = Simulator(config.sim, seed=config.seed)
        self.odometry = WheelOdometry(config.odometry)
        self.detector = PostDetector(config.detector)
        self.follower = WaypointFollower(config.square.waypoints(), config.follower)
        self._geometry = config.odometry.geometry
        self._map_to_odom = self.sim.map_to_odom
        self._posts = self.sim.posts
        self._laser_pose = tuple(float(v) for v in self.sim.laser_pose)
        self._estimators = [_Estimator(PRIMARY, config.ekf, config.ekf_initial_pose)]
        self._estimators += [_Estimator(e.name, e.config, e.initial_pose)
                             for e in config.extra_estimators]
        self._primary = self._estimators[0]
        self._steps_per_control = config.steps_per_control
        self._schedule = config.twist_schedule
        self._schedule_index = 0
        self._end_step = math.ceil(config.duration * config.sim.physics_rate - 1e-6)
        self._finished = False
        self._started = False   # the tick at t = 0, before the first step
        # Command in force (held between control ticks).
        self._command = np.zeros(3)
        self._wheel_command = np.zeros(4)
        self._scale = 1.0
        self._odom_map: Optional[np.ndarray] = None
        # Recording.
        self._t, self._truth, self._odom_pose, self._odom_twist, self._odom_map_rows = \
            [], [], [], [], []
        self._commands, self._wheel_commands, self._scales, self._wheel_speeds = [], [], [], []
        self._reached = []
        self._scan_t, self._scan_delivered, self._scan_truth = [], [], []
        self._scan_count, self._landmarks = [], []

    # ------------------------------------------------------------------ state
    @property
    def time(self) -> float:
        """Sim time [s]."""
        return self.sim.time

    @property
    def finished(self) -> bool:
        """The run is over: duration reached, or the lap done with stop_when_done."""
        return self._finished or self.sim.step_count >= self._end_step

    def localizer(self, name: str = PRIMARY) -> Optional[EkfLocalizer]:
        """The EkfLocalizer called name (None before the first published odometry)."""
        for estimator in self._estimators:
            if estimator.name == name:
                return estimator.localizer
        raise KeyError(f'no estimator named {name!r}')

    def feedback_pose(self) -> Optional[np.ndarray]:
        """The pose (map) the controller is fed now, per pose_source; None if none yet."""
        source = self.config.pose_source
        if source == 'truth':
            return self.sim.pose
        if source == 'odom':
            return None if self._odom_map is None else self._odom_map.copy()
        localizer = self._primary.localizer
        return None if localizer is None else localizer.filter.x[:3].copy()

    # ------------------------------------------------------------------ stepping
    def step(self):
        """One physics step, its sensor processing and the control tick due at its end;
        returns the simulator's StepOutput."""
        sim = self.sim
        if sim.step_count == 0 and not self._started:
            self._started = True
            self._control_tick(0.0)
        now, encoders, scan = sim.advance()
        # The truth at the end of the physics step (the processing below does not move it).
        out = StepOutput(time=now, ground_truth=sim.ground_truth(), encoders=encoders,
                         scan=scan)
        self._process(now, encoders, scan)
        return out

    def run(self) -> Trace:
        """Run to the end and return the Trace."""
        # step() without its StepOutput, and _process only on steps with something to do
        # (one in ten: a sensor reading or a control tick), so the ~19k physics steps of a
        # lap cost little more than the physics.
        sim, process, advance = self.sim, self._process, self.sim.advance
        if not self.finished and sim.step_count == 0 and not self._started:
            self._started = True
            self._control_tick(0.0)
        per_control, end_step = self._steps_per_control, self._end_step
        while not self._finished and sim.step_count < end_step:   # not self.finished
            now, encoders, scan = advance()
            if encoders is not None or scan is not None or sim.step_count % per_control == 0:
                process(now, encoders, scan)
        return self.trace()

    def _process(self, now: float, encoders, scan) -> None:
        """Everything after one physics step: sensors, EKF rows, the control tick due."""
        published = encoders is not None and self._on_encoders(encoders)
        if scan is not None:
            self._on_scan(now, scan)
        if published:
            # EKF rows after the scan of the same step: the estimate the node holds at t.
            for estimator in self._estimators:
                estimator.record()
        if self.sim.step_count % self._steps_per_control == 0:
            self._control_tick(now)

    # ------------------------------------------------------------------ internals
    def _control_tick(self, now: float) -> None:
        config = self.config
        if config.control == 'schedule':
            rows = self._schedule
            while self._schedule_index + 1 < len(rows) \
                    and rows[self._schedule_index + 1][0] <= now + 1e-9:
                self._schedule_index += 1
            twist = np.array(rows[self._schedule_index][1:])
        else:
            pose = self.feedback_pose()
            if pose is None:
                twist = self.follower.hold('no pose yet').twist
            else:
                output = self.follower.compute(pose, now)
                twist = output.twist
                if output.done and config.stop_when_done:
                    self._finished = True
        command = feasible_wheel_speeds(self._geometry, twist, config.max_wheel_speed)
        self._command = np.asarray(twist, dtype=float)
        self._wheel_command = command.wheel_speeds
        self._scale = command.scale
        self.sim.set_wheel_commands(command.wheel_speeds, stamp=now)

    def _on_encoders(self, reading) -> bool:
        """Odometry and the EKFs' prediction; True when odometry was published."""
        update = self.odometry.update(reading.ticks, reading.stamp)
        if not update.accepted or update.initialised:
            return False   # the odometry node publishes nothing for these
        stamp, pose, twist = update.stamp, update.pose, update.twist
        self._odom_map = compose(self._map_to_odom, pose)
        for estimator in self._estimators:
            if estimator.localizer is None:
                estimator.start(self._odom_map, self._posts)
            estimator.localizer.on_odometry(stamp, pose, twist)
        sim = self.sim
        self._t.append(stamp)
        self._truth.append(sim.pose)
        self._odom_pose.append(pose)
        self._odom_twist.append(twist)
        self._odom_map_rows.append(self._odom_map)
        self._commands.append(self._command)
        self._wheel_commands.append(self._wheel_command)
        self._scales.append(self._scale)
        self._wheel_speeds.append(sim.wheel_speeds)
        self._reached.append(self.follower.reached)
        return True

    def _on_scan(self, now: float, scan) -> None:
        result = self.detector.detect(scan.ranges, scan.angle_min, scan.angle_increment,
                                      scan.range_min, scan.range_max, self._laser_pose)
        # robmovil_msgs/Landmark carries float32 range and bearing.
        landmarks = np.array([(d.range, d.bearing) for d in result.detections],
                             dtype=np.float32).reshape(-1, 2).astype(float)
        self._scan_t.append(scan.stamp)
        self._scan_delivered.append(now)
        self._scan_truth.append(self.sim.pose)
        self._scan_count.append(len(landmarks))
        self._landmarks.append(landmarks)
        if self._primary.localizer is None:
            return   # the EKF drops scans before its first odometry
        for estimator in self._estimators:
            estimator.on_landmarks(scan.stamp, landmarks)

    # ------------------------------------------------------------------ output
    def trace(self) -> Trace:
        """What was recorded so far, as arrays (copies)."""
        follower = self.follower
        return Trace(
            t=np.array(self._t, dtype=float), truth=_stack(self._truth, (3,)),
            odom_pose=_stack(self._odom_pose, (3,)), odom_twist=_stack(self._odom_twist, (3,)),
            odom_map=_stack(self._odom_map_rows, (3,)), command=_stack(self._commands, (3,)),
            wheel_command=_stack(self._wheel_commands, (4,)),
            command_scale=np.array(self._scales, dtype=float),
            wheel_speeds=_stack(self._wheel_speeds, (4,)),
            reached=np.array(self._reached, dtype=int),
            estimates={e.name: e.trace() for e in self._estimators},
            scan_t=np.array(self._scan_t, dtype=float),
            scan_delivered=np.array(self._scan_delivered, dtype=float),
            scan_truth=_stack(self._scan_truth, (3,)),
            scan_detections=np.array(self._scan_count, dtype=int),
            landmarks=tuple(self._landmarks), map_to_odom=self._map_to_odom.copy(),
            posts=self._posts.copy(), waypoints=follower.waypoints.copy(),
            total_waypoints=follower.total, started_at=follower.started_at,
            finished_at=follower.finished_at, reached_at=tuple(follower.reached_at),
            duration=self.sim.time, pose_source=self.config.pose_source,
            control=self.config.control)


def replay_estimator(trace: Trace, config: EkfConfig, initial_pose=None,
                     name: str = 'replay') -> EstimatorTrace:
    """Run another EKF on a recorded run's odometry and landmarks, offline.

    The events are fed in the order the Pipeline fed them (by delivery time; odometry before
    a scan delivered in the same step; rows recorded after both), so replaying a
    configuration that was in the run reproduces its EstimatorTrace exactly. For tuning a
    filter without simulating again. initial_pose (map) None: the run's start pose, i.e.
    map_to_odom (+) the first odometry pose."""
    if not isinstance(config, EkfConfig):
        raise ConfigError(f'config must be an EkfConfig, got {type(config).__name__}')
    estimator = _Estimator(name, config, _pose_or_none('initial_pose', initial_pose))
    scans = np.flatnonzero(trace.scan_delivered >= trace.t[0]) if trace.t.size else []
    next_scan = 0
    for row, stamp in enumerate(trace.t):
        if row == 0:
            estimator.start(trace.odom_map[0], trace.posts)
        # Scans delivered before this odometry (between two rows) come first.
        while next_scan < len(scans) and trace.scan_delivered[scans[next_scan]] < stamp:
            index = scans[next_scan]
            estimator.on_landmarks(trace.scan_t[index], trace.landmarks[index])
            next_scan += 1
        estimator.localizer.on_odometry(stamp, trace.odom_pose[row], trace.odom_twist[row])
        while next_scan < len(scans) and trace.scan_delivered[scans[next_scan]] == stamp:
            index = scans[next_scan]
            estimator.on_landmarks(trace.scan_t[index], trace.landmarks[index])
            next_scan += 1
        estimator.record()
    for index in scans[next_scan:]:   # after the last odometry row: NIS only, no row
        estimator.on_landmarks(trace.scan_t[index], trace.landmarks[index])
    return estimator.trace()


def run_pipeline(config: PipelineConfig | None = None, **changes) -> Trace:
    """Pipeline(replace(config, **changes)).run(): one call for an experiment."""
    config = PipelineConfig() if config is None else config
    if changes:
        config = dataclasses.replace(config, **changes)
    return Pipeline(config).run()
