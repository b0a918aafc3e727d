"""omni_odometry_node's logic: its parameters and configuration, and its processor: Twist ->
wheel commands (with the command timeout), encoder ticks -> /robot/odometry (and its pose
with covariance on /robot/odometry/pose, for viewers) and odom -> base_link. Times are node-clock nanoseconds, passed in."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.errors import ConfigError
from ..core.kinematics import WHEEL_NAMES, MecanumGeometry, feasible_wheel_speeds
from ..core.odometry import INTEGRATIONS, MOTOR_SPEED_LIMIT, OdometryConfig, WheelOdometry
from .messages import (Step, all_finite, covariance_array, odometry_msg, pose_with_covariance_of,
                       stamp_to_seconds, tf_msg)
from .names import frame_prefix_param, prefixed
from .params import Param

NODE_NAME = 'omni_odometry'
EXECUTABLE = 'omni_odometry_node'
CONFIG_FILE = 'omni_odometry.yaml'   # config/: its defaults, generated from PARAMS
_G = MecanumGeometry()
_O = OdometryConfig()

PARAMS = [
    Param('wheel_radius', _G.wheel_radius, 'Wheel radius r [m]', (1e-4, 10.0), read_only=True),
    Param('half_length', _G.half_length, 'Half wheelbase lx, centre to axle along x [m]', (1e-4, 10.0),
          read_only=True),
    Param('half_width', _G.half_width, 'Half track ly, centre to wheel along y [m]', (1e-4, 10.0),
          read_only=True),
    Param('ticks_per_revolution', _G.ticks_per_revolution, 'Encoder ticks per wheel revolution', (1, 10_000_000),
          read_only=True),
    Param('integration', _O.integration, 'Odometry step: exact SE(2) arc, or the seed\'s Euler step',
          read_only=True, choices=INTEGRATIONS),
    Param('slip_std_x', _O.slip_std_per_sqrt_m[0], 'Slip noise along x per sqrt(metre rolled) [m/sqrt(m)]',
          (0.0, 10.0), read_only=True),
    Param('slip_std_y', _O.slip_std_per_sqrt_m[1], 'Slip noise along y per sqrt(metre rolled) [m/sqrt(m)]',
          (0.0, 10.0), read_only=True),
    Param('slip_std_yaw', _O.slip_std_per_sqrt_m[2], 'Slip noise in yaw per sqrt(metre rolled) [rad/sqrt(m)]',
          (0.0, 10.0), read_only=True),
    Param('max_plausible_wheel_speed', _O.max_plausible_wheel_speed,
          'An encoder increment implying a faster wheel is a glitch and is not integrated [rad/s]',
          (1e-3, 1e6), read_only=True),
    Param('max_wheel_speed', MOTOR_SPEED_LIMIT,
          'Motor limit; infeasible commands are scaled as a whole to keep direction [rad/s]',
          (1e-3, 1e4)),
    Param('cmd_timeout', 0.5, 'Wheels are commanded to 0 when no Twist arrived for this long [s]',
          (1e-3, 3600.0)),
    Param('command_rate', 20.0,
          'Rate of the command timer: it re-sends the wheel commands when none went out for a '
          'period, and applies cmd_timeout [Hz]', (0.1, 1000.0), read_only=True),
    Param('odom_frame', 'odom', 'Frame of the odometry pose', read_only=True),
    Param('base_frame', 'base_link', 'Robot body frame', read_only=True),
    frame_prefix_param(),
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
    frames = prefixed({name: v[name] for name in ('odom_frame', 'base_frame')},
                      v['frame_prefix'])
    return OdometryNodeConfig(odometry, v['max_wheel_speed'], v['cmd_timeout'],
                              v['command_rate'], frames['odom_frame'], frames['base_frame'],
                              v['publish_tf'])

ODOMETRY, TF = '/robot/odometry', '/tf'
POSE = '/robot/odometry/pose'   # geometry_msgs/PoseWithCovarianceStamped: the pose of ODOMETRY
WHEEL_TOPICS = tuple(f'/robot/{name}_wheel/cmd_vel' for name in WHEEL_NAMES)
FLOAT64_T = 'std_msgs/msg/Float64'


class OdometryProcessor:
    """`config` is the node's OdometryNodeConfig; replace it when parameters change."""

    def __init__(self, config, messages):
        self.config = config
        self.messages = messages
        self.odometry = WheelOdometry(config.odometry)
        self.wheel_command = np.zeros(4)
        self.last_cmd_ns = None      # node-clock time of the last valid Twist
        self.last_sent_ns = None     # node-clock time of the last wheel commands sent
        self.timed_out = True
        self.command_scale = 1.0     # the factor the last Twist was scaled by (1: feasible)

    # --- commands -------------------------------------------------------------------------------
    def on_cmd_vel(self, msg, now_ns: int) -> Step:
        step = Step()
        twist = (msg.linear.x, msg.linear.y, msg.angular.z)
        if not all_finite(twist):
            step.refuse('cmd_vel_non_finite',
                        f'cmd_vel refused: non-finite value {twist}; wheels stopped')
            return self._stop(step)
        cfg = self.config
        with np.errstate(over='ignore', invalid='ignore'):   # an overflow is refused below
            command = feasible_wheel_speeds(cfg.odometry.geometry, twist, cfg.max_wheel_speed)
        if not all_finite(command.wheel_speeds):
            # Finite but so large (|v| ~ 1e307) that the wheel speeds overflow to inf, and
            # scaling inf to the limit gives NaN: no direction can be kept, so stop.
            step.refuse('cmd_vel_overflow',
                        f'cmd_vel refused: ({twist[0]:.3g}, {twist[1]:.3g}, {twist[2]:.3g}) '
                        'overflows the wheel speeds; wheels stopped')
            return self._stop(step)
        if command.saturated:
            step.log('warn', f'cmd_vel ({twist[0]:.3g}, {twist[1]:.3g}, {twist[2]:.3g}) exceeds '
                             f'the wheel limit {cfg.max_wheel_speed:g} rad/s; scaled by '
                             f'{command.scale:.3f} to keep its direction',
                     key='cmd_vel_saturated', throttle=5.0)
        self.last_cmd_ns = now_ns
        self.timed_out = False
        self.last_sent_ns = now_ns
        self.command_scale = command.scale
        return self._send_wheels(step, command.wheel_speeds)

    def on_command_timer(self, now_ns: int) -> Step:
        """Re-send the wheel command once it is more than a command period old (a Twist
        sends it too: with Twists at the command rate, as the follower's, this timer has
        nothing to add), or send zero once no Twist came for cmd_timeout."""
        step = Step()
        timeout = self.config.cmd_timeout
        fresh = self.last_cmd_ns is not None and (now_ns - self.last_cmd_ns) * 1e-9 <= timeout
        if not fresh:
            if not self.timed_out and self.last_cmd_ns is not None:
                step.log('warn', f'no cmd_vel for {timeout:g} s: wheels stopped')
            self.timed_out = True
            self.wheel_command = np.zeros(4)
        elif self.last_sent_ns is not None and \
                now_ns - self.last_sent_ns <= round(1e9 / self.config.command_rate):
            return step
        self.last_sent_ns = now_ns
        return self._send_wheels(step, self.wheel_command)

    def _stop(self, step: Step) -> Step:
        self.last_cmd_ns = None
        return self._send_wheels(step, np.zeros(4))

    def _send_wheels(self, step: Step, speeds) -> Step:
        self.wheel_command = np.asarray(speeds, dtype=float)
        for topic, speed in zip(WHEEL_TOPICS, self.wheel_command):
            msg = self.messages.new(FLOAT64_T)
            msg.data = float(speed)
            step.publish(topic, msg)
        return step

    # --- odometry -------------------------------------------------------------------------------
    def on_encoders(self, msg) -> Step:
        step = Step()
        if len(msg.ticks) != 4:
            step.refuse('encoders_length', f'encoders refused: {len(msg.ticks)} ticks, '
                                           'expected 4 (FL, FR, RL, RR)')
            return step
        stamp = msg.header.stamp
        result = self.odometry.update(np.asarray(msg.ticks, dtype=np.int64),
                                      stamp_to_seconds(stamp))
        if not result.accepted:
            step.refuse('encoders_rejected', f'encoders refused: {result.reason}')
            return step
        if result.initialised:   # the first reading only sets the reference
            return step
        cfg = self.config
        odom = odometry_msg(self.messages, stamp, cfg.odom_frame, cfg.base_frame, result.pose,
                            result.covariance)
        odom.twist.twist.linear.x = float(result.twist[0])
        odom.twist.twist.linear.y = float(result.twist[1])
        odom.twist.twist.angular.z = float(result.twist[2])
        odom.twist.covariance = covariance_array(result.twist_covariance)
        step.publish(ODOMETRY, odom)
        step.publish(POSE, pose_with_covariance_of(self.messages, odom))
        if cfg.publish_tf:
            step.publish(TF, tf_msg(self.messages, cfg.odom_frame, cfg.base_frame, result.pose,
                                    stamp))
        return step

