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

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from robmovil_msgs.msg import MultiEncoderTicks
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from ..core.errors import ConfigError
from ..core.kinematics import MecanumGeometry
from ..core.odometry import OdometryConfig
from ..nodelogic.messages import RclpyMessages
from ..nodelogic.odometry import ODOMETRY, TF, WHEEL_TOPICS, OdometryProcessor
from ..ros import qos
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, Param
from ..ros.step_publisher import StepPublisher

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
    Param('command_rate', 20.0,
          'Rate of the command timer: it re-sends the wheel commands when none went out for a '
          'period, and applies cmd_timeout [Hz]', (0.1, 1000.0), read_only=True),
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
    """Wires the topics, the command timer and the parameters to an OdometryProcessor."""

    def __init__(self, **kwargs):
        super().__init__('omni_odometry', **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters_changed)
        cfg = self.params.config
        self.processor = OdometryProcessor(cfg, RclpyMessages())

        self.wheel_pubs = [self.create_publisher(Float64, topic, qos.DEFAULT)
                           for topic in WHEEL_TOPICS]
        self.odom_pub = self.create_publisher(Odometry, ODOMETRY, qos.DEFAULT)
        self.tf_pub = self.create_publisher(TFMessage, TF, qos.TF)
        self.emit = StepPublisher(self.get_logger(), {
            ODOMETRY: self.odom_pub, TF: self.tf_pub, **dict(zip(WHEEL_TOPICS, self.wheel_pubs))})
        self.create_subscription(Twist, '/robot/cmd_vel', self.on_cmd_vel, qos.DEFAULT)
        self.create_subscription(MultiEncoderTicks, '/robot/encoders', self.on_encoders,
                                 qos.DEFAULT)
        self.create_timer(1.0 / cfg.command_rate, self.on_command_timer)

    @property
    def odometry(self):
        return self.processor.odometry

    def on_parameters_changed(self, config: OdometryNodeConfig, changed: set[str]) -> None:
        self.processor.config = config   # max_wheel_speed and cmd_timeout change at run time

    def on_cmd_vel(self, msg: Twist) -> None:
        self.emit(self.processor.on_cmd_vel(msg, self.get_clock().now().nanoseconds))

    def on_command_timer(self) -> None:
        self.emit(self.processor.on_command_timer(self.get_clock().now().nanoseconds))

    def on_encoders(self, msg: MultiEncoderTicks) -> None:
        self.emit(self.processor.on_encoders(msg))


def main(args=None) -> int:
    return run(OmniOdometryNode, 'omni_odometry_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
