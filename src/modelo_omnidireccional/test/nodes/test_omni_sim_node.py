"""omni_sim_node over real DDS: the course scene's interface, rates, frames, QoS and motion."""
import math

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from robmovil_msgs.msg import MultiEncoderTicks
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from modelo_omnidireccional.core.geometry import between, wrap_angle
from modelo_omnidireccional.core.kinematics import WHEEL_NAMES, MecanumGeometry, inverse_kinematics
from modelo_omnidireccional.nodes.omni_sim_node import OmniSimNode
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import pose2d_of, pose2d_of_transform, stamp_to_seconds

pytestmark = pytest.mark.ros


# The probe shares one thread with the simulator it listens to: deep reader queues so that
# nothing published after discovery is overwritten before the probe's callbacks run.
DEEP = QoSProfile(depth=1000)
DEEP_BEST_EFFORT = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)


class Probe:
    def __init__(self, ros):
        self.node = ros.add(rclpy.create_node('probe', context=ros.context))
        n = self.node
        self.wheels = [n.create_publisher(Float64, f'/robot/{name}_wheel/cmd_vel', qos.DEFAULT)
                       for name in WHEEL_NAMES]
        self.encoders, self.scans, self.truth, self.clock = [], [], [], []
        self.tf, self.tf_static = [], []
        self.subscriptions = [
            n.create_subscription(MultiEncoderTicks, '/robot/encoders', self.encoders.append,
                                  DEEP),
            n.create_subscription(LaserScan, '/robot/front_laser/scan', self.scans.append,
                                  DEEP_BEST_EFFORT),
            n.create_subscription(Odometry, '/robot/ground_truth', self.truth.append, DEEP),
            n.create_subscription(Clock, '/clock', self.clock.append, DEEP),
            n.create_subscription(TFMessage, '/tf', self.tf.append, DEEP),
            n.create_subscription(TFMessage, '/tf_static', self.tf_static.append, qos.TF_STATIC)]

    def matched(self):
        return all(s.get_publisher_count() > 0 for s in self.subscriptions)

    def command(self, twist):
        for pub, speed in zip(self.wheels, inverse_kinematics(MecanumGeometry(), twist)):
            pub.publish(Float64(data=float(speed)))

    def sim_time(self):
        return stamp_to_seconds(self.clock[-1].clock) if self.clock else 0.0


def start(ros, **overrides):
    overrides.setdefault('real_time_factor', 5.0)
    node = ros.add(OmniSimNode(context=ros.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()]))
    return node, Probe(ros)


def test_interface_types_frames_rates_and_qos(ros):
    node, probe = start(ros)
    # Messages published before discovery matched the probe are not expected to arrive;
    # rates are checked on what was published after that.
    assert ros.spin_until(probe.matched)
    assert ros.spin_until(lambda: len(probe.clock) > 0)
    since = probe.sim_time() + 0.1

    def after(messages):
        return [m for m in messages if stamp_to_seconds(m.header.stamp) >= since]
    # A KEEP_LAST subscriber on a loaded machine may miss a message (QoS, not the
    # simulator): wait until enough arrived, and check that what arrived lies on each
    # stream's exact grid, consecutive messages mostly one period apart.
    assert ros.spin_until(lambda: len(after(probe.encoders)) >= 25 and len(after(probe.scans))
                          >= 12 and len(after(probe.truth)) >= 70)

    def on_grid(messages, period):
        stamps = np.array([stamp_to_seconds(m.header.stamp) for m in after(messages)])
        ratio = np.diff(stamps) / period
        steps = np.round(ratio)
        np.testing.assert_allclose(ratio, steps, atol=1e-6)             # exact stamps
        assert np.all(steps >= 1) and np.mean(steps == 1) > 0.5, steps
        return stamps
    on_grid(probe.encoders, 0.05)                                       # 20 Hz
    assert all(len(m.ticks) == 4 and m.header.frame_id == 'base_link' for m in probe.encoders)

    scan = probe.scans[-1]
    assert scan.header.frame_id == 'front_laser' and len(scan.ranges) == 683
    # LaserScan's angle fields are float32
    assert (scan.angle_min, scan.angle_max) == pytest.approx((-math.radians(120),
                                                              math.radians(120)), rel=1e-6)
    assert (scan.range_min, scan.range_max) == pytest.approx((0.02, 5.6))
    on_grid(probe.scans, 0.1)                                           # 10 Hz
    ranges = np.asarray(scan.ranges)
    assert np.all(np.isinf(ranges) | ((ranges > 0.02) & (ranges < 5.6 + 0.1)))
    assert np.sum(np.isfinite(ranges)) > 10   # it sees posts from the start pose

    on_grid(probe.truth, 0.02)                                          # 50 Hz
    assert all(m.header.frame_id == 'map' and m.child_frame_id == 'base_link_gt'
               for m in probe.truth)
    np.testing.assert_allclose(pose2d_of(probe.truth[-1].pose.pose), [-2, 2, math.pi / 2],
                               atol=1e-9)   # parked at the scene's start pose

    gt_tf = [t for m in probe.tf for t in m.transforms]
    assert {(t.header.frame_id, t.child_frame_id) for t in gt_tf} == {('odom', 'base_link_gt')}
    static = {(t.header.frame_id, t.child_frame_id): pose2d_of_transform(t.transform)
              for m in probe.tf_static for t in m.transforms}
    np.testing.assert_allclose(static[('base_link', 'front_laser')], [0.2736, 0, 0], atol=1e-12)
    np.testing.assert_allclose(static[('map', 'odom')], [-2, 2, math.pi / 2], atol=1e-12)

    # /posts is transient-local: a subscriber that arrives late still gets the map.
    info = probe.node.get_publishers_info_by_topic('/posts')
    assert info and info[0].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    late = []
    probe.node.create_subscription(PoseArray, '/posts', late.append, qos.LATCHED)
    ros.spin_for_messages(late, 1)
    assert late[0].header.frame_id == 'map' and len(late[0].poses) == 16


@pytest.mark.parametrize('twist', [(0.2, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, 0.0, 0.5)],
                         ids=['vx', 'vy', 'wz'])
def test_wheel_commands_move_ground_truth_along_the_commanded_axis(ros, twist):
    node, probe = start(ros, real_time_factor=2.0)
    assert ros.spin_until(lambda: len(probe.truth) > 0)
    start_pose = pose2d_of(probe.truth[-1].pose.pose)

    def driven():
        probe.command(twist)   # re-sent every spin: the sim's motor watchdog needs fresh commands
        return len(probe.truth) > 0 and stamp_to_seconds(probe.truth[-1].header.stamp) >= 2.0
    assert ros.spin_until(driven)
    pose = pose2d_of(probe.truth[-1].pose.pose)
    moved = between(start_pose, pose)          # displacement in the start body frame
    if twist[2] == 0.0:
        axis = 0 if twist[0] else 1
        assert moved[axis] > 0.25              # about 0.2 m/s for ~1.8 s, less the scene's slip
        assert abs(moved[1 - axis]) < 0.05 and abs(moved[2]) < 0.1
    else:
        assert wrap_angle(moved[2]) > 0.6      # about 0.5 rad/s (x 1.10 slip) for ~1.8 s
        assert np.hypot(moved[0], moved[1]) < 0.05


def test_a_world_with_a_landmark_sensor_publishes_its_detections_on_landmarks(ros, tmp_path):
    from robmovil_msgs.msg import LandmarkArray
    world = tmp_path / 'camera.yaml'
    # Standing at the centre facing posts 10-13 of the default ring; no LiDAR.
    world.write_text('initial_pose: {x: 0.0, y: 0.0, yaw_deg: -128.9}\n'
                     'lidar: {enabled: false}\n'
                     'landmark_sensor: {enabled: true, detection_probability: 1.0, '
                     'outlier_probability: 0.0, false_per_scan: 0.0, rate: 10.0}\n')
    node, probe = start(ros, world=str(world))
    landmarks = []
    probe.node.create_subscription(LandmarkArray, '/landmarks', landmarks.append, DEEP)
    assert ros.spin_until(lambda: len(landmarks) >= 12)
    assert all(m.header.frame_id == 'base_link' for m in landmarks)
    stamps = np.array([stamp_to_seconds(m.header.stamp) for m in landmarks])
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=1e-9)          # 10 Hz, exact stamps
    assert all(len(m.landmarks) == 4 for m in landmarks)                 # posts 10-13
    ranges = np.array([lm.range for m in landmarks for lm in m.landmarks])
    assert np.all((ranges > 2.5) & (ranges < 5.0))
    assert probe.scans == []                                             # the LiDAR is off


def test_the_course_world_has_no_landmarks_publisher(ros):
    node, probe = start(ros)
    assert ros.spin_until(probe.matched)
    assert probe.node.get_publishers_info_by_topic('/landmarks') == []
