"""omni_odometry_node over real DDS: commands, odometry, TF, timeout and refused input."""
import math

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from robmovil_msgs.msg import MultiEncoderTicks
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from modelo_omnidireccional.core.kinematics import WHEEL_NAMES, MecanumGeometry, inverse_kinematics
from modelo_omnidireccional.core.odometry import WheelOdometry
from modelo_omnidireccional.nodes.omni_odometry_node import OmniOdometryNode
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import (covariance_3x3, pose2d_of, pose2d_of_transform,
                                                    seconds_to_stamp)

pytestmark = pytest.mark.ros


class Probe:
    """The other side of the node: publishes its inputs, records its outputs."""

    def __init__(self, ros):
        self.node = ros.add(rclpy.create_node('probe', context=ros.context))
        n = self.node
        self.cmd = n.create_publisher(Twist, '/robot/cmd_vel', qos.DEFAULT)
        self.enc = n.create_publisher(MultiEncoderTicks, '/robot/encoders', qos.DEFAULT)
        self.wheels = {name: [] for name in WHEEL_NAMES}
        for name in WHEEL_NAMES:
            n.create_subscription(Float64, f'/robot/{name}_wheel/cmd_vel',
                                  lambda m, k=name: self.wheels[k].append(m.data), qos.DEFAULT)
        self.odom = []
        self.pose = []
        self.tf = []
        n.create_subscription(Odometry, '/robot/odometry', self.odom.append, qos.DEFAULT)
        n.create_subscription(PoseWithCovarianceStamped, '/robot/odometry/pose', self.pose.append,
                              qos.DEFAULT)
        n.create_subscription(TFMessage, '/tf', self.tf.append, qos.TF)

    def twist(self, vx, vy, wz):
        msg = Twist()
        msg.linear.x, msg.linear.y, msg.angular.z = float(vx), float(vy), float(wz)
        self.cmd.publish(msg)

    def encoders(self, ticks, stamp):
        msg = MultiEncoderTicks()
        msg.header.stamp = seconds_to_stamp(stamp)
        msg.header.frame_id = 'base_link'
        msg.ticks = [int(t) for t in ticks]
        self.enc.publish(msg)

    def last_wheels(self):
        return np.array([self.wheels[name][-1] for name in WHEEL_NAMES])


def start(ros, **overrides):
    node = OmniOdometryNode(
        context=ros.context,
        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    ros.add(node)
    probe = Probe(ros)
    assert ros.spin_until(lambda: probe.cmd.get_subscription_count() > 0
                          and probe.enc.get_subscription_count() > 0
                          and node.odom_pub.get_subscription_count() > 0
                          and node.pose_pub.get_subscription_count() > 0
                          and node.tf_pub.get_subscription_count() > 0
                          and all(p.get_subscription_count() > 0 for p in node.wheel_pubs))
    return node, probe


def test_twist_in_gives_the_inverse_kinematics_wheel_speeds(ros):
    node, probe = start(ros)
    twist = (0.2, -0.1, 0.3)
    expected = inverse_kinematics(MecanumGeometry(), twist)
    probe.twist(*twist)
    assert ros.spin_until(lambda: all(probe.wheels[n] for n in WHEEL_NAMES)
                          and np.allclose(probe.last_wheels(), expected, atol=1e-12))


def test_infeasible_twist_is_scaled_keeping_direction(ros):
    node, probe = start(ros)
    probe.twist(-0.5, -0.5, 0.0)   # the seed's IK experiment
    assert ros.spin_until(lambda: all(probe.wheels[n] for n in WHEEL_NAMES)
                          and np.allclose(probe.last_wheels(), [0, -10.4, -10.4, 0], atol=1e-12))


def test_wheels_go_to_zero_when_cmd_vel_times_out(ros):
    node, probe = start(ros, cmd_timeout=0.2)
    probe.twist(0.1, 0.0, 0.0)
    assert ros.spin_until(lambda: all(probe.wheels[n] for n in WHEEL_NAMES)
                          and probe.last_wheels()[0] > 1.0)
    # No more commands: within the timeout (plus a command period) the wheels are zeroed.
    assert ros.spin_until(lambda: np.all(probe.last_wheels() == 0.0), timeout=3.0)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_twist_is_refused_and_stops_the_wheels(ros, bad):
    node, probe = start(ros)
    probe.twist(0.1, 0.0, 0.0)
    assert ros.spin_until(lambda: all(probe.wheels[n] for n in WHEEL_NAMES)
                          and probe.last_wheels()[0] > 1.0)
    probe.twist(bad, 0.0, 0.0)
    assert ros.spin_until(lambda: np.all(probe.last_wheels() == 0.0))
    assert np.all(np.isfinite(np.concatenate([probe.wheels[n] for n in WHEEL_NAMES])))


def encoder_sequence(n=40, dt=0.05):
    """Absolute ticks of an arc-like motion, with a wrap of the int32 counter on wheel 0."""
    rng = np.random.default_rng(7)
    start = np.array([2**31 - 300, -5, 1000, 0], dtype=np.int64)
    steps = np.cumsum(rng.integers(10, 25, size=(n, 4)) * np.array([1, 1, 1, 1]), axis=0)
    absolute = start + steps
    wrapped = ((absolute + 2**31) % 2**32) - 2**31
    stamps = 100.0 + dt * np.arange(n)
    return wrapped, stamps


def test_encoder_sequence_gives_odometry_and_tf_matching_the_core(ros):
    node, probe = start(ros)
    ticks, stamps = encoder_sequence()
    reference = WheelOdometry(node.odometry.config)
    expected = []
    for t, s in zip(ticks, stamps):
        result = reference.update(t, s)
        if not result.initialised:
            expected.append(result)
        probe.encoders(t, s)
        # One at a time, so the test does not depend on DDS queue depths.
        count = len(expected)
        assert ros.spin_until(lambda: len(probe.odom) >= count)
    assert len(probe.odom) == len(expected) == len(ticks) - 1
    assert ros.spin_until(lambda: len([t for m in probe.tf for t in m.transforms
                                       if t.child_frame_id == 'base_link']) >= len(expected))
    tf_odom = [t for m in probe.tf for t in m.transforms if t.child_frame_id == 'base_link']
    for msg, tf, exp, stamp in zip(probe.odom, tf_odom, expected, stamps[1:]):
        assert msg.header.frame_id == 'odom' and msg.child_frame_id == 'base_link'
        assert msg.header.stamp == seconds_to_stamp(stamp) == tf.header.stamp
        assert tf.header.frame_id == 'odom'
        np.testing.assert_allclose(pose2d_of(msg.pose.pose), exp.pose, atol=1e-9)
        np.testing.assert_allclose(pose2d_of_transform(tf.transform), exp.pose, atol=1e-9)
        np.testing.assert_allclose(covariance_3x3(msg.pose.covariance), exp.covariance, atol=1e-12)
        np.testing.assert_allclose(
            [msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.angular.z],
            exp.twist, atol=1e-9)
        np.testing.assert_allclose(covariance_3x3(msg.twist.covariance), exp.twist_covariance,
                                   atol=1e-12)
    assert np.linalg.norm(expected[-1].pose[:2]) > 0.1   # it really moved
    # The same pose and covariance as PoseWithCovarianceStamped, for viewers.
    assert ros.spin_until(lambda: len(probe.pose) >= len(expected))
    assert len(probe.pose) == len(expected)
    for pose, msg in zip(probe.pose, probe.odom):
        assert pose.header == msg.header and pose.pose.pose == msg.pose.pose
        np.testing.assert_array_equal(pose.pose.covariance, msg.pose.covariance)


@pytest.mark.parametrize('count', [0, 3, 5])
def test_wrong_tick_count_is_refused_and_the_node_keeps_going(ros, count):
    node, probe = start(ros)
    probe.encoders([0, 0, 0, 0], 1.0)
    probe.encoders([100] * count, 1.05)
    probe.encoders([20, 20, 20, 20], 1.10)   # good: integrates from the first reading
    # One publisher, reliable, one executor: outputs come in input order, so had the refused
    # message produced an odometry it would be the first one received.
    assert ros.spin_until(lambda: len(probe.odom) >= 1)
    expected = WheelOdometry(node.odometry.config)
    expected.update([0, 0, 0, 0], 1.0)
    np.testing.assert_allclose(pose2d_of(probe.odom[0].pose.pose),
                               expected.update([20, 20, 20, 20], 1.10).pose, atol=1e-9)


def test_backwards_stamp_is_skipped(ros):
    node, probe = start(ros)
    probe.encoders([0, 0, 0, 0], 2.0)
    probe.encoders([10, 10, 10, 10], 1.9)   # earlier than the reference: skipped
    probe.encoders([10, 10, 10, 10], 2.05)
    assert ros.spin_until(lambda: len(probe.odom) >= 1)   # in order: see above
    assert probe.odom[0].header.stamp == seconds_to_stamp(2.05)


def test_invalid_parameter_change_is_rejected_with_a_reason(ros):
    node, probe = start(ros)
    result = node.set_parameters([Parameter('max_wheel_speed', value=-1.0)])[0]
    assert not result.successful and 'max_wheel_speed' in result.reason
    result = node.set_parameters([Parameter('cmd_timeout', value=0.3)])[0]
    assert result.successful and node.params.config.cmd_timeout == 0.3
    result = node.set_parameters([Parameter('wheel_radius', value=0.1)])[0]
    assert not result.successful   # geometry is read-only
