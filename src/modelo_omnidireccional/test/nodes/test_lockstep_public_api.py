"""The lock-step glue (ros/lockstep.py) uses rclpy's public API only, so a newer rclpy cannot
break it: while a node takes part in a lock-step exchange (discovery, acknowledgements, a
message held until its clock, a timer, entities made and destroyed mid-run), any read of a
private attribute of an rclpy object from code in that module raises and is recorded; and
its source reads none."""
import ast
import sys
from pathlib import Path

import pytest
import rclpy
from rclpy.clock import Clock as RclpyClock
from rclpy.executors import Executor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.subscription import Subscription
from rclpy.time import Time
from rclpy.timer import Timer
from robmovil_msgs.msg import LockstepAck
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header

from modelo_omnidireccional.nodelogic.lockstep import ACK_TOPIC, INSTANT_TOPIC
from modelo_omnidireccional.ros import lockstep
from modelo_omnidireccional.ros.lockstep import (ACK_QOS, CountedPublisher, LockstepNode,
                                                 LockstepParticipant)

pytestmark = pytest.mark.ros

RCLPY_CLASSES = (Node, Subscription, Publisher, Timer, RclpyClock, Time, Executor)


def _private(name: str) -> bool:
    return name.startswith('_') and not (name.startswith('__') and name.endswith('__'))


@pytest.fixture
def private_reads(monkeypatch):
    """Every private attribute of an rclpy object that code of ros/lockstep.py reads (each
    read also raises AttributeError there)."""
    reads = []
    for cls in RCLPY_CLASSES:
        original = cls.__getattribute__

        def guarded(self, name, _original=original, _cls=cls):
            if _private(name):
                frame = sys._getframe(1)
                if frame.f_globals.get('__name__') == lockstep.__name__:
                    reads.append(f'{_cls.__name__}.{name} in {frame.f_code.co_name}, '
                                 f'line {frame.f_lineno}')
                    raise AttributeError(f'{name}: a private rclpy attribute')
            return _original(self, name)
        monkeypatch.setattr(cls, '__getattribute__', guarded)
    return reads


def stamp(ns):
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = divmod(ns, 1_000_000_000)
    return msg


def test_the_glue_reads_no_private_rclpy_attribute_through_a_lock_step_exchange(
        ros, private_reads):
    # The detector works: a private read from the module's code is caught.
    probe = ros.add(rclpy.create_node('probe_of_the_detector', context=ros.context))
    with pytest.raises(AttributeError):
        eval(compile('node._subscriptions', lockstep.__file__, 'eval'), vars(lockstep),
             {'node': probe})
    assert len(private_reads) == 1
    private_reads.clear()

    node = ros.add(LockstepNode('glue', context=ros.context, parameter_overrides=[
        Parameter('use_sim_time', value=True)]))
    sim = ros.add(rclpy.create_node('fake_sim', context=ros.context))
    taken, infos, ticks = [], [], []
    node.create_subscription(Header, '/in', lambda m: taken.append(
        node.get_clock().now().nanoseconds), 10)
    # A callback that takes the message info: rclpy must still see two parameters.
    with_info = node.create_subscription(Header, '/in_info',
                                         lambda m, info: infos.append(info), 10)
    out = node.create_publisher(Header, '/out', 10)
    assert isinstance(out, CountedPublisher)
    node.create_timer(0.1, lambda: (ticks.append(node.get_clock().now().nanoseconds),
                                    out.publish(Header())))
    participant = LockstepParticipant(node)
    acks = []
    sim.create_subscription(LockstepAck, ACK_TOPIC, acks.append, ACK_QOS)
    instant = sim.create_publisher(Clock, INSTANT_TOPIC, ACK_QOS)
    clock = sim.create_publisher(Clock, '/clock', 10)
    data = sim.create_publisher(Header, '/in', 10)
    data_info = sim.create_publisher(Header, '/in_info', 10)
    sim.create_subscription(Header, '/out', lambda m: None, 10)

    def spin():
        before = participant.activity
        ros.executor.spin_once(timeout_sec=0.01)
        participant.settle(ros.executor, idle=participant.activity == before)

    def until(condition):
        return ros.spin_until(lambda: (spin(), condition())[1])

    # Discovery, reported before the start.
    assert until(lambda: acks and list(acks[-1].matched_publishers) == [1, 1, 1]
                 and list(acks[-1].matched_subscriptions) == [1])
    assert list(acks[-1].subscription_topics) == ['/clock', '/in', '/in_info']
    assert list(acks[-1].publisher_topics) == ['/out']
    assert acks[-1].next_timer_ns == 100_000_000
    data_info.publish(Header())
    assert until(lambda: len(infos) == 1)
    assert 'received_timestamp' in infos[0]          # rclpy passed the message info
    # An instant announced, its data early: held until the clock of that instant.
    instant.publish(stamp(100_000_000))
    assert until(lambda: participant._announced == 100_000_000)
    data.publish(Header())
    for _ in range(20):
        spin()
    assert taken == []
    clock.publish(stamp(100_000_000))
    assert until(lambda: taken == [100_000_000] and ticks == [100_000_000])
    assert until(lambda: acks[-1].header.stamp.nanosec == 100_000_000
                 and list(acks[-1].received) == [1, 1, 1] and list(acks[-1].published) == [1])
    assert acks[-1].next_timer_ns == 200_000_000
    # Entities destroyed and made mid-run: the destroyed one is no longer reported, the new
    # one is counted but not reported (the run is under way).
    node.destroy_subscription(with_info)
    late = []
    node.create_subscription(Header, '/late', late.append, 10)
    participant.adopt()
    late_pub = sim.create_publisher(Header, '/late', 10)
    assert until(lambda: late_pub.get_subscription_count() == 1)
    late_pub.publish(Header())
    assert until(lambda: len(late) == 1
                 and list(acks[-1].subscription_topics) == ['/clock', '/in'])
    assert participant.counts()[0] == (('/clock', 1), ('/in', 1))
    # A second timer, destroyed: the next timer is the first one's again.
    extra = node.create_timer(0.03, lambda: None)
    assert participant.next_timer_ns(100_000_000) == 130_000_000
    node.destroy_timer(extra)
    assert participant.next_timer_ns(100_000_000) == 200_000_000
    assert private_reads == []


def test_a_plain_node_is_refused_with_the_reason(ros):
    plain = ros.add(rclpy.create_node('plain', context=ros.context))
    with pytest.raises(TypeError, match='LockstepMixin'):
        LockstepParticipant(plain)
    node = ros.add(LockstepNode('twice', context=ros.context))
    LockstepParticipant(node, acknowledge=False)
    with pytest.raises(ValueError, match='already has'):
        LockstepParticipant(node)


def test_the_glue_source_reads_no_private_attribute_of_rclpy_objects():
    """Outside `self` of its own classes, ros/lockstep.py reads no `_name` attribute; and in
    the classes whose instances are rclpy objects (the node mixin, the publisher), none of
    `self` either."""
    tree = ast.parse(Path(lockstep.__file__).read_text())
    rclpy_classes = {name for name, value in vars(lockstep).items()
                     if isinstance(value, type) and value.__module__ == lockstep.__name__
                     and (issubclass(value, (Node, Publisher))
                          or issubclass(value, lockstep.LockstepMixin))}
    assert {'LockstepMixin', 'LockstepNode', 'CountedPublisher'} <= rclpy_classes
    found = []
    for cls in [None] + [n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)]:
        scope = tree if cls is None else cls
        for node in ast.walk(scope):
            if not (isinstance(node, ast.Attribute) and _private(node.attr)):
                continue
            on_self = isinstance(node.value, ast.Name) and node.value.id == 'self'
            if cls is None and not on_self:
                found.append(f'line {node.lineno}: .{node.attr}')
            elif cls is not None and on_self and cls.name in rclpy_classes:
                found.append(f'{cls.name}, line {node.lineno}: self.{node.attr}')
    assert found == []
