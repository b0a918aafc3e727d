"""laser_detector_node over real DDS: landmarks and markers from scans cast exactly at known posts.

Scans are cast analytically (each beam intersected with the post's circle), so with no noise the
circle fit recovers the centre to float32 rounding. Scanner: 240° field of view, 683 beams,
0.02-5.6 m, frame front_laser; the node's fallback laser pose is the course scene's (0.2736, 0, 0).
"""
import math

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from robmovil_msgs.msg import LandmarkArray
from sensor_msgs.msg import LaserScan
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from modelo_omnidireccional.nodes.laser_detector_node import LaserDetectorNode
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import seconds_to_stamp, transform_stamped

pytestmark = pytest.mark.ros

FOV = math.radians(240.0)
N_BEAMS = 683
ANGLE_MIN = -FOV / 2.0
INCREMENT = FOV / (N_BEAMS - 1)
RANGE_MIN, RANGE_MAX = 0.02, 5.6
LASER_FRAME = 'front_laser'
SCENE_LASER = (0.2736, 0.0, 0.0)   # the node's default laser_x, laser_y, laser_yaw
R = 0.05                           # the course's posts: 0.1 m in diameter
POST = (2.0, 0.5)                  # post centre in base_link [m]


def cast(post, laser_pose, radius=R):
    """Exact ranges [m] of a scan of one post (centre in base_link) from `laser_pose`; inf
    where a beam misses."""
    lx, ly, lyaw = laser_pose
    angle = lyaw + ANGLE_MIN + INCREMENT * np.arange(N_BEAMS)
    ux, uy = np.cos(angle), np.sin(angle)
    ox, oy = post[0] - lx, post[1] - ly
    along = ux * ox + uy * oy
    disc = along ** 2 - (ox ** 2 + oy ** 2 - radius ** 2)
    t = along - np.sqrt(np.maximum(disc, 0.0))   # nearer root: the laser is outside the post
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def polar(point):
    return math.hypot(*point), math.atan2(point[1], point[0])


def scan_msg(ranges, stamp, frame=LASER_FRAME, angle_min=ANGLE_MIN, increment=INCREMENT,
             n_angles=N_BEAMS):
    """A LaserScan whose angle fields describe `n_angles` beams (independent of len(ranges))."""
    msg = LaserScan()
    msg.header.stamp = seconds_to_stamp(stamp)
    msg.header.frame_id = frame
    msg.angle_min = angle_min
    msg.angle_increment = increment
    msg.angle_max = angle_min + increment * (n_angles - 1)
    msg.range_min, msg.range_max = RANGE_MIN, RANGE_MAX
    msg.ranges = [float(r) for r in ranges]
    return msg


class Probe:
    """The other side of the node: publishes scans and static TF, records landmarks and markers."""

    def __init__(self, ros):
        self.node = ros.add(rclpy.create_node('probe', context=ros.context))
        n = self.node
        self.scan_pub = n.create_publisher(LaserScan, '/robot/front_laser/scan', qos.SENSOR)
        self.tf_static = n.create_publisher(TFMessage, '/tf_static', qos.TF_STATIC)
        self.landmarks = []
        self.markers = []
        n.create_subscription(LandmarkArray, '/landmarks', self.landmarks.append, qos.DEFAULT)
        n.create_subscription(MarkerArray, '/landmarks/markers', self.markers.append, qos.DEFAULT)

    def scan(self, ranges, stamp, **fields):
        self.scan_pub.publish(scan_msg(ranges, stamp, **fields))


def start(ros, **overrides):
    node = LaserDetectorNode(
        context=ros.context,
        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    ros.add(node)
    probe = Probe(ros)
    # Both ends of every connection matched: the sensor QoS is best effort, so a scan sent
    # before the node's reader knew the probe's writer would be lost, not queued.
    assert ros.spin_until(lambda: probe.scan_pub.get_subscription_count() > 0
                          and node.landmarks_pub.get_subscription_count() > 0
                          and node.markers_pub.get_subscription_count() > 0
                          and all(s.get_publisher_count() > 0 for s in node.subscriptions
                                  if s.topic_name == '/robot/front_laser/scan'))
    return node, probe


def landmark_after(ros, probe, count):
    ros.spin_for_messages(probe.landmarks, count)
    return probe.landmarks[count - 1]


def assert_single_landmark_at(msg, point, atol):
    assert len(msg.landmarks) == 1
    expected_range, expected_bearing = polar(point)
    assert msg.landmarks[0].range == pytest.approx(expected_range, abs=atol)
    assert msg.landmarks[0].bearing == pytest.approx(expected_bearing, abs=atol)


def test_post_gives_its_range_and_bearing_in_base_link_with_the_laser_offset(ros):
    node, probe = start(ros)
    probe.scan(cast(POST, SCENE_LASER), 12.25)
    msg = landmark_after(ros, probe, 1)
    assert msg.header.frame_id == 'base_link'
    assert msg.header.stamp == seconds_to_stamp(12.25)
    assert_single_landmark_at(msg, POST, atol=1e-6)
    # The same post seen from the laser origin would be 0.27 m nearer: the offset was applied.
    assert abs(msg.landmarks[0].range - polar((POST[0] - SCENE_LASER[0], POST[1]))[0]) > 0.2


def test_markers_clear_then_draw_one_cylinder_per_post(ros):
    node, probe = start(ros)
    probe.scan(cast(POST, SCENE_LASER), 3.5)
    ros.spin_for_messages(probe.markers, 1)
    markers = probe.markers[0].markers
    assert [m.action for m in markers] == [Marker.DELETEALL, Marker.ADD]
    cylinder = markers[1]
    assert cylinder.type == Marker.CYLINDER
    assert cylinder.header.frame_id == 'base_link'
    assert cylinder.header.stamp == seconds_to_stamp(3.5)
    assert (cylinder.pose.position.x, cylinder.pose.position.y) == \
        pytest.approx(POST, abs=1e-6)
    assert cylinder.scale.x == pytest.approx(2 * R) and cylinder.scale.y == pytest.approx(2 * R)
    # A scan with no post: only the DELETEALL, so the stale cylinder vanishes in RViz.
    probe.scan(np.full(N_BEAMS, np.inf), 3.6)
    ros.spin_for_messages(probe.markers, 2)
    assert [m.action for m in probe.markers[1].markers] == [Marker.DELETEALL]


def test_static_tf_laser_pose_is_used_over_the_parameter(ros):
    node, probe = start(ros)
    mount = (0.10, -0.15, 0.3)   # a different mount than the parameters' (0.2736, 0, 0)
    probe.tf_static.publish(TFMessage(transforms=[
        transform_stamped('base_link', LASER_FRAME, mount, seconds_to_stamp(0.0))]))
    assert ros.spin_until(lambda: node.tf.lookup('base_link', LASER_FRAME) is not None)
    probe.scan(cast(POST, mount), 7.0)
    msg = landmark_after(ros, probe, 1)
    assert_single_landmark_at(msg, POST, atol=1e-6)
    # Read with the parameters' pose instead, the same scan puts the post elsewhere.
    wrong = node.detector.detect(cast(POST, mount), ANGLE_MIN, INCREMENT, RANGE_MIN, RANGE_MAX,
                                 SCENE_LASER).detections[0]
    assert math.hypot(wrong.x - POST[0], wrong.y - POST[1]) > 0.1


BAD_SCANS = {
    'length mismatch': dict(ranges=np.full(N_BEAMS - 10, 2.0)),
    'zero increment': dict(increment=0.0),
    'negative increment': dict(increment=-INCREMENT),
}


@pytest.mark.parametrize('case', list(BAD_SCANS))
def test_contradictory_scan_is_refused_and_the_next_good_scan_is_processed(ros, case):
    node, probe = start(ros)
    fields = dict(BAD_SCANS[case])
    ranges = fields.pop('ranges', cast(POST, SCENE_LASER))
    probe.scan(ranges, 1.0, **fields)
    probe.scan(cast(POST, SCENE_LASER), 2.0)
    # In order, one executor: had the bad scan produced an output it would come first.
    msg = landmark_after(ros, probe, 1)
    assert msg.header.stamp == seconds_to_stamp(2.0)
    assert_single_landmark_at(msg, POST, atol=1e-6)
    assert node.scans_refused == 1 and node.scans_processed == 1


@pytest.mark.parametrize('value', [math.nan, math.inf])
def test_scan_of_no_valid_beam_gives_an_empty_landmark_array(ros, value):
    node, probe = start(ros)
    probe.scan(np.full(N_BEAMS, value), 1.0)
    probe.scan(cast(POST, SCENE_LASER), 2.0)
    ros.spin_for_messages(probe.landmarks, 2)
    empty, good = probe.landmarks
    assert empty.header.stamp == seconds_to_stamp(1.0) and empty.landmarks == []
    assert empty.header.frame_id == 'base_link'
    assert good.header.stamp == seconds_to_stamp(2.0)
    assert_single_landmark_at(good, POST, atol=1e-6)
    assert node.scans_refused == 0


def test_method_changes_at_run_time_and_a_bad_value_is_rejected(ros):
    node, probe = start(ros)
    ranges = cast(POST, SCENE_LASER)
    probe.scan(ranges, 1.0)
    assert_single_landmark_at(landmark_after(ros, probe, 1), POST, atol=1e-6)

    result = node.set_parameters([Parameter('method', value='centroid')])[0]
    assert result.successful
    probe.scan(ranges, 2.0)
    centroid = landmark_after(ros, probe, 2).landmarks[0]
    # The seed's centroid sits on the visible arc, in front of the centre (~pi/4 R nearer).
    true_range = polar(POST)[0]
    assert 0.5 * R < true_range - centroid.range < R

    result = node.set_parameters([Parameter('post_radius', value=-1.0)])[0]
    assert not result.successful and 'post_radius' in result.reason
    result = node.set_parameters([Parameter('method', value='hough')])[0]
    assert not result.successful and 'method' in result.reason
    assert node.params.config.detector.post_radius == R
    assert node.params.config.detector.method == 'centroid'
    result = node.set_parameters([Parameter('base_frame', value='chassis')])[0]
    assert not result.successful   # read-only
