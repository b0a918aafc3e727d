"""Per-axis proportional waypoint follower for the omnidirectional platform (the seed's item 2).

The node calls ``WaypointFollower.compute(pose, t)`` at a fixed rate with the robot's pose
in ``map`` (odometry or the EKF's ``map -> base_link_ekf``) and publishes the returned
body twist on ``/robot/cmd_vel``. Per call:

1. errors in map:  e_x = x_g - x,  e_y = y_g - y,  e_theta = wrap(theta_g - theta) in (-pi, pi]
2. advance when ||(e_x, e_y)|| < position_tolerance AND |e_theta| < angle_tolerance
   (strict). At most ONE waypoint is passed per call, as in the seed: after advancing,
   the errors are recomputed against the new goal and the command heads there, but the
   new goal is only tested on the next call, even if the robot already satisfies it.
3. position error rotated into base_link, (e_rx, e_ry) = R(theta)^T (e_x, e_y)
4. command vx = kp_x e_rx,  vy = kp_y e_ry,  wz = kp_theta e_theta  (base_link, REP 103)
5. the whole (vx, vy, wz) scaled by one factor <= 1 so that hypot(vx, vy) <=
   max_linear_speed and |wz| <= max_angular_speed: the direction of the command is kept.

The lap starts at the waypoint nearest the first pose (``start``; ``compute`` starts by
itself on its first valid pose) and visits all N waypoints once in order, wrapping past
the end of the list; ``loops`` repeats that lap. When all ``N * loops`` are reached the
follower commands zero for good and reports ``done``.

The motor limit is not handled here: the node that turns the twist into wheel speeds
applies ``kinematics.feasible_wheel_speeds``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError
from .geometry import wrap_angle
from .trajectory import nearest_waypoint_index

# ControlOutput.status values.
TRACKING = 'tracking'        # heading for the goal
DONE = 'done'                # every waypoint of every loop reached: zero command
REJECTED = 'rejected'        # the pose was unusable: zero command, progress unchanged
STALE_POSE = 'stale_pose'    # the pose is older than pose_timeout: zero command
HOLDING = 'holding'          # the caller asked for a stop (hold): zero command


@dataclass(frozen=True)
class FollowerConfig:
    """Follower parameters; defaults are the seed's table and run command, plus speed limits.

    All values may change at run time through ``WaypointFollower.reconfigure``."""

    kp_x: float = 1.0                  # [1/s] vx per metre of base_link x error
    kp_y: float = 1.0                  # [1/s] vy per metre of base_link y error
    kp_theta: float = 1.0              # [1/s] wz per radian of heading error
    position_tolerance: float = 0.1    # [m] goal reached when ||e_pos|| is below this ...
    angle_tolerance: float = 0.15      # [rad] ... and |e_theta| is below this
    max_linear_speed: float = 0.5      # [m/s] bound on hypot(vx, vy); math.inf disables
    max_angular_speed: float = 1.0     # [rad/s] bound on |wz|; math.inf disables
    loops: int = 1                     # laps of the whole waypoint list
    pose_timeout: float = 0.5          # [s] an older pose (compute's pose_age) stops the robot:
    #                                    ten 20 Hz encoder periods; math.inf disables

    def __post_init__(self):
        for name in ('kp_x', 'kp_y', 'kp_theta', 'position_tolerance', 'angle_tolerance'):
            value = getattr(self, name)
            # Zero is refused as well: a zero gain or tolerance means a goal never reached.
            if not _is_real(value) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f'{name} must be a positive finite number, got {value!r}')
        for name in ('max_linear_speed', 'max_angular_speed', 'pose_timeout'):
            value = getattr(self, name)
            if not _is_real(value) or math.isnan(value) or value <= 0:
                raise ConfigError(f'{name} must be positive (math.inf disables it), got {value!r}')
        loops = self.loops
        if not _is_real(loops) or not math.isfinite(loops) or loops != int(loops) or loops < 1:
            raise ConfigError(f'loops must be a whole number >= 1, got {loops!r}')
        # ROS integer parameters may arrive as 2.0 from YAML/launch files; store an int.
        object.__setattr__(self, 'loops', int(loops))

    def replace(self, **changes) -> 'FollowerConfig':
        """A validated copy with ``changes``; ConfigError names an unknown or invalid field."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ConfigError(f'unknown follower parameter {unknown[0]!r}; '
                              f'known: {", ".join(sorted(known))}')
        return dataclasses.replace(self, **changes)


def _is_real(value) -> bool:
    # bool is an int subclass; True as a gain is a caller's mistake, not 1.0.
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def map_error_to_robot(error_xy, theta):
    """Rotate a map-frame position error (e_x, e_y) [m] into base_link: R(theta)^T e.

    ``theta`` [rad] is the robot's heading in map. Broadcasts: ``error_xy`` (..., 2) with a
    scalar or (...,) ``theta``; returns the same shape as ``error_xy``."""
    e = np.asarray(error_xy, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([c * e[..., 0] + s * e[..., 1], -s * e[..., 0] + c * e[..., 1]], axis=-1)


def limit_twist(twist, max_linear_speed: float, max_angular_speed: float):
    """Scale the whole body twist (vx [m/s], vy [m/s], wz [rad/s]) by one factor in [0, 1]
    so that hypot(vx, vy) <= max_linear_speed and |wz| <= max_angular_speed.

    Returns (scaled twist as a (3,) array, scale). One factor for all three components
    keeps the commanded direction (and the ratio of turning to translating), unlike
    clipping each axis. A non-finite twist is replaced by zero with scale 0.0, so the
    result is always safe to publish. Raises ConfigError for a non-positive limit."""
    for name, limit in (('max_linear_speed', max_linear_speed),
                        ('max_angular_speed', max_angular_speed)):
        if not _is_real(limit) or math.isnan(limit) or limit <= 0:
            raise ConfigError(f'{name} must be positive (math.inf disables it), got {limit!r}')
    v = np.asarray(twist, dtype=float).reshape(3)
    if not np.all(np.isfinite(v)):
        return np.zeros(3), 0.0
    linear = math.hypot(v[0], v[1])
    angular = abs(v[2])
    scale = 1.0
    if linear > max_linear_speed:
        scale = max_linear_speed / linear
    if angular * scale > max_angular_speed:
        scale = max_angular_speed / angular
    return v * scale, scale


@dataclass(frozen=True, eq=False)
class ControlOutput:
    """What one ``compute`` call decided. Frames: twist and error_robot in base_link,
    error_map in map. Never contains NaN."""

    twist: np.ndarray          # (vx [m/s], vy [m/s], wz [rad/s]) in base_link, to publish
    goal_index: int | None     # index into the waypoint list of the goal, None before start
    goal: np.ndarray | None    # that waypoint (x [m], y [m], theta [rad]) in map
    reached: int               # waypoints reached so far, over all loops
    total: int                 # waypoints to reach in all: N * loops
    error_map: np.ndarray      # (e_x [m], e_y [m], e_theta [rad]), position error in map
    error_robot: np.ndarray    # (e_rx [m], e_ry [m], e_theta [rad]), position error in base_link
    limited: bool              # the command was scaled down by the speed limits
    scale: float               # the factor applied (1.0 unless limited; 0.0 on a zero command)
    advanced: bool             # a waypoint was reached in this call
    done: bool                 # the whole run is over; the twist is zero
    status: str                # TRACKING, DONE, REJECTED, STALE_POSE or HOLDING
    reason: str = ''           # why the command is zero, for REJECTED / STALE_POSE / HOLDING

    @property
    def position_error(self) -> float:
        """||(e_x, e_y)|| [m], the same in either frame."""
        return math.hypot(self.error_map[0], self.error_map[1])


@dataclass
class _Progress:
    start_index: int | None = None   # waypoint the lap began at; None = not started
    reached: int = 0
    started_at: float | None = None  # t of the first compute after start [s], if given
    finished_at: float | None = None  # t of the call that reached the last waypoint [s]
    reached_at: list = field(default_factory=list)  # t of each reached waypoint, if given


class WaypointFollower:
    """Follows a closed list of map-frame waypoints with a per-axis P controller.

    ``waypoints``: (N, 3) array-like of (x [m], y [m], theta [rad]) in map, N >= 1, visited
    cyclically from the start index. Not thread-safe: call from one executor thread."""

    def __init__(self, waypoints, config: FollowerConfig | None = None):
        points = np.array(waypoints, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 1:
            raise ConfigError(f'waypoints must be an (N, 3) array with N >= 1, got shape {points.shape}')
        if not np.all(np.isfinite(points)):
            raise ConfigError('waypoints must be finite, got NaN or inf')
        points[:, 2] = wrap_angle(points[:, 2])
        points.flags.writeable = False
        self._waypoints = points
        self._waypoint_rows = points.tolist()   # the same, as floats for the scalar hot path
        self._config = config if config is not None else FollowerConfig()
        if not isinstance(self._config, FollowerConfig):
            raise ConfigError(f'config must be a FollowerConfig, got {type(self._config).__name__}')
        self._progress = _Progress()

    # --- state -------------------------------------------------------------------------
    @property
    def waypoints(self) -> np.ndarray:
        """(N, 3) read-only waypoints in map (headings wrapped to (-pi, pi])."""
        return self._waypoints

    @property
    def config(self) -> FollowerConfig:
        return self._config

    @property
    def started(self) -> bool:
        return self._progress.start_index is not None

    @property
    def start_index(self) -> int | None:
        """Index of the first goal of the lap, None before start."""
        return self._progress.start_index

    @property
    def reached(self) -> int:
        """Waypoints reached so far, over all loops."""
        return self._progress.reached

    @property
    def total(self) -> int:
        """Waypoints to reach in all: N * loops."""
        return len(self._waypoints) * self._config.loops

    @property
    def done(self) -> bool:
        return self.started and self._progress.reached >= self.total

    @property
    def goal_index(self) -> int | None:
        """Index of the current goal (the last one reached once done), None before start."""
        if not self.started:
            return None
        steps = min(self._progress.reached, self.total - 1)
        return (self._progress.start_index + steps) % len(self._waypoints)

    @property
    def goal(self) -> np.ndarray | None:
        index = self.goal_index
        return None if index is None else self._waypoints[index].copy()

    @property
    def started_at(self) -> float | None:
        """t [s] of the first compute of the run, when the caller passes t."""
        return self._progress.started_at

    @property
    def finished_at(self) -> float | None:
        """t [s] of the compute that reached the last waypoint, when the caller passes t."""
        return self._progress.finished_at

    @property
    def reached_at(self) -> list:
        """t [s] at which each waypoint was reached, in order (only calls that passed t)."""
        return list(self._progress.reached_at)

    # --- commands ----------------------------------------------------------------------
    def start(self, pose) -> int:
        """Begin the run at the waypoint nearest ``pose`` (x [m], y [m], theta [rad] in map).

        Forgets any previous progress; returns the start index. Raises ValueError for a
        non-finite or malformed pose (``compute`` checks first, so it never raises)."""
        p = _as_pose(pose)
        if p is None:
            raise ValueError(f'start pose must be three finite numbers, got {pose!r}')
        self._progress = _Progress(start_index=nearest_waypoint_index(self._waypoints, p))
        return self._progress.start_index

    def reset(self) -> None:
        """Forget all progress; the next ``compute`` (or ``start``) starts again."""
        self._progress = _Progress()

    def reconfigure(self, **changes) -> FollowerConfig:
        """Change parameters at run time, keeping the progress (start index, waypoints reached).

        All-or-nothing: an unknown name or invalid value raises ConfigError with one line
        naming the field and nothing changes. Lowering ``loops`` below the laps already
        driven ends the run (done); raising it after done resumes the next lap."""
        self._config = self._config.replace(**changes)
        return self._config

    def hold(self, reason: str = 'hold requested') -> ControlOutput:
        """A zero command with the current progress, for when the node must stop the robot
        (stale pose, shutdown, pause). Progress is unchanged."""
        return self._zero_output(HOLDING, reason)

    def compute(self, pose, t: float | None = None, pose_age: float | None = None) -> ControlOutput:
        """One control step for the robot's ``pose`` (x [m], y [m], theta [rad]) in map.

        ``t`` [s] (optional) is only recorded (start, finish and per-waypoint times).
        ``pose_age`` [s] (optional): how old the pose is; above ``pose_timeout`` the result
        is a zero command and the pose is not used, not even to advance. A malformed or
        non-finite pose gives a zero command with status REJECTED. Never raises."""
        p = _as_pose(pose)
        if p is None:
            return self._zero_output(REJECTED, 'pose is not three finite numbers')
        if pose_age is not None:
            age = float(pose_age) if _is_real(pose_age) else math.nan
            if not age <= self._config.pose_timeout:   # NaN age counts as stale
                return self._zero_output(
                    STALE_POSE, f'pose is {age:.3g} s old (timeout {self._config.pose_timeout:.3g} s)')
        if not self.started:
            self.start(p)
        progress = self._progress
        if progress.started_at is None and t is not None:
            progress.started_at = float(t)

        error_map = self._error_map(p)
        if self.done:
            return self._output(np.zeros(3), error_map, p[2], 0.0, advanced=False, status=DONE)

        config = self._config
        advanced = False
        if (math.hypot(error_map[0], error_map[1]) < config.position_tolerance
                and abs(error_map[2]) < config.angle_tolerance):
            progress.reached += 1
            advanced = True
            if t is not None:
                progress.reached_at.append(float(t))
            if self.done:
                progress.finished_at = None if t is None else float(t)
                return self._output(np.zeros(3), error_map, p[2], 0.0, advanced=True, status=DONE)
            error_map = self._error_map(p)   # head for the new goal in this same step

        # Steps 3-5 in scalars (map_error_to_robot and limit_twist, inlined): this runs at
        # the control rate on 3-vectors, where numpy's per-call overhead dominates.
        e_x, e_y, e_theta = error_map
        c, s = math.cos(p[2]), math.sin(p[2])
        e_rx, e_ry = c * e_x + s * e_y, -s * e_x + c * e_y
        vx, vy, wz = config.kp_x * e_rx, config.kp_y * e_ry, config.kp_theta * e_theta
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(wz)):
            twist, scale = np.zeros(3), 0.0
        else:
            linear, angular, scale = math.hypot(vx, vy), abs(wz), 1.0
            if linear > config.max_linear_speed:
                scale = config.max_linear_speed / linear
            if angular * scale > config.max_angular_speed:
                scale = config.max_angular_speed / angular
            twist = np.array((vx * scale, vy * scale, wz * scale))
        return self._output(twist, error_map, p[2], scale, advanced=advanced, status=TRACKING,
                            error_robot=(e_rx, e_ry))

    # --- helpers -----------------------------------------------------------------------
    def _error_map(self, p) -> tuple:
        """(e_x, e_y, e_theta) to the current goal, as floats (p: the pose as floats)."""
        goal = self._waypoint_rows[self.goal_index]
        return (goal[0] - p[0], goal[1] - p[1], wrap_angle(goal[2] - p[2]))

    def _output(self, twist, error_map, theta, scale, *, advanced, status, reason='',
                error_robot=None) -> ControlOutput:
        e_x, e_y, e_theta = error_map
        if error_robot is None:
            c, s = math.cos(theta), math.sin(theta)
            error_robot = (c * e_x + s * e_y, -s * e_x + c * e_y)
        index = self.goal_index
        return ControlOutput(
            twist=twist, goal_index=index, goal=self._waypoints[index].copy(),
            reached=self._progress.reached, total=self.total,
            error_map=np.array(error_map), error_robot=np.array((*error_robot, e_theta)),
            limited=scale < 1.0 and status == TRACKING, scale=scale,
            advanced=advanced, done=self.done, status=status, reason=reason)

    def _zero_output(self, status: str, reason: str) -> ControlOutput:
        index = self.goal_index
        return ControlOutput(
            twist=np.zeros(3), goal_index=index,
            goal=None if index is None else self._waypoints[index].copy(),
            reached=self._progress.reached, total=self.total,
            error_map=np.zeros(3), error_robot=np.zeros(3),
            limited=False, scale=0.0, advanced=False, done=self.done,
            status=status, reason=reason)


def _as_pose(pose) -> list | None:
    """The pose as three finite Python floats, or None if it is not one."""
    if isinstance(pose, np.ndarray) and pose.shape == (3,) and pose.dtype.kind == 'f':
        values = pose.tolist()   # the usual case, without numpy's validation calls
        return values if all(map(math.isfinite, values)) else None
    try:
        p = np.asarray(pose, dtype=float)
    except (TypeError, ValueError):
        return None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return None
    return p.tolist()
