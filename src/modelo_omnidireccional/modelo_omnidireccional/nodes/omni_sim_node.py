"""omni_sim_node: the built-in stand-in for the course's CoppeliaSim scene, same topics and frames.

Subscribes  /robot/{front_left,front_right,rear_left,rear_right}_wheel/cmd_vel (std_msgs/Float64, rad/s)
Publishes   /robot/encoders (robmovil_msgs/MultiEncoderTicks, 20 Hz)
            /robot/front_laser/scan (sensor_msgs/LaserScan, frame front_laser, 10 Hz)
            /posts (geometry_msgs/PoseArray in map, transient-local)
            /robot/ground_truth (nav_msgs/Odometry in map, child base_link_gt, 50 Hz)
            /tf: odom -> base_link_gt;  /tf_static: map -> odom, base_link -> front_laser
            /clock (rosgraph_msgs/Clock): the simulation time, for nodes run with use_sim_time

The simulator core is stepped from a wall-clock timer so that sim time runs `real_time_factor`
times faster than wall time. This node is the clock: it always runs on wall time itself.
"""
from __future__ import annotations

import array
import math
import time
from dataclasses import dataclass

from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from robmovil_msgs.msg import MultiEncoderTicks
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from ..core.errors import ConfigError
from ..core.kinematics import WHEEL_NAMES
from ..core.simulator import Simulator, load_world
from ..core.simulator.world import default_world_path
from ..ros import qos
from ..ros.conversions import pose_msg, seconds_to_stamp, transform_stamped
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, Param, ParameterError

PARAMS = [
    Param('world', '', 'World file (YAML); empty: the default course-scene stand-in',
          read_only=True),
    Param('seed', -1, 'Random seed; -1: the world file\'s', (-1, 2**31 - 1), read_only=True),
    Param('real_time_factor', 1.0, 'Simulated seconds per wall second', (0.01, 1000.0)),
    # Each tick publishes /clock to every node: 100 Hz of wall time keeps that load low while
    # the clock still advances in 4 x 10 ms = 40 ms steps at a real-time factor of 4.
    Param('step_period', 0.01, 'Wall period of the stepping timer, and of /clock [s]',
          (1e-4, 0.1), read_only=True),
    Param('ground_truth_rate', 50.0, 'Rate of /robot/ground_truth (true pose in map) [Hz]',
          (1.0, 1000.0), read_only=True),
    # Every /tf subscriber receives this one too, so it is kept at the encoder rate.
    Param('ground_truth_tf_rate', 20.0, 'Rate of the TF odom -> base_link_gt [Hz]',
          (1.0, 1000.0), read_only=True),
    Param('publish_map_to_odom', True,
          'Publish map -> odom (the start pose) on /tf_static, as the course scene does; '
          'turn off when the EKF publishes it (REP 105 mode)', read_only=True),
    Param('map_frame', 'map', 'World frame', read_only=True),
    Param('odom_frame', 'odom', 'Odometry frame (its origin is the start pose)', read_only=True),
    Param('base_frame', 'base_link', 'Robot body frame', read_only=True),
    Param('ground_truth_frame', 'base_link_gt', 'Frame of the true body pose', read_only=True),
    Param('laser_frame', 'front_laser', 'Frame of the LiDAR scans', read_only=True),
]


@dataclass(frozen=True)
class SimNodeConfig:
    world: str
    seed: int
    real_time_factor: float
    step_period: float
    ground_truth_rate: float
    ground_truth_tf_rate: float
    publish_map_to_odom: bool
    frames: dict


def build_config(v: dict) -> SimNodeConfig:
    frames = {k: v[k] for k in ('map_frame', 'odom_frame', 'base_frame', 'ground_truth_frame',
                                'laser_frame')}
    for name, frame in frames.items():
        if not frame:
            raise ConfigError(f'{name} must not be empty')
    if not (math.isfinite(v['real_time_factor']) and v['real_time_factor'] > 0):
        raise ConfigError(f"real_time_factor must be positive, got {v['real_time_factor']!r}")
    return SimNodeConfig(v['world'] or str(default_world_path()), v['seed'],
                         v['real_time_factor'], v['step_period'], v['ground_truth_rate'],
                         v['ground_truth_tf_rate'], v['publish_map_to_odom'], frames)


class OmniSimNode(Node):
    def __init__(self, **kwargs):
        super().__init__('omni_sim', **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_change)
        cfg = self.params.config
        if self.get_parameter('use_sim_time').value:
            # The simulator is the clock; on sim time it would wait for itself forever.
            self.set_parameters([Parameter('use_sim_time', value=False)])
            self.get_logger().warn('use_sim_time ignored: this node publishes /clock')
        try:
            sim_config = load_world(cfg.world)
        except ConfigError as exc:
            raise ParameterError(f'world: {exc}') from None
        self.sim = Simulator(sim_config, seed=None if cfg.seed < 0 else cfg.seed)
        f = cfg.frames

        self.clock_pub = self.create_publisher(Clock, '/clock', qos.DEFAULT)
        self.encoder_pub = self.create_publisher(MultiEncoderTicks, '/robot/encoders',
                                                 qos.DEFAULT)
        self.scan_pub = self.create_publisher(LaserScan, '/robot/front_laser/scan', qos.DEFAULT)
        self.truth_pub = self.create_publisher(Odometry, '/robot/ground_truth', qos.DEFAULT)
        self.posts_pub = self.create_publisher(PoseArray, '/posts', qos.LATCHED)
        self.tf_pub = self.create_publisher(TFMessage, '/tf', qos.TF)
        self.tf_static_pub = self.create_publisher(TFMessage, '/tf_static', qos.TF_STATIC)
        for index, name in enumerate(WHEEL_NAMES):
            self.create_subscription(Float64, f'/robot/{name}_wheel/cmd_vel',
                                     lambda msg, i=index: self.on_wheel_command(i, msg),
                                     qos.DEFAULT)

        zero = seconds_to_stamp(0.0)
        static = [transform_stamped(f['base_frame'], f['laser_frame'], self.sim.laser_pose, zero)]
        if cfg.publish_map_to_odom:
            static.append(transform_stamped(f['map_frame'], f['odom_frame'],
                                            self.sim.map_to_odom, zero))
        self.tf_static_pub.publish(TFMessage(transforms=static))
        posts = PoseArray()
        posts.header.frame_id = f['map_frame']
        posts.header.stamp = zero
        posts.poses = [pose_msg((x, y, 0.0)) for x, y in self.sim.posts]
        self.posts_pub.publish(posts)

        self.truth_every = max(1, round(sim_config.physics_rate / cfg.ground_truth_rate))
        self.truth_tf_every = max(1, round(sim_config.physics_rate / cfg.ground_truth_tf_rate))
        self.anchor_wall = time.monotonic()
        self.anchor_sim = self.sim.time
        self.report_wall, self.report_sim = self.anchor_wall, self.anchor_sim
        self.publish_clock()
        self.create_timer(cfg.step_period, self.on_step_timer)
        self.get_logger().info(
            f'world {cfg.world}, seed {self.sim.seed}, {len(self.sim.posts)} posts, '
            f'real-time factor {cfg.real_time_factor:g}')

    def on_change(self, config: SimNodeConfig, changed: set[str]) -> None:
        if 'real_time_factor' in changed:   # re-anchor so sim time does not jump
            self.anchor_wall, self.anchor_sim = time.monotonic(), self.sim.time

    def on_wheel_command(self, wheel: int, msg: Float64) -> None:
        result = self.sim.set_wheel_command(wheel, msg.data)
        if not result.accepted:
            self.get_logger().warn(f'{WHEEL_NAMES[wheel]} wheel command refused: {result.reason}',
                                   throttle_duration_sec=2.0)

    # --- stepping -------------------------------------------------------------------------------
    def on_step_timer(self) -> None:
        cfg = self.params.config
        wall = time.monotonic()
        target = self.anchor_sim + cfg.real_time_factor * (wall - self.anchor_wall)
        # Never catch up more than a quarter of a wall second at once: if the machine cannot
        # keep the factor, sim time slows down instead of the node freezing in a backlog.
        max_steps = max(1, int(0.25 * cfg.real_time_factor / self.sim.dt))
        outputs = []
        while self.sim.time + 0.5 * self.sim.dt <= target and len(outputs) < max_steps:
            outputs.append(self.sim.step())
        if len(outputs) == max_steps and self.sim.time + self.sim.dt < target:
            self.get_logger().warn(
                f'cannot keep real_time_factor {cfg.real_time_factor:g}: running slower',
                throttle_duration_sec=10.0)
            self.anchor_wall, self.anchor_sim = wall, self.sim.time
        if not outputs:
            return
        self.publish_clock()
        for out in outputs:
            self.publish_step(out)
        if wall - self.report_wall >= 10.0:
            achieved = (self.sim.time - self.report_sim) / (wall - self.report_wall)
            self.get_logger().info(f'sim time {self.sim.time:.1f} s, real-time factor '
                                   f'{achieved:.2f} over the last {wall - self.report_wall:.0f} s')
            self.report_wall, self.report_sim = wall, self.sim.time

    def publish_clock(self) -> None:
        self.clock_pub.publish(Clock(clock=seconds_to_stamp(self.sim.time)))

    def publish_step(self, out) -> None:
        f = self.params.config.frames
        if out.encoders is not None:
            msg = MultiEncoderTicks()
            msg.header.stamp = seconds_to_stamp(out.encoders.stamp)
            msg.header.frame_id = f['base_frame']
            msg.ticks = out.encoders.ticks.astype(int).tolist()
            self.encoder_pub.publish(msg)
        if out.scan is not None:
            self.scan_pub.publish(self.scan_msg(out.scan))
        step = round(out.time / self.sim.dt)
        gt = out.ground_truth
        stamp = seconds_to_stamp(gt.stamp)
        if step % self.truth_every == 0:
            odom = Odometry()
            odom.header.stamp = stamp
            odom.header.frame_id = f['map_frame']
            odom.child_frame_id = f['ground_truth_frame']
            odom.pose.pose = pose_msg(gt.pose_map)
            odom.twist.twist.linear.x = float(gt.twist_body[0])
            odom.twist.twist.linear.y = float(gt.twist_body[1])
            odom.twist.twist.angular.z = float(gt.twist_body[2])
            self.truth_pub.publish(odom)
        if step % self.truth_tf_every == 0:
            self.tf_pub.publish(TFMessage(transforms=[
                transform_stamped(f['odom_frame'], f['ground_truth_frame'], gt.pose_odom, stamp)]))

    def scan_msg(self, scan) -> LaserScan:
        msg = LaserScan()
        msg.header.stamp = seconds_to_stamp(scan.stamp)
        msg.header.frame_id = self.params.config.frames['laser_frame']
        msg.angle_min, msg.angle_max = float(scan.angle_min), float(scan.angle_max)
        msg.angle_increment = float(scan.angle_increment)
        msg.time_increment, msg.scan_time = float(scan.time_increment), float(scan.scan_time)
        msg.range_min, msg.range_max = float(scan.range_min), float(scan.range_max)
        ranges = array.array('f')
        ranges.frombytes(scan.ranges.astype('<f4').tobytes())   # no per-element copy
        msg.ranges = ranges
        return msg


def main(args=None) -> int:
    return run(OmniSimNode, 'omni_sim_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
