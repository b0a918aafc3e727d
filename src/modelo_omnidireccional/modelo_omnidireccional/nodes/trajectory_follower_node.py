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

Topics are relative, named here as they resolve at the root namespace (under /r2:
/r2/robot/...); /tf, /tf_static and /clock are global. frame_prefix (e.g. r2/) prefixes every
frame of the node but map (nodelogic/names.py).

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

from geometry_msgs.msg import PoseArray, PoseStamped, Twist
from std_msgs.msg import Int32

from ..nodelogic.follower import (CMD_VEL, GOAL, NODE_NAME, PARAMS, REACHED, WAYPOINTS,
                                  FollowerNodeConfig, FollowerProcessor, build_config)
from ..nodelogic.messages import RclpyMessages
from ..nodelogic.names import relative
from ..ros import qos
from ..ros.lockstep import LockstepNode
from ..ros.node_main import run
from ..ros.params import DeclaredParameters
from ..ros.step_publisher import StepPublisher
from ..ros.tf_cache import TransformCache


class TrajectoryFollowerNode(LockstepNode):
    """Wires the control timer, TF, the parameters and the publishers to a FollowerProcessor."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters)
        cfg = self.params.config
        self.tf = TransformCache(self)
        self.processor = FollowerProcessor(cfg, RclpyMessages(), self.tf)
        self.cmd_pub = self.create_publisher(Twist, relative(CMD_VEL), qos.DEFAULT)
        self.waypoints_pub = self.create_publisher(PoseArray, relative(WAYPOINTS), qos.LATCHED)
        self.goal_pub = self.create_publisher(PoseStamped, relative(GOAL), qos.LATCHED)
        self.reached_pub = self.create_publisher(Int32, relative(REACHED), qos.LATCHED)
        self.emit = StepPublisher(self.get_logger(), {
            CMD_VEL: self.cmd_pub, WAYPOINTS: self.waypoints_pub, GOAL: self.goal_pub,
            REACHED: self.reached_pub})
        self.emit(self.processor.start(self._now_ns()))
        self.create_timer(1.0 / cfg.control_rate, self.on_control)

    # The processor's state, read by tests and tools as the node's.
    follower = property(lambda self: self.processor.follower)
    last_output = property(lambda self: self.processor.last_output)

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def on_parameters(self, cfg: FollowerNodeConfig, changed: set[str]) -> None:
        self.emit(self.processor.on_parameters(cfg, changed, self._now_ns()))

    def on_control(self) -> None:
        self.emit(self.processor.on_control(self._now_ns()))


def main(args=None) -> int:
    return run(TrajectoryFollowerNode, 'trajectory_follower_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
