"""The nodes in a namespace, over real DDS: their topics resolve under it (the graph-wide ones
stay global), their frames carry frame_prefix, and an invalid prefix stops them with the
reason; frame_prefix is read-only; a node whose constructor raises leaves the graph at once."""
import gc

import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from robmovil_msgs.msg import MultiEncoderTicks
from tf2_msgs.msg import TFMessage

from modelo_omnidireccional.nodes.ekf_node import EkfNode
from modelo_omnidireccional.nodes.laser_detector_node import LaserDetectorNode
from modelo_omnidireccional.nodes.omni_odometry_node import OmniOdometryNode
from modelo_omnidireccional.nodes.omni_sim_node import OmniSimNode
from modelo_omnidireccional.nodes.trajectory_follower_node import TrajectoryFollowerNode
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import seconds_to_stamp
from modelo_omnidireccional.ros.lockstep import LockstepNode
from modelo_omnidireccional.ros.params import ParameterError

pytestmark = pytest.mark.ros

NODES = [OmniSimNode, OmniOdometryNode, LaserDetectorNode, EkfNode, TrajectoryFollowerNode]
GRAPH_WIDE = {'/tf', '/tf_static', '/clock', '/rosout', '/parameter_events'}


def names_of(entities) -> set:
    return {e.topic_name for e in entities}


@pytest.mark.parametrize('kind', NODES, ids=lambda k: k.__name__)
def test_every_topic_of_a_node_in_r2_is_under_r2_but_the_graph_wide_ones(ros, kind):
    node = ros.add(kind(context=ros.context, namespace='/r2'))
    assert node.get_fully_qualified_name().startswith('/r2/')
    topics = names_of(node.publishers) | names_of(node.subscriptions)
    own = topics - GRAPH_WIDE
    assert own and all(t.startswith('/r2/') for t in own), sorted(topics)
    at_root = ros.add(kind(context=ros.context))
    root_topics = names_of(at_root.publishers) | names_of(at_root.subscriptions)
    # At the root they are the course's names: the same set without the namespace.
    assert {t.replace('/r2/', '/', 1) for t in topics} == root_topics


@pytest.mark.parametrize('kind', NODES, ids=lambda k: k.__name__)
def test_an_invalid_frame_prefix_stops_the_node_with_the_reason(ros, kind):
    for bad in ('r2', '/r2/', 'r 2/'):
        with pytest.raises(ParameterError, match='frame_prefix must be'):
            kind(context=ros.context, parameter_overrides=[
                Parameter('frame_prefix', value=bad)]).destroy_node()


class _FailsLate(LockstepNode):
    """Raises once it has entities: its callbacks refer back to it, so only a garbage collection
    would free it, and with it its rcl node."""

    def __init__(self, **kwargs):
        super().__init__('fails_late', **kwargs)
        self.create_subscription(Odometry, 'robot/odometry', lambda msg: None, qos.DEFAULT)
        self.create_timer(1.0, lambda: None)
        raise ParameterError('late')


@pytest.mark.parametrize('make', [
    lambda context: _FailsLate(context=context, namespace='/r2'),
    lambda context: EkfNode(context=context, namespace='/r2', parameter_overrides=[
        Parameter('map_file', value='/nonexistent/posts.yaml')])], ids=['subclass', 'EkfNode'])
def test_a_node_whose_constructor_raises_leaves_the_graph_at_once(ros, make):
    """Not when the garbage collector gets to it (which can be minutes in a busy process): until
    then it is in the graph under its name, and a graph-wide check of another run sees it."""
    probe = ros.add(rclpy.create_node('probe', context=ros.context))
    gc.disable()
    try:
        with pytest.raises(ParameterError):
            make(ros.context)
        nodes = probe.get_node_names_and_namespaces()
    finally:
        gc.enable()
    assert not [node for node in nodes if node[1] == '/r2'], nodes


def test_the_frame_prefix_reaches_the_messages_and_is_read_only(ros):
    node = ros.add(OmniOdometryNode(context=ros.context, namespace='/r2', parameter_overrides=[
        Parameter('frame_prefix', value='r2/')]))
    probe = ros.add(rclpy.create_node('probe', context=ros.context))
    odometry, tf = [], []
    probe.create_subscription(Odometry, '/r2/robot/odometry', odometry.append, qos.DEFAULT)
    probe.create_subscription(TFMessage, '/tf', tf.append, qos.TF)
    encoders = probe.create_publisher(MultiEncoderTicks, '/r2/robot/encoders', qos.DEFAULT)
    assert ros.spin_until(lambda: encoders.get_subscription_count() > 0)
    for k in range(3):
        msg = MultiEncoderTicks()
        msg.header.stamp = seconds_to_stamp(0.05 * (k + 1))
        msg.ticks = [10 * k] * 4
        encoders.publish(msg)
    ros.spin_for_messages(odometry, 2)
    ros.spin_for_messages(tf, 2)
    assert (odometry[-1].header.frame_id, odometry[-1].child_frame_id) == ('r2/odom',
                                                                          'r2/base_link')
    assert {(t.header.frame_id, t.child_frame_id) for m in tf for t in m.transforms} == {
        ('r2/odom', 'r2/base_link')}
    result = node.set_parameters([Parameter('frame_prefix', value='r3/')])[0]
    assert not result.successful and 'read-only' in result.reason
    assert node.params.config.odom_frame == 'r2/odom'
