"""trajectory_follower_node's logic: its parameters and configuration, and its processor:
at each control tick, the robot's pose in map from TF (per pose_source) -> a Twist towards the
current waypoint (core.control.WaypointFollower), the goal and the count of waypoints reached
when they change, and the waypoints when the trajectory changes. Times are node-clock
nanoseconds, passed in; the node owns the timer and the TF subscriptions."""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..core.control import (DONE, HOLDING, REJECTED, STALE_POSE, ControlOutput, FollowerConfig,
                            WaypointFollower)
from ..core.errors import ConfigError
from ..core.trajectory import DIRECTIONS, SquareConfig
from .messages import Step, set_pose, stamp_msg
from .names import frame_prefix_param, prefixed
from .params import Param

NODE_NAME = 'trajectory_follower'
EXECUTABLE = 'trajectory_follower_node'
CONFIG_FILE = 'trajectory_follower.yaml'   # config/: its defaults, generated from PARAMS
CMD_VEL, WAYPOINTS = '/robot/cmd_vel', '/trajectory_waypoints'
GOAL, REACHED = '/trajectory/goal', '/trajectory/waypoints_reached'
TWIST_T, POSE_ARRAY_T = 'geometry_msgs/msg/Twist', 'geometry_msgs/msg/PoseArray'
POSE_STAMPED_T, POSE_T, INT32_T = ('geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/Pose',
                                   'std_msgs/msg/Int32')
POSE_SOURCES = ('odom', 'ekf')
_F = FollowerConfig()
_S = SquareConfig()

PARAMS = [
    Param('control_rate', 20.0, 'Control loop rate, on the node clock (follows use_sim_time) [Hz]',
          (0.1, 1000.0), read_only=True),
    Param('pose_source', 'odom',
          'Pose followed: odom = map -> odom -> base_frame (odometry), '
          'ekf = map -> ekf_frame (the EKF); switchable at run time, keeps the progress',
          choices=POSE_SOURCES),
    Param('map_frame', 'map', 'Fixed frame of the waypoints and of the pose', read_only=True),
    Param('base_frame', 'base_link', 'Robot frame of the odometry (pose_source odom)',
          read_only=True),
    Param('ekf_frame', 'base_link_ekf', 'Robot frame of the EKF (pose_source ekf)',
          read_only=True),
    frame_prefix_param(),
    Param('pose_timeout', _F.pose_timeout,
          'A pose older than this (node clock now - TF stamp) stops the robot [s]', (0.0, 3600.0)),
    Param('half_side', _S.half_side,
          'HALF side of the square, corners (+-h, +-h) in map; 2.0 = the seed, 1.0 = the course '
          'statement\'s 2 m side; a change restarts the lap [m]', (0.0, 1000.0)),
    Param('waypoints_per_side', _S.per_side,
          'Waypoints per side (end corner included); a change restarts the lap', (1, 100_000)),
    Param('direction', _S.direction, 'Direction of travel seen from +z; a change restarts the lap',
          choices=DIRECTIONS),
    Param('loops', _F.loops, 'Laps of the square before holding still', (1, 1_000_000)),
    Param('kp_x', _F.kp_x, 'vx per metre of base_link x error [1/s]', (0.0, 1000.0)),
    Param('kp_y', _F.kp_y, 'vy per metre of base_link y error [1/s]', (0.0, 1000.0)),
    Param('kp_theta', _F.kp_theta, 'wz per radian of heading error [1/s]', (0.0, 1000.0)),
    Param('position_tolerance', _F.position_tolerance,
          'A waypoint is reached within this distance ... [m]', (0.0, 100.0)),
    Param('angle_tolerance', _F.angle_tolerance, '... and within this heading error [rad]',
          (0.0, math.pi)),
    Param('max_linear_speed', _F.max_linear_speed,
          'Bound on hypot(vx, vy); the whole twist is scaled to keep its direction [m/s]',
          (0.0, 1000.0)),
    Param('max_angular_speed', _F.max_angular_speed,
          'Bound on |wz|; the whole twist is scaled to keep its direction [rad/s]', (0.0, 1000.0)),
]

SHAPE_PARAMS = {'half_side', 'waypoints_per_side', 'direction'}
FOLLOWER_PARAMS = {'pose_timeout', 'loops', 'kp_x', 'kp_y', 'kp_theta', 'position_tolerance',
                   'angle_tolerance', 'max_linear_speed', 'max_angular_speed'}


@dataclass(frozen=True)
class FollowerNodeConfig:
    square: SquareConfig
    follower: FollowerConfig
    control_rate: float
    pose_source: str
    map_frame: str
    base_frame: str
    ekf_frame: str

    @property
    def pose_frame(self) -> str:
        """The robot frame looked up in map_frame for the current pose_source."""
        return self.base_frame if self.pose_source == 'odom' else self.ekf_frame


def build_config(v: dict) -> FollowerNodeConfig:
    square = SquareConfig(half_side=v['half_side'], per_side=v['waypoints_per_side'],
                          direction=v['direction'])
    follower = FollowerConfig(**{name: v[name] for name in FOLLOWER_PARAMS})
    if not (math.isfinite(v['control_rate']) and v['control_rate'] > 0):
        raise ConfigError(f"control_rate must be positive, got {v['control_rate']!r}")
    for name in ('map_frame', 'base_frame', 'ekf_frame'):
        if not v[name]:
            raise ConfigError(f'{name} must not be empty')
    for name in ('base_frame', 'ekf_frame'):
        if v[name] == v['map_frame']:
            raise ConfigError(f'{name} must differ from map_frame {v["map_frame"]!r}')
    frames = prefixed({name: v[name] for name in ('map_frame', 'base_frame', 'ekf_frame')},
                      v['frame_prefix'])
    return FollowerNodeConfig(square, follower, v['control_rate'], v['pose_source'],
                              frames['map_frame'], frames['base_frame'], frames['ekf_frame'])


class FollowerProcessor:
    """`config` is the node's FollowerNodeConfig (on_parameters for changes); `tf` a
    TransformTree (lookup only)."""

    def __init__(self, config: FollowerNodeConfig, messages, tf):
        self.config = config
        self.messages = messages
        self.tf = tf
        self.follower = WaypointFollower(config.square.waypoints(), config.follower)
        self.last_output: ControlOutput | None = None
        self._published_goal = None        # (goal_index, reached) of the last goal published
        self._published_reached = None     # the last count published
        self._stopped = False              # the last step was a zero command for lack of a pose
        self._announced_done = False

    def start(self, now_ns: int) -> Step:
        """What the node publishes when it starts: the waypoints and the progress."""
        step = Step()
        self._waypoints(step, now_ns)
        self._progress(step, now_ns)
        return step

    def on_parameters(self, cfg: FollowerNodeConfig, changed: set, now_ns: int) -> Step:
        step = Step()
        self.config = cfg
        if changed & SHAPE_PARAMS:
            self.follower = WaypointFollower(cfg.square.waypoints(), cfg.follower)
            self._announced_done = False
            step.log('info', f'trajectory changed ({", ".join(sorted(changed & SHAPE_PARAMS))}): '
                             f'{cfg.square.count} waypoints, half side {cfg.square.half_side:g} m, '
                             f'{cfg.square.direction}; the lap restarts at the waypoint nearest '
                             'the next pose')
            self._waypoints(step, now_ns)
        elif changed & FOLLOWER_PARAMS:
            was_done = self.follower.done
            self.follower.reconfigure(**{n: getattr(cfg.follower, n) for n in FOLLOWER_PARAMS})
            if was_done and not self.follower.done:
                self._announced_done = False
        if 'pose_source' in changed:
            step.log('info', f'pose source is now {cfg.pose_source}: {cfg.map_frame} -> '
                             f'{cfg.pose_frame}')
        self._progress(step, now_ns)
        return step

    def on_control(self, now_ns: int) -> Step:
        """One control tick: the pose, the Twist, the progress."""
        step = Step()
        cfg = self.config
        now = now_ns * 1e-9   # [s] node clock (sim time if set)
        found = self.tf.lookup(cfg.map_frame, cfg.pose_frame)
        if found is None:
            out = self.follower.hold(f'no transform {cfg.map_frame} -> {cfg.pose_frame}')
            step.log('warn', f'robot stopped: {out.reason} (pose_source {cfg.pose_source})',
                     key='no_pose', throttle=2.0)
        elif math.isinf(found.stamp):     # only static edges: a pose that never goes stale
            out = self.follower.compute(found.pose, now)
        elif found.stamp - now > cfg.follower.pose_timeout:
            out = self.follower.hold(
                f'pose {cfg.map_frame} -> {cfg.pose_frame} stamped {found.stamp - now:.3g} s in '
                'the future (do the clocks agree? use_sim_time?)')
            step.log('warn', f'robot stopped: {out.reason}', key='future_pose', throttle=2.0)
        else:
            out = self.follower.compute(found.pose, now, pose_age=now - found.stamp)
            if out.status == STALE_POSE:
                step.log('warn', f'robot stopped: {cfg.map_frame} -> {cfg.pose_frame} '
                                 f'{out.reason}', key='stale_pose', throttle=2.0)
            elif out.status == REJECTED:
                step.log('warn', f'robot stopped: {out.reason}', key='rejected_pose',
                         throttle=2.0)
        stopped = out.status in (HOLDING, STALE_POSE, REJECTED)
        if self._stopped and not stopped:
            step.log('info', f'fresh pose from {cfg.map_frame} -> {cfg.pose_frame}: moving again',
                     key='moving_again', throttle=2.0)
        self._stopped = stopped
        self.last_output = out
        twist = self.messages.new(TWIST_T)
        twist.linear.x, twist.linear.y, twist.angular.z = (float(out.twist[0]),
                                                           float(out.twist[1]),
                                                           float(out.twist[2]))
        step.publish(CMD_VEL, twist)
        self._progress(step, now_ns)
        if out.status == DONE and not self._announced_done:
            self._announced_done = True
            started, finished = self.follower.started_at, self.follower.finished_at
            duration = '' if started is None or finished is None \
                else f' in {finished - started:.1f} s'
            step.log('info', f'trajectory complete: {out.reached} waypoints reached{duration}; '
                             'holding')
        return step

    # --- outputs --------------------------------------------------------------------------------
    def _waypoints(self, step: Step, now_ns: int) -> None:
        msg = self.messages.new(POSE_ARRAY_T)
        msg.header.stamp = stamp_msg(self.messages, now_ns * 1e-9)
        msg.header.frame_id = self.config.map_frame
        poses = []
        for p in self.follower.waypoints:
            pose = self.messages.new(POSE_T)
            set_pose(pose, p)
            poses.append(pose)
        msg.poses = poses
        step.publish(WAYPOINTS, msg)

    def _progress(self, step: Step, now_ns: int) -> None:
        """The goal and the reached count, each when it changed (both topics are latched)."""
        follower = self.follower
        goal_state = (follower.goal_index, follower.reached)   # done re-sends the last goal
        if follower.started and goal_state != self._published_goal:
            goal = self.messages.new(POSE_STAMPED_T)
            goal.header.stamp = stamp_msg(self.messages, now_ns * 1e-9)
            goal.header.frame_id = self.config.map_frame
            set_pose(goal.pose, follower.goal)
            step.publish(GOAL, goal)
            if follower.reached == 0:
                step.log('info', f'lap starts at waypoint {follower.goal_index} '
                                 f'({goal.pose.position.x:.3g}, {goal.pose.position.y:.3g}), the '
                                 f'nearest to the robot; {follower.total} waypoints to reach')
        self._published_goal = goal_state if follower.started else None
        if follower.reached != self._published_reached:
            self._published_reached = follower.reached
            reached = self.messages.new(INT32_T)
            reached.data = int(follower.reached)
            step.publish(REACHED, reached)
