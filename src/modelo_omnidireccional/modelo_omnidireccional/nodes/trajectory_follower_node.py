"""trajectory_follower_node: drives the robot once around the square of waypoints.

Subscribes  /tf, /tf_static (tf2_msgs/TFMessage): the robot's pose in map, chosen by pose_source
              odom: map -> base_link = (map -> odom) o (odom -> base_link)   (odometry)
              ekf:  map -> base_link_ekf                                      (the EKF)
Publishes   /robot/cmd_vel (geometry_msgs/Twist, base_link), every control period
            /trajectory_waypoints (geometry_msgs/PoseArray, map; latched): at start and on change
            /trajectory/goal (geometry_msgs/PoseStamped, map; latched): the current waypoint,
              whenever it changes
            /trajectory/waypoints_reached (std_msgs/Int32; latched): the count so far, whenever
              it changes

Control runs at control_rate on the node clock (so it follows /clock with use_sim_time). The lap
starts at the waypoint nearest the first fresh pose (core.control.WaypointFollower). A pose that
is missing, older than pose_timeout or stamped more than pose_timeout in the future (clocks that
disagree: check use_sim_time) gives a zero Twist and a throttled warning until fresh data
arrives; the progress is kept. When the lap (all loops) is done the node publishes a zero Twist
at the control rate and holds.

half_side is the HALF side: the default 2.0 gives the seed's corners (+-2, +-2), a 4 m side, on
which the course scene starts the robot; the course statement's "2 m side" is half_side 1.0.

Run-time changes (`ros2 param set`): gains, tolerances, speed limits, loops and pose_timeout
keep the progress (WaypointFollower.reconfigure); pose_source switches the pose at the next
control step, keeping the progress. half_side, waypoints_per_side and direction replace the
waypoints: the progress indices would mean nothing on the new list, so the lap RESTARTS at the
waypoint nearest the next fresh pose and /trajectory_waypoints is published again. Frame names
and control_rate are read-only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from geometry_msgs.msg import PoseArray, PoseStamped, Twist
from rclpy.node import Node
from std_msgs.msg import Int32

from ..core.control import (DONE, HOLDING, REJECTED, STALE_POSE, ControlOutput, FollowerConfig,
                            WaypointFollower)
from ..core.errors import ConfigError
from ..core.trajectory import DIRECTIONS, SquareConfig
from ..ros import qos
from ..ros.conversions import pose_msg
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, Param
from ..ros.tf_cache import TransformCache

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
    return FollowerNodeConfig(square, follower, v['control_rate'], v['pose_source'],
                              v['map_frame'], v['base_frame'], v['ekf_frame'])


class TrajectoryFollowerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('trajectory_follower', **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters)
        cfg = self.params.config
        self.follower = WaypointFollower(cfg.square.waypoints(), cfg.follower)
        self.tf = TransformCache(self)

        self.cmd_pub = self.create_publisher(Twist, '/robot/cmd_vel', qos.DEFAULT)
        self.waypoints_pub = self.create_publisher(PoseArray, '/trajectory_waypoints', qos.LATCHED)
        self.goal_pub = self.create_publisher(PoseStamped, '/trajectory/goal', qos.LATCHED)
        self.reached_pub = self.create_publisher(Int32, '/trajectory/waypoints_reached',
                                                 qos.LATCHED)

        self.last_output: ControlOutput | None = None
        self._published_goal = None        # (goal_index, reached) of the last goal published
        self._published_reached = None     # the last count published
        self._stopped = False              # the last step was a zero command for lack of a pose
        self._announced_done = False
        self.publish_waypoints()
        self.publish_progress()
        self.create_timer(1.0 / cfg.control_rate, self.on_control)

    # --- parameters -----------------------------------------------------------------------------
    def on_parameters(self, cfg: FollowerNodeConfig, changed: set[str]) -> None:
        log = self.get_logger()
        if changed & SHAPE_PARAMS:
            self.follower = WaypointFollower(cfg.square.waypoints(), cfg.follower)
            self._announced_done = False
            log.info(f'trajectory changed ({", ".join(sorted(changed & SHAPE_PARAMS))}): '
                     f'{cfg.square.count} waypoints, half side {cfg.square.half_side:g} m, '
                     f'{cfg.square.direction}; the lap restarts at the waypoint nearest the '
                     'next pose')
            self.publish_waypoints()
        elif changed & FOLLOWER_PARAMS:
            was_done = self.follower.done
            self.follower.reconfigure(**{n: getattr(cfg.follower, n) for n in FOLLOWER_PARAMS})
            if was_done and not self.follower.done:
                self._announced_done = False
        if 'pose_source' in changed:
            log.info(f'pose source is now {cfg.pose_source}: {cfg.map_frame} -> {cfg.pose_frame}')
        self.publish_progress()

    # --- control --------------------------------------------------------------------------------
    def on_control(self) -> None:
        cfg = self.params.config
        now = self.get_clock().now().nanoseconds * 1e-9   # [s] node clock (sim time if set)
        found = self.tf.lookup(cfg.map_frame, cfg.pose_frame)
        log = self.get_logger()
        if found is None:
            out = self.follower.hold(f'no transform {cfg.map_frame} -> {cfg.pose_frame}')
            log.warning(f'robot stopped: {out.reason} (pose_source {cfg.pose_source})',
                        throttle_duration_sec=2.0)
        elif math.isinf(found.stamp):     # only static edges: a pose that never goes stale
            out = self.follower.compute(found.pose, now)
        elif found.stamp - now > cfg.follower.pose_timeout:
            out = self.follower.hold(
                f'pose {cfg.map_frame} -> {cfg.pose_frame} stamped {found.stamp - now:.3g} s in '
                'the future (do the clocks agree? use_sim_time?)')
            log.warning(f'robot stopped: {out.reason}', throttle_duration_sec=2.0)
        else:
            out = self.follower.compute(found.pose, now, pose_age=now - found.stamp)
            if out.status == STALE_POSE:
                log.warning(f'robot stopped: {cfg.map_frame} -> {cfg.pose_frame} {out.reason}',
                            throttle_duration_sec=2.0)
            elif out.status == REJECTED:
                log.warning(f'robot stopped: {out.reason}', throttle_duration_sec=2.0)

        stopped = out.status in (HOLDING, STALE_POSE, REJECTED)
        if self._stopped and not stopped:
            log.info(f'fresh pose from {cfg.map_frame} -> {cfg.pose_frame}: moving again',
                     throttle_duration_sec=2.0)
        self._stopped = stopped
        self.last_output = out
        self.publish_twist(out.twist)
        self.publish_progress()
        if out.status == DONE and not self._announced_done:
            self._announced_done = True
            started, finished = self.follower.started_at, self.follower.finished_at
            duration = '' if started is None or finished is None \
                else f' in {finished - started:.1f} s'
            log.info(f'trajectory complete: {out.reached} waypoints reached{duration}; holding')

    # --- outputs --------------------------------------------------------------------------------
    def publish_twist(self, twist) -> None:
        msg = Twist()
        msg.linear.x, msg.linear.y, msg.angular.z = (float(twist[0]), float(twist[1]),
                                                     float(twist[2]))
        self.cmd_pub.publish(msg)

    def publish_waypoints(self) -> None:
        msg = PoseArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.params.config.map_frame
        msg.poses = [pose_msg(p) for p in self.follower.waypoints]
        self.waypoints_pub.publish(msg)

    def publish_progress(self) -> None:
        """The goal and the reached count, each when it changed (both topics are latched)."""
        follower = self.follower
        goal_state = (follower.goal_index, follower.reached)   # done re-sends the last goal
        if follower.started and goal_state != self._published_goal:
            goal = PoseStamped()
            goal.header.stamp = self.get_clock().now().to_msg()
            goal.header.frame_id = self.params.config.map_frame
            goal.pose = pose_msg(follower.goal)
            self.goal_pub.publish(goal)
            if follower.reached == 0:
                self.get_logger().info(
                    f'lap starts at waypoint {follower.goal_index} ({goal.pose.position.x:.3g}, '
                    f'{goal.pose.position.y:.3g}), the nearest to the robot; '
                    f'{follower.total} waypoints to reach')
        self._published_goal = goal_state if follower.started else None
        if follower.reached != self._published_reached:
            self._published_reached = follower.reached
            self.reached_pub.publish(Int32(data=int(follower.reached)))


def main(args=None) -> int:
    return run(TrajectoryFollowerNode, 'trajectory_follower_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
