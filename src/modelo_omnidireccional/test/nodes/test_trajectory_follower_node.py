"""trajectory_follower_node over real DDS: waypoints, command direction, pose sources, stale
poses, progress, parameters, and a short closed lap with an ideal kinematic robot.

Most tests run the node on sim time with a /clock the test controls: the control timer then
fires exactly once per clock step and the pose age is exact, so staleness is deterministic."""
import math
import os

import numpy as np
import pytest
import rclpy
import yaml
from geometry_msgs.msg import PoseArray, PoseStamped, Twist
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Int32
from tf2_msgs.msg import TFMessage

from modelo_omnidireccional.core.control import FollowerConfig, WaypointFollower
from modelo_omnidireccional.core.geometry import compose, wrap_angle
from modelo_omnidireccional.core.trajectory import distance_to_square, square_waypoints
from modelo_omnidireccional.nodelogic.follower import PARAMS
from modelo_omnidireccional.nodes.trajectory_follower_node import TrajectoryFollowerNode
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import pose2d_of, seconds_to_stamp, transform_stamped

pytestmark = pytest.mark.ros

DT = 0.05                    # [s] the default control period
SCENE_MAP_TO_ODOM = (-2.0, 2.0, math.pi / 2)   # platform.md: the robot starts on a corner


def nanoseconds(t: float) -> int:
    stamp = seconds_to_stamp(t)
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class Probe:
    """The other side of the node: /clock and TF in, commands and progress out."""

    def __init__(self, ros, node):
        self.ros, self.node = ros, node
        n = self.probe = ros.add(rclpy.create_node('probe', context=ros.context))
        self.clock = n.create_publisher(Clock, '/clock', qos.DEFAULT)
        self.tf = n.create_publisher(TFMessage, '/tf', qos.TF)
        self.tf_static = n.create_publisher(TFMessage, '/tf_static', qos.TF_STATIC)
        self.cmd, self.goal, self.reached, self.logs = [], [], [], []
        n.create_subscription(Twist, '/robot/cmd_vel', self.cmd.append, qos.DEFAULT)
        n.create_subscription(PoseStamped, '/trajectory/goal', self.goal.append, qos.LATCHED)
        n.create_subscription(Int32, '/trajectory/waypoints_reached',
                              lambda m: self.reached.append(m.data), qos.LATCHED)
        n.create_subscription(Log, '/rosout', self.on_log, qos.DEFAULT)

    def on_log(self, msg: Log) -> None:
        if msg.name == 'trajectory_follower':
            self.logs.append(msg)

    def warnings(self, text: str) -> list[str]:
        return [m.msg for m in self.logs if m.level == Log.WARN and text in m.msg]

    def set_time(self, t: float) -> None:
        target = nanoseconds(t)
        self.clock.publish(Clock(clock=seconds_to_stamp(t)))
        assert self.ros.spin_until(lambda: self.node.get_clock().now().nanoseconds == target)

    def tick(self, t: float) -> np.ndarray:
        """Advance the clock to t: the node runs one control step; its command."""
        count = len(self.cmd)
        self.set_time(t)
        assert self.ros.spin_until(lambda: len(self.cmd) > count), f'no command at t = {t}'
        assert len(self.cmd) == count + 1, 'one clock step must give one control step'
        return twist_of(self.cmd[-1])

    def pose(self, parent: str, child: str, pose, t: float) -> None:
        """Publish parent -> child on /tf stamped t and wait until the node holds it."""
        self.tf.publish(TFMessage(transforms=[transform_stamped(parent, child, pose,
                                                                seconds_to_stamp(t))]))
        assert self.ros.spin_until(lambda: (found := self.node.tf.lookup(parent, child))
                                   is not None and found.stamp == pytest.approx(t, abs=1e-9)
                                   and same_pose(found.pose, pose))

    def static(self, parent: str, child: str, pose) -> None:
        self.tf_static.publish(TFMessage(transforms=[transform_stamped(
            parent, child, pose, seconds_to_stamp(0.0))]))
        assert self.ros.spin_until(lambda: self.node.tf.lookup(parent, child) is not None)


def same_pose(a, b) -> bool:
    return np.allclose(a[:2], b[:2], atol=1e-9) and abs(wrap_angle(a[2] - b[2])) < 1e-9


def twist_of(msg: Twist) -> np.ndarray:
    return np.array([msg.linear.x, msg.linear.y, msg.angular.z])


def start(ros, sim=True, **overrides):
    if sim:
        overrides['use_sim_time'] = True
    node = ros.add(TrajectoryFollowerNode(
        context=ros.context,
        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
    probe = Probe(ros, node)
    assert ros.spin_until(lambda: node.cmd_pub.get_subscription_count() > 0
                          and node.goal_pub.get_subscription_count() > 0
                          and node.reached_pub.get_subscription_count() > 0
                          and probe.tf.get_subscription_count() > 0
                          and probe.tf_static.get_subscription_count() > 0
                          and (not sim or probe.clock.get_subscription_count() > 0))
    return node, probe


def reference(pose, **config):
    """The core follower started where the node starts: the expected commands."""
    ref = WaypointFollower(square_waypoints(), FollowerConfig(**config))
    ref.start(pose)
    return ref


def test_waypoints_are_latched_for_a_late_subscriber(ros):
    node = ros.add(TrajectoryFollowerNode(context=ros.context))   # no arguments, wall clock
    late = ros.add(rclpy.create_node('late', context=ros.context))
    arrays, counts = [], []
    late.create_subscription(PoseArray, '/trajectory_waypoints', arrays.append, qos.LATCHED)
    late.create_subscription(Int32, '/trajectory/waypoints_reached',
                             lambda m: counts.append(m.data), qos.LATCHED)
    assert ros.spin_until(lambda: arrays and counts)
    assert arrays[0].header.frame_id == 'map' and len(arrays[0].poses) == 80
    np.testing.assert_allclose([pose2d_of(p) for p in arrays[0].poses], square_waypoints(),
                               atol=1e-12)
    assert counts == [0]
    assert node.params.config.square.half_side == 2.0   # the seed's corners (+-2, +-2)


def test_command_direction_for_a_known_pose_on_the_wall_clock(ros):
    # Facing +y (theta = 90 deg) with the goal straight ahead along +x in map: in base_link the
    # goal is to the robot's right, so vy < 0 and vx = 0; the heading goal 0 turns it clockwise.
    node, probe = start(ros, sim=False, pose_source='ekf')
    pose = np.array([1.5, 0.0, math.pi / 2])
    expected = reference(pose).compute(pose).twist
    assert expected[1] < 0 and abs(expected[0]) < 1e-12 and expected[2] < 0

    def fresh_pose_and_command():
        # Re-stamped with the node's (wall) clock at every wait, so it never goes stale.
        probe.tf.publish(TFMessage(transforms=[transform_stamped(
            'map', 'base_link_ekf', pose, node.get_clock().now().to_msg())]))
        return probe.cmd and np.allclose(twist_of(probe.cmd[-1]), expected, atol=1e-9)

    assert ros.spin_until(fresh_pose_and_command)
    assert ros.spin_until(lambda: probe.goal)
    np.testing.assert_allclose(pose2d_of(probe.goal[-1].pose), [2.0, 0.0, 0.0], atol=1e-12)
    assert probe.goal[-1].header.frame_id == 'map'


def test_pose_source_switches_at_run_time_keeping_the_progress(ros):
    node, probe = start(ros)
    odom_pose = np.array([0.3, 0.8, -0.2])                # odom -> base_link
    map_pose = compose(SCENE_MAP_TO_ODOM, odom_pose)      # the chain map -> odom -> base_link
    ekf_pose = np.array([-1.2, 1.5, 2.0])                 # map -> base_link_ekf, elsewhere
    ref = reference(map_pose)
    from_odom, from_ekf = ref.compute(map_pose).twist, ref.compute(ekf_pose).twist
    assert not np.allclose(from_odom, from_ekf, atol=1e-3)

    probe.set_time(10.0)
    probe.static('map', 'odom', SCENE_MAP_TO_ODOM)
    probe.pose('odom', 'base_link', odom_pose, 10.0)
    probe.pose('map', 'base_link_ekf', ekf_pose, 10.0)
    np.testing.assert_allclose(probe.tick(10.05), from_odom, atol=1e-9)
    goal = node.follower.goal_index
    assert goal == ref.goal_index

    assert node.set_parameters([Parameter('pose_source', value='ekf')])[0].successful
    np.testing.assert_allclose(probe.tick(10.1), from_ekf, atol=1e-9)
    assert node.set_parameters([Parameter('pose_source', value='odom')])[0].successful
    np.testing.assert_allclose(probe.tick(10.15), from_odom, atol=1e-9)
    assert node.follower.goal_index == goal and node.follower.reached == 0


def test_missing_or_stale_pose_stops_the_robot_with_a_warning_and_fresh_data_resumes(ros):
    node, probe = start(ros, pose_source='ekf')
    pose = np.array([1.5, 0.0, math.pi / 2])
    expected = reference(pose).compute(pose).twist

    np.testing.assert_array_equal(probe.tick(100.0), 0.0)   # no transform yet
    assert ros.spin_until(lambda: probe.warnings('no transform map -> base_link_ekf'))

    probe.pose('map', 'base_link_ekf', pose, 100.0)
    np.testing.assert_allclose(probe.tick(100.05), expected, atol=1e-9)
    np.testing.assert_allclose(probe.tick(100.45), expected, atol=1e-9)   # 0.45 s old: fine
    np.testing.assert_array_equal(probe.tick(100.6), 0.0)                 # 0.6 s old: stop
    assert ros.spin_until(lambda: probe.warnings('0.6 s old (timeout 0.5 s)'))
    np.testing.assert_array_equal(probe.tick(100.65), 0.0)                # still stale

    probe.pose('map', 'base_link_ekf', pose, 100.65)                      # fresh again
    np.testing.assert_allclose(probe.tick(100.7), expected, atol=1e-9)
    assert node.follower.reached == 0

    # A pose stamped far in the future (clocks that disagree) is not trusted either.
    probe.pose('map', 'base_link_ekf', pose, 200.0)
    np.testing.assert_array_equal(probe.tick(100.75), 0.0)
    assert ros.spin_until(lambda: probe.warnings('in the future'))
    assert all(np.all(np.isfinite(twist_of(m))) for m in probe.cmd)


def test_a_pose_on_the_goal_advances_the_reached_count(ros):
    node, probe = start(ros, pose_source='ekf')
    waypoints = square_waypoints()
    near = np.array([2.3, 0.05, 0.5])   # nearest waypoint: index 9, (2, 0), facing 0
    probe.pose('map', 'base_link_ekf', near, 1.0)
    probe.tick(1.05)
    assert node.follower.goal_index == 9
    assert ros.spin_until(lambda: probe.goal and probe.reached == [0])
    np.testing.assert_allclose(pose2d_of(probe.goal[-1].pose), waypoints[9], atol=1e-12)

    probe.pose('map', 'base_link_ekf', waypoints[9], 1.1)   # exactly on the goal
    probe.tick(1.15)
    assert ros.spin_until(lambda: probe.reached == [0, 1] and len(probe.goal) == 2)
    np.testing.assert_allclose(pose2d_of(probe.goal[-1].pose), waypoints[10], atol=1e-12)

    # Gains and tolerances change at run time and keep the progress ...
    assert node.set_parameters([Parameter('kp_x', value=2.0)])[0].successful
    assert node.follower.config.kp_x == 2.0 and node.follower.reached == 1
    probe.tick(1.2)
    assert node.follower.goal_index == 10 and probe.reached == [0, 1]
    # ... the shape restarts the lap on the new square, published again.
    arrays = []
    probe.probe.create_subscription(PoseArray, '/trajectory_waypoints', arrays.append, qos.LATCHED)
    assert node.set_parameters([Parameter('half_side', value=1.0)])[0].successful
    assert ros.spin_until(lambda: probe.reached == [0, 1, 0] and arrays
                          and np.isclose(np.max(np.abs(pose2d_of(arrays[-1].poses[0])[:2])), 1.0))
    assert len(arrays[-1].poses) == 80
    probe.tick(1.25)   # starts at the new waypoint nearest the robot: (1, 0), index 9 again
    assert node.follower.started and node.follower.goal_index == 9
    assert ros.spin_until(lambda: len(probe.goal) == 3)
    np.testing.assert_allclose(pose2d_of(probe.goal[-1].pose)[:2], [1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize('name,value', [
    ('kp_x', -1.0), ('kp_theta', 0.0), ('position_tolerance', -0.1), ('angle_tolerance', 0.0),
    ('max_linear_speed', 0.0), ('pose_timeout', -1.0), ('pose_source', 'gps'),
    ('direction', 'up'), ('half_side', 0.0), ('waypoints_per_side', 0), ('loops', 0)])
def test_invalid_parameter_change_is_rejected_with_a_reason(ros, name, value):
    node = ros.add(TrajectoryFollowerNode(context=ros.context))
    before = node.params.config
    result = node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful and name in result.reason, result.reason
    assert node.params.config is before and node.follower.config == before.follower


def test_parameter_of_the_wrong_type_is_rejected(ros):
    node = ros.add(TrajectoryFollowerNode(context=ros.context))
    result = node.set_parameters([Parameter('kp_y', value='fast')])[0]
    # rclpy refuses it before our validation, naming the types but not the parameter.
    assert not result.successful and 'type' in result.reason
    assert node.follower.config.kp_y == 1.0


def test_read_only_parameters_are_refused(ros):
    node = ros.add(TrajectoryFollowerNode(context=ros.context))
    for name, value in (('control_rate', 10.0), ('map_frame', 'world')):
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and name in result.reason


def test_closed_lap_with_an_ideal_kinematic_robot(ros):
    h = 0.5
    node, probe = start(ros, half_side=h, waypoints_per_side=2, kp_x=4.0, kp_y=4.0,
                        kp_theta=4.0, max_linear_speed=2.0, max_angular_speed=4.0)
    map_to_odom = np.array([-h, h, math.pi / 2])      # starts on a corner, as in the scene
    probe.static('map', 'odom', map_to_odom)
    pose = np.zeros(3)                                # base_link in odom
    t = 50.0
    path = []
    for _ in range(300):                              # 15 s of sim time at most
        probe.pose('odom', 'base_link', pose, t)
        t = round(t + DT, 9)
        vx, vy, wz = probe.tick(t)
        if node.follower.done:
            break
        c, s = math.cos(pose[2]), math.sin(pose[2])   # the body twist held for one period
        pose = pose + DT * np.array([c * vx - s * vy, s * vx + c * vy, wz])
        path.append(compose(map_to_odom, pose))
    assert node.follower.done, f'{node.follower.reached} of 8 waypoints after {len(path)} steps'
    assert len(path) * DT < 10.0
    assert ros.spin_until(lambda: probe.reached[-1:] == [8])
    # Each waypoint once, in order. The count is latched (depth 1), so when the probe matched
    # only after the first advance it starts from that count instead of 0.
    assert probe.reached[0] <= 1 and probe.reached == list(range(probe.reached[0], 9))
    path = np.array(path)
    assert np.max(distance_to_square(path[:, :2], h)) < 0.1
    for k in range(3):                                # done: zero, held at the control rate
        np.testing.assert_array_equal(probe.tick(round(t + (k + 1) * DT, 9)), 0.0)


def test_config_yaml_holds_the_declared_defaults():
    path = os.path.join(os.path.dirname(__file__), '..', '..', 'config', 'trajectory_follower.yaml')
    with open(path) as f:
        values = yaml.safe_load(f)['/**/trajectory_follower']['ros__parameters']
    assert values == {p.name: p.default for p in PARAMS}
