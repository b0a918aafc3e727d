"""omni_odometry_node: Twist -> four wheel speeds, encoder ticks -> odometry and odom -> base_link.

Subscribes  /robot/cmd_vel (geometry_msgs/Twist, base_link)
            /robot/encoders (robmovil_msgs/MultiEncoderTicks, absolute ticks FL FR RL RR)
Publishes   /robot/{front_left,front_right,rear_left,rear_right}_wheel/cmd_vel (std_msgs/Float64, rad/s)
            /robot/odometry (nav_msgs/Odometry: pose in odom, twist in base_link, covariances)
            /tf (odom -> base_link, stamped with the encoder header stamp)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from robmovil_msgs.msg import MultiEncoderTicks
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from ..core.errors import ConfigError
from ..core.kinematics import WHEEL_NAMES, MecanumGeometry, feasible_wheel_speeds
from ..core.odometry import OdometryConfig, WheelOdometry
from ..ros import qos
from ..ros.conversions import (all_finite, covariance_6x6, pose_msg, stamp_to_seconds,
                               transform_stamped)
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, Param

PARAMS = [
    Param('wheel_radius', 0.05, 'Wheel radius r [m]', (1e-4, 10.0), read_only=True),
    Param('half_length', 0.175, 'Half wheelbase lx, centre to axle along x [m]', (1e-4, 10.0),
          read_only=True),
    Param('half_width', 0.175, 'Half track ly, centre to wheel along y [m]', (1e-4, 10.0),
          read_only=True),
    Param('ticks_per_revolution', 500, 'Encoder ticks per wheel revolution', (1, 10_000_000),
          read_only=True),
    Param('integration', 'exact', 'Odometry step: exact SE(2) arc, or the seed\'s Euler step',
          read_only=True, choices=('exact', 'euler')),
    Param('slip_std_x', 0.023, 'Slip noise along x per sqrt(metre rolled) [m/sqrt(m)]',
          (0.0, 10.0), read_only=True),
    Param('slip_std_y', 0.013, 'Slip noise along y per sqrt(metre rolled) [m/sqrt(m)]',
          (0.0, 10.0), read_only=True),
    Param('slip_std_yaw', 0.044, 'Slip noise in yaw per sqrt(metre rolled) [rad/sqrt(m)]',
          (0.0, 10.0), read_only=True),
    Param('max_plausible_wheel_speed', 31.2,
          'An encoder increment implying a faster wheel is a glitch and is not integrated [rad/s]',
          (1e-3, 1e6), read_only=True),
    Param('max_wheel_speed', 10.4,
          'Motor limit; infeasible commands are scaled as a whole to keep direction [rad/s]',
          (1e-3, 1e4)),
    Param('cmd_timeout', 0.5, 'Wheels are commanded to 0 when no Twist arrived for this long [s]',
          (1e-3, 3600.0)),
    Param('command_rate', 20.0, 'Rate at which wheel commands are re-sent to the motors [Hz]',
          (0.1, 1000.0), read_only=True),
    Param('odom_frame', 'odom', 'Frame of the odometry pose', read_only=True),
    Param('base_frame', 'base_link', 'Robot body frame', read_only=True),
    Param('publish_tf', True, 'Publish odom -> base_link on /tf', read_only=True),
]


@dataclass(frozen=True)
class OdometryNodeConfig:
    odometry: OdometryConfig
    max_wheel_speed: float
    cmd_timeout: float
    command_rate: float
    odom_frame: str
    base_frame: str
    publish_tf: bool


def build_config(v: dict) -> OdometryNodeConfig:
    geometry = MecanumGeometry(v['wheel_radius'], v['half_length'], v['half_width'],
                               v['ticks_per_revolution'])
    odometry = OdometryConfig(geometry=geometry, integration=v['integration'],
                              max_plausible_wheel_speed=v['max_plausible_wheel_speed'],
                              slip_std_per_sqrt_m=(v['slip_std_x'], v['slip_std_y'],
                                                   v['slip_std_yaw']))
    for name in ('max_wheel_speed', 'cmd_timeout', 'command_rate'):
        if not (math.isfinite(v[name]) and v[name] > 0):
            raise ConfigError(f'{name} must be positive, got {v[name]!r}')
    for name in ('odom_frame', 'base_frame'):
        if not v[name]:
            raise ConfigError(f'{name} must not be empty')
    return OdometryNodeConfig(odometry, v['max_wheel_speed'], v['cmd_timeout'],
                              v['command_rate'], v['odom_frame'], v['base_frame'],
                              v['publish_tf'])


class OmniOdometryNode(Node):
    def __init__(self, **kwargs):
        super().__init__('omni_odometry', **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config)
        cfg = self.params.config
        self.odometry = WheelOdometry(cfg.odometry)

        self.wheel_pubs = [self.create_publisher(Float64, f'/robot/{name}_wheel/cmd_vel',
                                                 qos.DEFAULT) for name in WHEEL_NAMES]
        self.odom_pub = self.create_publisher(Odometry, '/robot/odometry', qos.DEFAULT)
        self.tf_pub = self.create_publisher(TFMessage, '/tf', qos.TF)
        self.create_subscription(Twist, '/robot/cmd_vel', self.on_cmd_vel, qos.DEFAULT)
        self.create_subscription(MultiEncoderTicks, '/robot/encoders', self.on_encoders,
                                 qos.DEFAULT)

        self.wheel_command = np.zeros(4)
        self.last_cmd_time = None     # rclpy Time of the last valid Twist
        self.timed_out = True
        self.create_timer(1.0 / cfg.command_rate, self.on_command_timer)

    # --- commands -------------------------------------------------------------------------------
    def on_cmd_vel(self, msg: Twist) -> None:
        twist = (msg.linear.x, msg.linear.y, msg.angular.z)
        if not all_finite(twist):
            self.get_logger().warn(f'cmd_vel refused: non-finite value {twist}; wheels stopped',
                                   throttle_duration_sec=2.0)
            self.last_cmd_time = None
            self.send_wheels(np.zeros(4))
            return
        cfg = self.params.config
        with np.errstate(over='ignore', invalid='ignore'):   # an overflow is refused below
            command = feasible_wheel_speeds(cfg.odometry.geometry, twist, cfg.max_wheel_speed)
        if not all_finite(command.wheel_speeds):
            # Finite but so large (|v| ~ 1e307) that the wheel speeds overflow to inf, and
            # scaling inf to the limit gives NaN: no direction can be kept, so stop.
            self.get_logger().warn(
                f'cmd_vel refused: ({twist[0]:.3g}, {twist[1]:.3g}, {twist[2]:.3g}) overflows the '
                'wheel speeds; wheels stopped', throttle_duration_sec=2.0)
            self.last_cmd_time = None
            self.send_wheels(np.zeros(4))
            return
        if command.saturated:
            self.get_logger().warn(
                f'cmd_vel ({twist[0]:.3g}, {twist[1]:.3g}, {twist[2]:.3g}) exceeds the wheel limit '
                f'{cfg.max_wheel_speed:g} rad/s; scaled by {command.scale:.3f} to keep its direction',
                throttle_duration_sec=5.0)
        self.last_cmd_time = self.get_clock().now()
        self.timed_out = False
        self.send_wheels(command.wheel_speeds)

    def on_command_timer(self) -> None:
        fresh = self.last_cmd_time is not None and \
            (self.get_clock().now() - self.last_cmd_time).nanoseconds * 1e-9 \
            <= self.params.config.cmd_timeout
        if not fresh:
            if not self.timed_out and self.last_cmd_time is not None:
                self.get_logger().warn(
                    f'no cmd_vel for {self.params.config.cmd_timeout:g} s: wheels stopped')
            self.timed_out = True
            self.wheel_command = np.zeros(4)
        self.send_wheels(self.wheel_command)

    def send_wheels(self, speeds: np.ndarray) -> None:
        self.wheel_command = np.asarray(speeds, dtype=float)
        for pub, speed in zip(self.wheel_pubs, self.wheel_command):
            pub.publish(Float64(data=float(speed)))

    # --- odometry -------------------------------------------------------------------------------
    def on_encoders(self, msg: MultiEncoderTicks) -> None:
        if len(msg.ticks) != 4:
            self.get_logger().warn(
                f'encoders refused: {len(msg.ticks)} ticks, expected 4 (FL, FR, RL, RR)',
                throttle_duration_sec=2.0)
            return
        result = self.odometry.update(np.asarray(msg.ticks, dtype=np.int64),
                                      stamp_to_seconds(msg.header.stamp))
        if not result.accepted:
            self.get_logger().warn(f'encoders refused: {result.reason}', throttle_duration_sec=2.0)
            return
        if result.initialised:
            return
        self.publish_odometry(msg.header.stamp, result)

    def publish_odometry(self, stamp, result) -> None:
        cfg = self.params.config
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = cfg.odom_frame
        odom.child_frame_id = cfg.base_frame
        odom.pose.pose = pose_msg(result.pose)
        odom.pose.covariance = covariance_6x6(result.covariance)
        odom.twist.twist.linear.x, odom.twist.twist.linear.y = (float(result.twist[0]),
                                                               float(result.twist[1]))
        odom.twist.twist.angular.z = float(result.twist[2])
        odom.twist.covariance = covariance_6x6(result.twist_covariance)
        self.odom_pub.publish(odom)
        if cfg.publish_tf:
            self.tf_pub.publish(TFMessage(transforms=[
                transform_stamped(cfg.odom_frame, cfg.base_frame, result.pose, stamp)]))


def main(args=None) -> int:
    return run(OmniOdometryNode, 'omni_odometry_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
