"""omni_odometry_node: Twist -> four wheel speeds, encoder ticks -> odometry and odom -> base_link.

Subscribes  /robot/cmd_vel (geometry_msgs/Twist, base_link)
            /robot/encoders (robmovil_msgs/MultiEncoderTicks, absolute ticks FL FR RL RR)
Publishes   /robot/{front_left,front_right,rear_left,rear_right}_wheel/cmd_vel (std_msgs/Float64, rad/s)
            /robot/odometry (nav_msgs/Odometry: pose in odom, twist in base_link, covariances)
            /robot/odometry/pose (geometry_msgs/PoseWithCovarianceStamped: the same pose and
              covariance, which RViz and the Foxglove-family 3D panels draw)
            /tf (odom -> base_link, stamped with the encoder header stamp)

Topics are relative, named here as they resolve at the root namespace (under /r2:
/r2/robot/...); /tf, /tf_static and /clock are global. frame_prefix (e.g. r2/) prefixes every
frame of the node but map (nodelogic/names.py).
"""
from __future__ import annotations

from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
from nav_msgs.msg import Odometry
from robmovil_msgs.msg import MultiEncoderTicks
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from ..nodelogic.messages import RclpyMessages
from ..nodelogic.names import relative
from ..nodelogic.odometry import (NODE_NAME, ODOMETRY, PARAMS, POSE, TF, WHEEL_TOPICS,
                                  OdometryNodeConfig, OdometryProcessor, build_config)
from ..ros import qos
from ..ros.lockstep import LockstepNode
from ..ros.node_main import run
from ..ros.params import DeclaredParameters
from ..ros.step_publisher import StepPublisher

class OmniOdometryNode(LockstepNode):
    """Wires the topics, the command timer and the parameters to an OdometryProcessor."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters_changed)
        cfg = self.params.config
        self.processor = OdometryProcessor(cfg, RclpyMessages())

        self.wheel_pubs = [self.create_publisher(Float64, relative(topic), qos.DEFAULT)
                           for topic in WHEEL_TOPICS]
        self.odom_pub = self.create_publisher(Odometry, relative(ODOMETRY), qos.DEFAULT)
        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, relative(POSE),
                                              qos.DEFAULT)
        self.tf_pub = self.create_publisher(TFMessage, relative(TF), qos.TF)
        self.emit = StepPublisher(self.get_logger(), {
            ODOMETRY: self.odom_pub, POSE: self.pose_pub, TF: self.tf_pub,
            **dict(zip(WHEEL_TOPICS, self.wheel_pubs))})
        self.create_subscription(Twist, relative('/robot/cmd_vel'), self.on_cmd_vel, qos.DEFAULT)
        self.create_subscription(MultiEncoderTicks, relative('/robot/encoders'), self.on_encoders,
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
