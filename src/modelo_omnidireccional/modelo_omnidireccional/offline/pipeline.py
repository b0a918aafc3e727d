"""The whole system in one process: the five nodes' own logic (nodelogic: the simulator's
messages, the odometry, detector, EKF and follower processors) wired as the lock-step graph
wires them, with messages handed over in process instead of over DDS.

An instant t goes as in the lock-step graph (README, "Lock-step simulation"):
    the timers due at t    omni_odometry_node's command timer, then the follower's control tick
                           (trajectory_follower_node, on the poses the TF tree holds: those of
                           the previous instant) or a twist schedule (as an experiment's
                           driver): its Twist reaches the odometry processor, whose wheel
                           commands reach the simulator, and drive the physics from t on
    the encoders of t      odometry -> /robot/odometry and /tf -> every EKF
    the scan of t          detector -> /landmarks -> every EKF
    the landmarks of t     with the world's landmark sensor (sim/landmarks.py): its
                           detections as the /landmarks LandmarkArray -> every EKF, with no
                           detector (a scan of the LiDAR at the same instant goes first)
and then the physics steps to the next instant: nodelogic.sim.InstantStepper, the simulator
node's own schedule of instants, with the timers above as its limit (their periods are known
here). Messages are rosbags objects (offline.bags'
typestore) built by the processors exactly as the nodes build rclpy ones; the one thing DDS
changes on the way, the float32 fields of robmovil_msgs/Landmark, is rounded on delivery. So
a run here is the lock-step graph's run, to the last bit (test/system/test_lockstep_runs.py
compares them), and the benchmark times the nodes' code.

Several EKFs can run side by side on the same inputs (``extra_estimators``): the primary one
(named ``'ekf'``) is ekf_node's processor as the node runs it (with its global localization
and status; ``ekf_initialization`` 'global' starts it without a pose) and publishes the TF
the follower closes its loop on; the others are plain EKFs that only record,
e.g. the seed's filter started at the start pose and at the map origin on the same run.
``replay_estimator`` runs one more on a finished Trace's recorded EKF inputs, with the same
result. ``ekf_params`` configures the primary by ekf_node's parameter names, applied to the
table's defaults and built by ``nodelogic.ekf.build_config`` as the node builds them; ``map_posts``
gives every EKF a map other than the simulator's world (a moved, missing or extra post).

Per delivered scan (LiDAR or landmark sensor) the Trace keeps each detection's truth (the
world post it came from; -1 a false detection or outlier; -2 an object that is not a world
post: a cylinder) and the primary's outcome for it (status, matched map post). For the
LiDAR the truth is derived: the detection placed in map with the true pose is the nearest
world post within ``TRUTH_RADIUS``, else -2 if it lies within TRUTH_RADIUS of a cylinder's
edge, else -1; the landmark sensor reports its own. Everything is a function of the configuration and the seed (the simulator's random
streams); there is no other randomness.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from ..core import validation as check
from ..core.control import FollowerConfig
from ..core.detector import DetectorConfig
from ..core.ekf import ACCEPTED, AMBIGUOUS_POST, INVALID, REJECTED, EkfConfig
from ..core.ekf.global_localizer import INITIALIZATIONS
from ..core.ekf.timeline import EkfLocalizer
from ..core.errors import ConfigError
from ..core.geometry import compose
from ..core.odometry import MOTOR_SPEED_LIMIT, OdometryConfig
from ..core.trajectory import SquareConfig
from ..nodelogic import detector, ekf, follower, odometry, sim
from ..nodelogic.messages import RosbagsMessages, pose2d_of, stamp_to_seconds
from ..nodelogic.params import defaults
from ..nodelogic.tf import TransformTree
from ..nodelogic.params import checked_value
from ..nodelogic.sim import ENCODERS, SCAN
from ..sim import SimConfig, Simulator, StepOutput

__all__ = ['CONTROLS', 'POSE_SOURCES', 'PRIMARY', 'EstimatorSpec', 'EstimatorTrace',
           'Pipeline', 'PipelineConfig', 'Trace', 'replay_estimator', 'run_pipeline']

POSE_SOURCES = ('ekf', 'odom', 'truth')
CONTROLS = ('follower', 'schedule', 'driver')
TRUTH_RADIUS = 0.15   # [m] a LiDAR detection within this of a true post is that post's
NOT_APPLIED = 'not_applied'   # outcome of a detection the primary EKF never applied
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


def _ekf_params(value) -> dict:
    """ekf_node parameter overrides, each name in its table and each value as the node would
    take it (nodelogic.params.checked_value); ConfigError naming the parameter otherwise."""
    if not isinstance(value, Mapping):
        raise ConfigError(f'ekf_params must be a mapping of ekf_node parameter names to values, '
                          f'got {value!r}')
    table = {p.name: p for p in ekf.PARAMS}
    out = {}
    for name, item in value.items():
        if name not in table:
            raise ConfigError(f'ekf_params: {name!r} is not an ekf_node parameter')
        try:
            out[name] = checked_value(table[name], item)
        except ConfigError as error:
            raise ConfigError(f'ekf_params: {error}') from None
    return out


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
    # ekf_node's initialization: 'known' (from the start pose) or 'global' (from the scans).
    ekf_initialization: str = 'known'
    extra_estimators: tuple = ()                         # (EstimatorSpec, ...)
    # 'follower': WaypointFollower on the square; 'schedule': twist_schedule, open loop;
    # 'driver': driver(t [s], true pose in map) -> (vx, vy, wz) at each control tick (an
    # experiment's closed loop on ground truth; the pipeline runs its own deep copy).
    control: str = 'follower'
    driver: object = None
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
    # ekf_node parameter overrides by their ROS names (config/ekf.yaml), for the primary EKF,
    # applied to the table's defaults and built as the node builds them; with any given,
    # ``ekf`` must stay the default (one way to configure the filter at a time).
    ekf_params: Mapping[str, object] = field(default_factory=dict)
    # The map of posts every EKF is given (P, 2) [m]; None: the simulator's world posts.
    map_posts: Optional[tuple] = None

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
        if self.ekf_initialization not in INITIALIZATIONS:
            raise ConfigError(f'ekf_initialization must be one of {INITIALIZATIONS}, '
                              f'got {self.ekf_initialization!r}')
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
        if self.control == 'driver' and not callable(self.driver):
            raise ConfigError(f'driver must be callable (t, pose) -> (vx, vy, wz) with control '
                              f'driver, got {self.driver!r}')
        object.__setattr__(self, 'ekf_params', _ekf_params(self.ekf_params))
        if self.ekf_params and self.ekf != EkfConfig():
            raise ConfigError('ekf_params and ekf both configure the primary EKF: give one')
        initialization = self.ekf_params.get('initialization')
        if initialization is not None and self.ekf_initialization != 'known' \
                and initialization != self.ekf_initialization:
            raise ConfigError(f"ekf_params initialization {initialization!r} contradicts "
                              f"ekf_initialization {self.ekf_initialization!r}")
        if self.map_posts is not None:
            from ..core.ekf import validate_posts
            try:
                posts = validate_posts(self.map_posts)
            except ConfigError as error:
                raise ConfigError(f'map_posts: {error}') from None
            object.__setattr__(self, 'map_posts', tuple(map(tuple, posts.tolist())))

    @property
    def steps_per_control(self) -> int:
        return int(round(self.sim.physics_rate / self.control_rate))


@dataclass(frozen=True, eq=False)
class EstimatorTrace:
    """One EKF over a run. Rows of pose/covariance match Trace.t: the estimate after each
    odometry step and after the scan of the same physics step, if any (the node's state at
    t; what it publishes at t is ``output_*``: the estimate before that scan, whose correction
    is in the next one)."""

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
    # The primary (the node's processor) only, else None; per row: the localization's state,
    # whether the pose is published, the number of hypotheses, the windowed NIS, its dof and
    # bound, the unassociated fraction. pose/covariance rows are the reported hypothesis'
    # (NaN while there is none), published or not.
    status: Optional[np.ndarray] = None
    published: Optional[np.ndarray] = None
    hypotheses: Optional[np.ndarray] = None
    window_nis: Optional[np.ndarray] = None
    window_dof: Optional[np.ndarray] = None
    window_nis_bound: Optional[np.ndarray] = None
    unassociated_fraction: Optional[np.ndarray] = None
    # (G,) scan stamp [s], wall time [s] and CPU time [s] of each global search.
    search_t: Optional[np.ndarray] = None
    search_seconds: Optional[np.ndarray] = None
    search_cpu_seconds: Optional[np.ndarray] = None
    # (O,) stamp [s] and (O, 3) pose of every /robot/odometry_ekf message the processor
    # published (one per stamp, the first estimate computed at it).
    output_t: Optional[np.ndarray] = None
    output_pose: Optional[np.ndarray] = None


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
    ekf_inputs: tuple = ()     # ('odometry' | 'landmarks', message, physics step of the
    #                            instant) in the order the EKFs took them (for replay_estimator)
    # Per scan (S entries), one value per detection, in the order of ``landmarks``:
    landmark_truth: tuple = ()   # int: world post index, -1 false/outlier, -2 not a post
    landmark_status: tuple = ()  # str: the primary's accepted/rejected/ambiguous/invalid,
    #                              or NOT_APPLIED (dropped, waiting for a start, ...)
    landmark_post: tuple = ()    # int: the map post the primary matched (-1: none)
    map_posts: Optional[np.ndarray] = None   # (P', 2) the map the EKFs were given [m]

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



_TWIST_T = 'geometry_msgs/msg/Twist'
_DRIVER_RATE = 20.0    # [Hz] an experiment's Twist driver (experiments.runner.DRIVER_RATE)
_TRUTH_FRAME = 'base_link_gt'


def _node_config(module, **changes):
    """A node's configuration from its parameter table's defaults, with core objects replaced."""
    return dataclasses.replace(module.build_config(defaults(module.PARAMS)), **changes)


# The float32 fields of the messages the processors take: DDS rounds them on the way (a node
# sets Python floats). The others they take are all float64 or integers.
_FLOAT32_FIELDS = {
    'sensor_msgs/msg/LaserScan': ('angle_min', 'angle_max', 'angle_increment',
                                  'time_increment', 'scan_time', 'range_min', 'range_max'),
    'robmovil_msgs/msg/Landmark': ('range', 'bearing'),
}


def _as_delivered(msg, msgtype: str):
    """msg with its float32 fields rounded as DDS delivers them (in place)."""
    for name in _FLOAT32_FIELDS[msgtype]:
        setattr(msg, name, float(np.float32(getattr(msg, name))))
    return msg


class _Estimator:
    """One EKF processor and its recording."""

    def __init__(self, name: str, config: EkfConfig, initial_pose, messages, tf, posts,
                 node: bool = False, initialization: str = 'known', params=None):
        self.name = name
        self.node = node     # the node's processor (global layer, status) or a plain EKF
        changes = {'initialization': initialization}
        if initial_pose is not None:
            changes.update(initial_pose_source='parameter',
                           initial_pose=tuple(float(v) for v in initial_pose))
        if params:
            # ekf_node's parameters as a user gives them: the table's defaults, the overrides,
            # build_config (the node's own path from values to configuration).
            values = defaults(ekf.PARAMS)
            values.update(params)
            if 'initialization' in params:
                changes['initialization'] = params['initialization']
            node_config = dataclasses.replace(ekf.build_config(values), **changes)
        else:
            node_config = _node_config(ekf, ekf=config, **changes)
        self.processor = ekf.EkfProcessor(node_config, messages, tf, posts,
                                          'the simulator', global_layer=node)
        # stamp [ns] -> the updates of the scan applied at it (first application)
        self.outcomes: dict = {}
        self.poses, self.covariances, self.scales = [], [], []
        self.update_t, self.nis, self.update_post = [], [], []
        self.counts = {REJECTED: 0, AMBIGUOUS_POST: 0, INVALID: 0}
        self.start_pose = np.full(3, np.nan)
        self.status, self.published, self.hypotheses, self.window = [], [], [], []
        self.output_t, self.output_pose = [], []

    @property
    def localizer(self) -> Optional[EkfLocalizer]:
        return self.processor.localizer

    def on_odometry(self, msg):
        started = self.processor.started
        step = self.processor.on_odometry(msg)
        if not started and self.processor.localizer is not None:
            self.start_pose = self.processor.localizer.pose
        # An odometry message applies the scans that were waiting for it (stamped after the
        # odometry before it, e.g. when an encoder reading was lost).
        self._record_scans(self.processor.applied_scans)
        self._record_outputs(step)
        return step

    def on_landmarks(self, msg):
        step = self.processor.on_landmarks(msg)
        self._record_scans(self.processor.applied_scans)
        self._record_outputs(step)
        return step

    def _record_outputs(self, step) -> None:
        for topic, out in step.outputs:
            if topic == ekf.ODOMETRY_EKF:
                self.output_t.append(stamp_to_seconds(out.header.stamp))
                self.output_pose.append(pose2d_of(out.pose.pose))

    def _record_scans(self, scans) -> None:
        """Each scan's landmark updates, at its stamp, once: when it is first applied."""
        for stamp, updates in scans:
            self.outcomes.setdefault(round(float(stamp) * 1e9), tuple(updates))   # [ns]
            for update in updates:
                if update.status == ACCEPTED:
                    self.update_t.append(stamp)
                    self.nis.append(update.nis)
                    self.update_post.append(update.post)
                else:
                    self.counts[update.status] = self.counts.get(update.status, 0) + 1

    def record(self) -> None:
        processor = self.processor
        localizer = processor.localizer
        if localizer is None:    # no hypothesis
            self.poses.append(np.full(3, np.nan))
            self.covariances.append(np.full((3, 3), np.nan))
            self.scales.append(np.full(3, np.nan))
        else:
            filt = localizer.filter   # the current state, without .pose's copies
            self.poses.append(filt.x[:3].copy())
            self.covariances.append(filt.published_covariance())   # what the node publishes
            self.scales.append(filt.scales)
        if self.node:
            self.status.append(processor.state)
            self.published.append(processor.publishing)
            values = processor.status_values()
            self.hypotheses.append(values['hypotheses'])
            self.window.append((values['window_nis'], values['window_dof'],
                                values['window_nis_bound'], values['unassociated_fraction']))

    def trace(self) -> EstimatorTrace:
        extra = {}
        if self.node:
            window = np.array(self.window, dtype=float).reshape(-1, 4)
            tracker = self.processor.tracker
            log = tracker.search_log.array() if tracker is not None else np.zeros((0, 3))
            extra = dict(
                status=np.array(self.status, dtype=object),
                published=np.array(self.published, dtype=bool),
                hypotheses=np.array(self.hypotheses, dtype=int),
                window_nis=window[:, 0], window_dof=window[:, 1].astype(int),
                window_nis_bound=window[:, 2], unassociated_fraction=window[:, 3],
                search_t=log[:, 0], search_seconds=log[:, 1], search_cpu_seconds=log[:, 2])
        return EstimatorTrace(
            name=self.name, pose=_stack(self.poses, (3,)),
            covariance=_stack(self.covariances, (3, 3)),
            update_t=np.array(self.update_t, dtype=float), nis=np.array(self.nis, dtype=float),
            update_post=np.array(self.update_post, dtype=int),
            rejected=self.counts[REJECTED], ambiguous=self.counts[AMBIGUOUS_POST],
            invalid=self.counts[INVALID], initial_pose=self.start_pose.copy(),
            scales=_stack(self.scales, (3,)), output_t=np.array(self.output_t, dtype=float),
            output_pose=_stack(self.output_pose, (3,)), **extra)


def _stack(rows, shape) -> np.ndarray:
    return np.array(rows, dtype=float) if rows else np.zeros((0,) + shape)


def _every(rate: float, physics_rate: float) -> int:
    """Physics steps between two calls of a timer of `rate` [Hz] (it must divide the rate)."""
    ratio = physics_rate / rate
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        raise ConfigError(f'a {rate:g} Hz timer must divide the physics rate {physics_rate:g} Hz')
    return int(round(ratio))


class Pipeline:
    """Steps the simulator and hands each instant's messages to the nodes' processors.

    ``step()`` advances one physics step (and runs the instant at its end, if any); ``run()``
    runs to the end (``duration``, or the follower's last waypoint with ``stop_when_done``) and
    returns the Trace; ``trace()`` snapshots what was recorded so far. Not thread-safe."""

    def __init__(self, config: PipelineConfig | None = None):
        config = PipelineConfig() if config is None else config
        if not isinstance(config, PipelineConfig):
            raise ConfigError(f'config must be a PipelineConfig, got {type(config).__name__}')
        self.config = config
        self.sim = Simulator(config.sim, seed=config.seed)
        from .bags import typestore
        messages = RosbagsMessages(typestore())
        self.messages = messages
        self.tf = TransformTree(lambda _text: None)
        self._sim_messages = sim.SimMessages(_node_config(sim), messages)
        self.tf.store(self._sim_messages.static_transforms(self.sim.laser_pose,
                                                           self.sim.map_to_odom), True)
        posts = self.sim.posts if config.map_posts is None else np.array(config.map_posts)
        self._map_posts = np.array(posts, dtype=float).reshape(-1, 2)
        self._odometry_config = _node_config(odometry, odometry=config.odometry,
                                             max_wheel_speed=float(config.max_wheel_speed))
        self.odometry = odometry.OdometryProcessor(self._odometry_config, messages)
        # No one here views the markers: the node, too, builds them only for a subscriber.
        self.detector = detector.DetectorProcessor(
            _node_config(detector, detector=config.detector), messages, self.tf,
            markers_wanted=lambda: False)
        self._estimators = [_Estimator(PRIMARY, config.ekf, config.ekf_initial_pose, messages,
                                       self.tf, posts, node=True,
                                       initialization=config.ekf_initialization,
                                       params=config.ekf_params)]
        self._estimators += [_Estimator(e.name, e.config, e.initial_pose, messages, self.tf,
                                        posts) for e in config.extra_estimators]
        self._primary = self._estimators[0]
        source = config.pose_source
        self._follower_config = _node_config(
            follower, square=config.square, follower=config.follower,
            control_rate=float(config.control_rate),
            pose_source='odom' if source == 'odom' else 'ekf',
            ekf_frame=_TRUTH_FRAME if source == 'truth' else
            follower.build_config(defaults(follower.PARAMS)).ekf_frame)
        self.follower_processor = follower.FollowerProcessor(self._follower_config, messages,
                                                             self.tf)
        physics = config.sim.physics_rate
        self._every_command = _every(self._odometry_config.command_rate, physics)
        self._every_control = config.steps_per_control
        self._every_truth_tf = _every(20.0, physics)
        # The simulator node's schedule of instants; the truth TF sampled only when the
        # follower reads it (pose_source 'truth').
        self._stepper = sim.InstantStepper(
            self.sim, truth_tf_every=self._every_truth_tf if config.pose_source == 'truth' else 0)
        self._schedule = config.twist_schedule
        self._driver = copy.deepcopy(config.driver) if config.control == 'driver' else None
        world = config.sim.world
        self._truth_posts = world.post_array
        self._truth_cylinders = np.array(world.cylinders, dtype=float).reshape(-1, 3)
        self._end_step = math.ceil(config.duration * physics - 1e-6)
        self._finished = False
        # The Twist in force and the wheel commands it gave (for the trace).
        self._command = np.zeros(3)
        self._wheel_command = np.zeros(4)
        self._scale = 1.0
        self._odom_map: Optional[np.ndarray] = None
        # ('odometry' | 'landmarks', message, physics step of its instant), as the EKFs took them
        self.ekf_inputs: list = []
        # Recording.
        self._t, self._truth, self._odom_pose, self._odom_twist, self._odom_map_rows = \
            [], [], [], [], []
        self._commands, self._wheel_commands, self._scales, self._wheel_speeds = [], [], [], []
        self._reached = []
        self._scan_t, self._scan_delivered, self._scan_truth = [], [], []
        self._scan_count, self._landmarks = [], []
        self._landmark_truth = []
        self.follower_processor.start(0)

    # ------------------------------------------------------------------ state
    @property
    def follower(self):
        return self.follower_processor.follower

    @property
    def time(self) -> float:
        """Sim time [s]."""
        return self.sim.time

    @property
    def finished(self) -> bool:
        """The run is over: duration reached, or the lap done with stop_when_done."""
        return self._finished or self.sim.step_count >= self._end_step

    def localizer(self, name: str = PRIMARY) -> Optional[EkfLocalizer]:
        """The EkfLocalizer called name (None before the first published odometry; the
        primary's: the reported hypothesis' filter, None while there is none)."""
        for estimator in self._estimators:
            if estimator.name == name:
                return estimator.localizer
        raise KeyError(f'no estimator named {name!r}')

    @property
    def tracker(self):
        """The primary's GlobalLocalizer (None before the start, or with preset seed)."""
        return self._primary.processor.tracker

    @property
    def ekf_processor(self):
        """The primary EKF's processor (ekf_node's logic)."""
        return self._primary.processor

    def feedback_pose(self) -> Optional[np.ndarray]:
        """The pose (map) the follower reads from TF now, per pose_source; None if none."""
        found = self.tf.lookup(self._follower_config.map_frame,
                               self._follower_config.pose_frame)
        return None if found is None else found.pose

    # ------------------------------------------------------------------ stepping
    def step(self):
        """One physics step and the instant at its end; returns the simulator's StepOutput."""
        instant = self._stepper.advance(self.sim.step_count + 1)
        out = StepOutput(time=self.sim.time, ground_truth=self.sim.ground_truth(),
                         encoders=instant.encoders, scan=instant.scan)
        self._instant(instant)
        return out

    def run(self) -> Trace:
        """Run to the end and return the Trace."""
        self.run_until(math.inf)
        return self.trace()

    def run_until(self, t: float) -> None:
        """Run as run() does until sim time t [s] or the end, whichever comes first: for
        experiments that act mid-run (a kick placed from the current pose, /initialpose)."""
        sim, advance, instant = self.sim, self._stepper.advance, self._instant
        timers = [self._every_command, self._every_control]
        if self.config.pose_source == 'truth':
            timers.append(self._every_truth_tf)
        end_step = self._end_step
        if math.isfinite(t):
            end_step = min(end_step, math.ceil(float(t) * self.config.sim.physics_rate - 1e-6))
        while not self._finished and sim.step_count < end_step:
            # Only the steps at which something happens are instants (one in ten): a sensor
            # reading, else the next timer call (or end_step: an instant that holds neither
            # runs nothing).
            n = sim.step_count
            instant(advance(min([end_step] + [(n // every + 1) * every for every in timers])))

    def _instant(self, instant) -> None:
        """What the lock-step graph does at an instant (a nodelogic.sim.Instant): the ground
        truth it follows on, the timers due, then the instant's sensor batches in their order
        (see the module doc)."""
        n, now_ns = instant.step, instant.clock_ns
        command, wheel_command, scale = self._command, self._wheel_command, self._scale
        reached = self.follower.reached
        for sample in instant.truth:   # only with pose_source 'truth'
            if sample.transform:
                for topic, msg in self._sim_messages.truth(sample.ground_truth, False, True):
                    self.tf.store(msg, False)
        if n % self._every_command == 0:
            self._wheels(self.odometry.on_command_timer(now_ns))
        if n % self._every_control == 0:
            self._control_tick(now_ns)
            if self._finished:
                return   # the lap ends at this tick: an experiment stops the graph here
        published = False
        for topic, reading in instant.batches:
            if topic == ENCODERS:
                published = self._on_encoders(reading, command, wheel_command, scale, reached)
            elif topic == SCAN:
                self._on_scan(reading)
            else:
                self._on_landmark_scan(reading)
        if published:
            # EKF rows after the scan of the same instant: the estimate the node holds at t.
            for estimator in self._estimators:
                if estimator.processor.started:
                    estimator.record()

    def _control_tick(self, now_ns: int) -> None:
        if self.config.control == 'schedule':
            twist = self.messages.new(_TWIST_T)
            twist.linear.x, twist.linear.y, twist.angular.z = _scheduled(self._schedule,
                                                                         now_ns * 1e-9)
        elif self.config.control == 'driver':
            twist = self.messages.new(_TWIST_T)
            vx, vy, wz = self._driver(now_ns * 1e-9, self.sim.pose)
            twist.linear.x, twist.linear.y, twist.angular.z = float(vx), float(vy), float(wz)
        else:
            step = self.follower_processor.on_control(now_ns)
            twist = next(msg for topic, msg in step.outputs if topic == follower.CMD_VEL)
            if self.follower.done and self.config.stop_when_done:
                self._finished = True
        self._command = np.array([twist.linear.x, twist.linear.y, twist.angular.z])
        self._wheels(self.odometry.on_cmd_vel(twist, now_ns))
        self._scale = self.odometry.command_scale

    def _wheels(self, step) -> None:
        """The odometry processor's wheel commands, to the motors."""
        speeds = [msg.data for topic, msg in step.outputs if topic in odometry.WHEEL_TOPICS]
        if speeds:
            self._wheel_command = np.array(speeds)
            self.sim.set_wheel_commands(self._wheel_command)

    def _on_encoders(self, reading, command, wheel_command, scale, reached) -> bool:
        """The reading through the odometry processor to every EKF; True when published."""
        msg = self._sim_messages.encoders(reading)
        odometry_msg = tf_msg = None
        for topic, out in self.odometry.on_encoders(msg).outputs:
            if topic == odometry.ODOMETRY:
                odometry_msg = out
            elif topic == odometry.TF:
                tf_msg = out
        if odometry_msg is None:
            return False   # the first reading only sets the reference; refused ones too
        if tf_msg is not None:
            self.tf.store(tf_msg, False)
        self.ekf_inputs.append(('odometry', odometry_msg, self.sim.step_count))
        self._deliver_ekf('on_odometry', odometry_msg)
        pose = pose2d_of(odometry_msg.pose.pose)
        twist = odometry_msg.twist.twist
        self._odom_map = self.odometry_in_map(pose)
        sim = self.sim
        self._t.append(stamp_to_seconds(odometry_msg.header.stamp))
        self._truth.append(sim.pose)
        self._odom_pose.append(pose)
        self._odom_twist.append(np.array([twist.linear.x, twist.linear.y, twist.angular.z]))
        self._odom_map_rows.append(self._odom_map)
        self._commands.append(command)
        self._wheel_commands.append(wheel_command)
        self._scales.append(scale)
        self._wheel_speeds.append(sim.wheel_speeds)
        self._reached.append(reached)
        return True

    def odometry_in_map(self, pose) -> np.ndarray:
        """The odometry pose in map, through map -> odom as the nodes know it (/tf_static)."""
        return compose(self.tf.lookup('map', 'odom').pose, pose)

    def _deliver_ekf(self, method: str, msg) -> None:
        primary = True
        for estimator in self._estimators:
            step = getattr(estimator, method)(msg)
            if primary:   # the primary EKF's /tf is what the follower reads
                for topic, out in step.outputs:
                    if topic == ekf.TF:
                        self.tf.store(out, False)
            primary = False

    def _on_scan(self, scan) -> None:
        msg = _as_delivered(self._sim_messages.scan(scan), 'sensor_msgs/msg/LaserScan')
        landmarks = next(out for topic, out in self.detector.on_scan(msg).outputs
                         if topic == detector.LANDMARKS)
        for landmark in landmarks.landmarks:
            _as_delivered(landmark, 'robmovil_msgs/msg/Landmark')
        values = np.array([(lm.range, lm.bearing) for lm in landmarks.landmarks],
                          dtype=float).reshape(-1, 2)
        self._record_landmarks(scan.stamp, values, self._lidar_truth(values))
        self.ekf_inputs.append(('landmarks', landmarks, self.sim.step_count))
        self._deliver_ekf('on_landmarks', landmarks)

    def _on_landmark_scan(self, scan) -> None:
        """The landmark sensor's scan, as the /landmarks message, straight to the EKFs."""
        landmarks = self._sim_messages.landmarks(scan)
        for landmark in landmarks.landmarks:
            _as_delivered(landmark, 'robmovil_msgs/msg/Landmark')
        values = np.array([(lm.range, lm.bearing) for lm in landmarks.landmarks],
                          dtype=float).reshape(-1, 2)
        self._record_landmarks(scan.stamp, values, np.array(scan.truth, dtype=int))
        self.ekf_inputs.append(('landmarks', landmarks, self.sim.step_count))
        self._deliver_ekf('on_landmarks', landmarks)

    def _record_landmarks(self, stamp: float, values, truth) -> None:
        self._scan_t.append(stamp)
        self._scan_delivered.append(self.sim.time)
        self._scan_truth.append(self.sim.pose)
        self._scan_count.append(len(values))
        self._landmarks.append(values)
        self._landmark_truth.append(truth)

    def _lidar_truth(self, values) -> np.ndarray:
        """Truth indices of LiDAR detections (module doc), placed with the true pose now."""
        truth = np.full(len(values), -1, dtype=int)
        if not len(values):
            return truth
        x, y, yaw = self.sim.pose.tolist()
        px = x + values[:, 0] * np.cos(yaw + values[:, 1])
        py = y + values[:, 0] * np.sin(yaw + values[:, 1])
        posts, cylinders = self._truth_posts, self._truth_cylinders
        if len(posts):
            d = np.hypot(px[:, None] - posts[None, :, 0], py[:, None] - posts[None, :, 1])
            nearest = d.argmin(axis=1)
            close = d[np.arange(len(values)), nearest] <= TRUTH_RADIUS
            truth[close] = nearest[close]
        if len(cylinders):
            edge = np.hypot(px[:, None] - cylinders[None, :, 0],
                            py[:, None] - cylinders[None, :, 1]) - 0.5 * cylinders[None, :, 2]
            unmapped = (truth == -1) & (np.abs(edge).min(axis=1) <= TRUTH_RADIUS)
            truth[unmapped] = -2
        return truth

    # ------------------------------------------------------------------ output
    def trace(self) -> Trace:
        """What was recorded so far, as arrays (copies)."""
        follower_ = self.follower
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
            landmarks=tuple(self._landmarks), map_to_odom=self.sim.map_to_odom,
            posts=self.sim.posts.copy(), waypoints=follower_.waypoints.copy(),
            total_waypoints=follower_.total, started_at=follower_.started_at,
            finished_at=follower_.finished_at, reached_at=tuple(follower_.reached_at),
            duration=self.sim.time, pose_source=self.config.pose_source,
            control=self.config.control, ekf_inputs=tuple(self.ekf_inputs),
            landmark_truth=tuple(np.array(t, dtype=int) for t in self._landmark_truth),
            **self._outcomes(), map_posts=self._map_posts.copy())

    def _outcomes(self) -> dict:
        """The primary EKF's outcome of every detection, by scan (the updates of a scan are
        one per detection, in detection order)."""
        outcomes = self._primary.outcomes
        statuses, posts = [], []
        for stamp, values in zip(self._scan_t, self._landmarks):
            updates = outcomes.get(round(float(stamp) * 1e9))
            if updates is None or len(updates) != len(values):
                statuses.append(np.array([NOT_APPLIED] * len(values), dtype=object))
                posts.append(np.full(len(values), -1, dtype=int))
            else:
                statuses.append(np.array([u.status for u in updates], dtype=object))
                posts.append(np.array([u.post if u.status == ACCEPTED else -1
                                       for u in updates], dtype=int))
        return dict(landmark_status=tuple(statuses), landmark_post=tuple(posts))


def _scheduled(rows, t: float) -> tuple:
    """(vx, vy, wz) of the last schedule row that started at or before t."""
    current = rows[0]
    for row in rows:
        if row[0] <= t + 1e-9:
            current = row
    return tuple(float(v) for v in current[1:4])


def replay_estimator(trace: Trace, config: EkfConfig, initial_pose=None,
                     name: str = 'replay') -> EstimatorTrace:
    """Run another EKF on a recorded run's EKF inputs (its odometry and landmark messages, in
    the order the run's EKFs took them), offline: replaying a configuration that was in the
    run reproduces its EstimatorTrace exactly. For tuning a filter without simulating again.
    initial_pose (map) None: the run's start pose, map -> odom (+) the first odometry pose."""
    if not isinstance(config, EkfConfig):
        raise ConfigError(f'config must be an EkfConfig, got {type(config).__name__}')
    from .bags import typestore
    tf = TransformTree(lambda _text: None)
    messages = RosbagsMessages(typestore())
    frames = _node_config(sim)
    tf.store(sim.SimMessages(frames, messages).static_transforms((0.0, 0.0, 0.0),
                                                                 trace.map_to_odom), True)
    estimator = _Estimator(name, config, check.pose('initial_pose', initial_pose), messages,
                           tf, trace.posts)
    inputs = list(trace.ekf_inputs)
    for i, (kind, msg, instant) in enumerate(inputs):
        if kind == 'odometry':
            estimator.on_odometry(msg)
        else:
            estimator.on_landmarks(msg)
        last_of_instant = i + 1 == len(inputs) or inputs[i + 1][2] != instant
        if last_of_instant and estimator.processor.started and \
                any(k == 'odometry' and n == instant for k, _, n in inputs[max(0, i - 2):i + 1]):
            estimator.record()   # as the run recorded: after the instant's odometry and scan
    return estimator.trace()


def run_pipeline(config: PipelineConfig | None = None, **changes) -> Trace:
    """Pipeline(replace(config, **changes)).run(): one call for an experiment."""
    config = PipelineConfig() if config is None else config
    if changes:
        config = dataclasses.replace(config, **changes)
    return Pipeline(config).run()
