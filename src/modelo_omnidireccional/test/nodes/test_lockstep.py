"""Lock-step over real DDS: a node's participant (ros.lockstep) and omni_sim_node with sync.

The probe is a LockstepNode on sim time with a LockstepParticipant, spun with the simulator in one
executor: every check is on what was published, with bounded spins, never a sleep."""
import math

import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from robmovil_msgs.msg import LockstepAck, MultiEncoderTicks
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Header

from modelo_omnidireccional.core.kinematics import WHEEL_NAMES
from modelo_omnidireccional.nodes.omni_sim_node import OmniSimNode
from modelo_omnidireccional.nodelogic.lockstep import ACK_TOPIC, INSTANT_TOPIC
from modelo_omnidireccional.ros.lockstep import ACK_QOS, LockstepNode, LockstepParticipant
from modelo_omnidireccional.ros.params import ParameterError

pytestmark = pytest.mark.ros

DEEP = QoSProfile(depth=1000)
PROBE_RATE = 30.0   # [Hz] not a divisor of the encoder rate: its instants are its own


class Probe:
    """A node that takes the encoders and, on a 30 Hz sim-time timer, commands the wheels."""

    def __init__(self, ros, name='lockstep_probe', timer=True, namespace=None):
        self.ros = ros
        self.node = ros.add(LockstepNode(name, context=ros.context, namespace=namespace,
                                         parameter_overrides=[
                                             Parameter('use_sim_time', value=True)]))
        n = self.node
        self.encoders, self.clock, self.ticks = [], [], []
        # Relative names, as the system's nodes use them: in the probe's namespace.
        n.create_subscription(MultiEncoderTicks, 'robot/encoders', self.encoders.append, DEEP)
        n.create_subscription(Clock, '/clock', self.clock.append, DEEP)
        self.wheels = [n.create_publisher(Float64, f'robot/{w}_wheel/cmd_vel', 10)
                       for w in WHEEL_NAMES]
        if timer:
            n.create_timer(1.0 / PROBE_RATE, self.on_timer)
        self.participant = LockstepParticipant(n)
        if not hasattr(ros, 'probes'):
            ros.probes = []
        ros.probes.append(self)

    def on_timer(self):
        self.ticks.append(self.node.get_clock().now().nanoseconds)
        for pub in self.wheels:
            pub.publish(Float64(data=1.0))

    def spin_until(self, condition, timeout=10.0):
        """Spin the shared executor; every probe acknowledges after each spin, as node_main
        has a node do."""
        def step():
            before = [p.participant.activity for p in self.ros.probes]
            self.ros.executor.spin_once(timeout_sec=0.01)
            for probe, activity in zip(self.ros.probes, before):
                probe.participant.settle(self.ros.executor,
                                         idle=probe.participant.activity == activity)
            return condition()
        return self.ros.spin_until(step, timeout)

    def instants(self):
        return {c.clock.sec * 1_000_000_000 + c.clock.nanosec for c in self.clock}

    def clock_ns(self):
        c = self.clock[-1].clock if self.clock else None
        return 0 if c is None else c.sec * 1_000_000_000 + c.nanosec


def start_sim(ros, namespace=None, **overrides):
    values = {'sync': True, 'sync_nodes': ['lockstep_probe'], 'real_time_factor': 0.0}
    values.update(overrides)
    return ros.add(OmniSimNode(context=ros.context, namespace=namespace, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()]))


def test_the_clock_waits_for_the_probe_then_moves_to_each_reading_and_timer(ros):
    sim = start_sim(ros)
    probe = Probe(ros)
    probe.participant.pause()
    # Without its acknowledgement the simulator does not start: 50 spins, no clock beyond 0.
    for _ in range(50):
        probe.spin_until(lambda: False, timeout=0.0)
    assert sim._phase == 'joining' and probe.clock_ns() == 0
    probe.participant.resume()
    assert probe.spin_until(lambda: probe.clock_ns() >= 1_000_000_000)
    instants = sorted({c.clock.sec * 10**9 + c.clock.nanosec for c in probe.clock})
    encoder_ns = [e.header.stamp.sec * 10**9 + e.header.stamp.nanosec for e in probe.encoders]
    # Every reading goes out at its instant (20 Hz), every probe timer call at its own (30 Hz,
    # on the 5 ms physics grid), and there is no other instant.
    step = 5_000_000
    timer_instants = {math.ceil(k * 1e9 / PROBE_RATE / step) * step for k in range(1, 31)}
    expected = {0} | {k * 50_000_000 for k in range(1, 21)} | timer_instants
    assert set(instants) == {t for t in expected if t <= instants[-1]}
    assert encoder_ns == [k * 50_000_000 for k in range(1, len(encoder_ns) + 1)]
    # The probe's timer ran at each of its instants, exactly, on the simulator's clock.
    assert len(probe.ticks) >= 29 and probe.ticks == sorted(timer_instants)[:len(probe.ticks)]
    # The simulator took each wheel command before moving on: its count matches the probe's.
    subscriptions, _ = sim.counter.counts()
    taken = sum(n for topic, n in subscriptions if topic.endswith('_wheel/cmd_vel'))
    assert taken >= 4 * (len(probe.ticks) - 1)


def owed_instants(until_ns: int) -> set:
    """The instants that bring the probe something: a reading it takes, or its timer."""
    step = 5_000_000
    count = int(until_ns * PROBE_RATE / 1e9) + 2
    timer = {math.ceil(k * 1e9 / PROBE_RATE / step) * step for k in range(1, count)}
    return timer | {k * 50_000_000 for k in range(1, until_ns // 50_000_000 + 2)}


def test_the_clock_stops_while_the_probe_owes_an_acknowledgement(ros):
    sim = start_sim(ros)
    probe = Probe(ros)
    assert probe.spin_until(lambda: probe.clock_ns() >= 200_000_000)
    probe.participant.pause()
    paused_at = sim._clock_ns   # the simulator's (the probe's last /clock may be on its way)
    for _ in range(50):
        probe.spin_until(lambda: False, timeout=0.0)
    # The clock goes on through instants that bring the probe nothing (it owes no answer to a
    # clock alone before its next timer), and stops at the instant under way if that one is
    # owed, else at the first one that brings the probe a reading or its timer.
    owed = sorted(t for t in owed_instants(paused_at + 1_000_000_000) if t > paused_at)
    stopped_at = sim._clock_ns
    assert stopped_at == paused_at or stopped_at == owed[0]
    assert sim.lockstep.owed(stopped_at)
    for _ in range(20):
        probe.spin_until(lambda: False, timeout=0.0)
    assert sim._clock_ns == stopped_at
    probe.participant.resume()
    assert probe.spin_until(lambda: probe.clock_ns() > stopped_at + 100_000_000)


def test_the_clock_is_sent_again_to_a_node_that_owes_only_messages(ros):
    """/clock is best effort: a node that lost one holds what it takes after it. A node with no
    timer owes no answer to the clock, yet one that still owes messages half a wall second
    after the clock gets that clock again."""
    sim = start_sim(ros, sync_timeout=30.0)
    probe = Probe(ros, timer=False)
    assert probe.spin_until(lambda: probe.clock_ns() >= 100_000_000)
    probe.participant.pause()            # it takes the next readings, never says so
    for _ in range(50):
        probe.spin_until(lambda: False, timeout=0.0)
    stopped = sim._clock_ns
    assert any(line.startswith('/lockstep_probe has not taken')
               for line in sim.lockstep.owed(stopped))

    def received(ns):
        return sum(1 for c in probe.clock if c.clock.sec * 10**9 + c.clock.nanosec == ns)

    sent = received(stopped)
    assert probe.spin_until(lambda: received(stopped) > sent, timeout=5.0)
    assert sim._clock_ns == stopped


def test_a_node_that_does_not_answer_is_named_and_the_run_goes_on(ros):
    sim = start_sim(ros, sync_nodes=['lockstep_probe', 'silent_node'], sync_timeout=0.3)
    probe = Probe(ros)
    silent = Probe(ros, name='silent_node', timer=False)
    assert probe.spin_until(lambda: probe.clock_ns() >= 100_000_000)
    silent.participant.pause()
    warnings = []
    sim.get_logger().warning = lambda text, **_: warnings.append(text)
    sim.get_logger().warn = sim.get_logger().warning
    at = probe.clock_ns()
    assert probe.spin_until(lambda: probe.clock_ns() > at + 500_000_000)
    named = [w for w in warnings if 'no answer within 0.3 s' in w]
    assert len(named) == 1 and '/silent_node' in named[0]
    assert '/silent_node' not in sim.lockstep.awaited
    silent.participant.resume()          # it catches up and is waited for again
    assert probe.spin_until(lambda: '/silent_node' in sim.lockstep.awaited)


def test_a_node_that_never_comes_is_named_and_the_run_starts_without_it(ros):
    sim = start_sim(ros, sync_nodes=['lockstep_probe', 'never_started'],
                    sync_start_timeout=0.3)
    probe = Probe(ros)
    warnings = []
    sim.get_logger().warning = lambda text, **_: warnings.append(text)
    sim.get_logger().warn = sim.get_logger().warning
    assert probe.spin_until(lambda: probe.clock_ns() >= 100_000_000)
    assert len(warnings) == 1 and '/never_started has not answered' in warnings[0]


def test_stop_on_timeout_sets_the_exit_status(ros):
    sim = start_sim(ros, sync_nodes=['lockstep_probe', 'never_started'],
                    sync_start_timeout=0.3, sync_timeout_action='stop')
    probe = Probe(ros)
    assert probe.spin_until(lambda: getattr(sim, 'exit_status', None) == 1)
    assert sim._phase == 'stopped' and probe.clock_ns() == 0


def test_in_a_namespace_the_run_waits_for_a_count_of_participants_whatever_their_names(ros):
    """The simulator and the probes in /r2, the simulator told only how many to wait for: it
    does not start with one of two, starts when a second probe (another name) answers, and
    then waits for both; the topics are the namespace's, the protocol's stay global."""
    sim = start_sim(ros, namespace='/r2', sync_participants=2)
    first = Probe(ros, name='any_name', namespace='/r2')
    for _ in range(50):
        first.spin_until(lambda: False, timeout=0.0)
    assert sim._phase == 'joining' and first.clock_ns() == 0
    assert sim.lockstep.start_blockers() == [
        '1 of 2 participants have answered (/r2/any_name)']
    second = Probe(ros, name='another_name', namespace='/r2', timer=False)
    assert first.spin_until(lambda: first.clock_ns() >= 500_000_000)
    assert sim.lockstep.expected == {'/r2/any_name', '/r2/another_name'}
    assert first.encoders and len(second.encoders) >= len(first.encoders) - 1
    subscriptions, publishers = sim.counter.counts()
    assert {topic for topic, _ in subscriptions} >= {
        f'/r2/robot/{w}_wheel/cmd_vel' for w in WHEEL_NAMES}
    assert {'/r2/robot/encoders', '/clock', '/tf', '/tf_static'} <= {t for t, _ in publishers}
    # Every wheel command the probe sent was taken before the clock moved on.
    taken = sum(n for topic, n in subscriptions if topic.endswith('_wheel/cmd_vel'))
    assert taken >= 4 * (len(first.ticks) - 1)
    # Both are waited for: the clock stops at the next reading the second one does not answer
    # (it has no timer, so a clock alone needs no answer from it). The simulator's own clock,
    # not the probe's last /clock: that one may still be on its way.
    second.participant.pause()
    at = sim._clock_ns
    for _ in range(50):
        first.spin_until(lambda: False, timeout=0.0)
    stopped = sim._clock_ns
    assert stopped <= (at // 50_000_000 + 1) * 50_000_000
    assert any(line.startswith('/r2/another_name has not taken')
               for line in sim.lockstep.owed(stopped))
    for _ in range(20):
        first.spin_until(lambda: False, timeout=0.0)
    assert sim._clock_ns == stopped


def test_relative_sync_nodes_resolve_in_the_simulators_namespace(ros):
    sim = start_sim(ros, namespace='/r2', sync_nodes=['lockstep_probe'])
    assert sim.lockstep.expected == {'/r2/lockstep_probe'}
    elsewhere = Probe(ros)               # /lockstep_probe: not the one it waits for
    for _ in range(50):
        elsewhere.spin_until(lambda: False, timeout=0.0)
    assert sim._phase == 'joining'
    assert sim.lockstep.start_blockers() == ['/r2/lockstep_probe has not answered']
    ours = Probe(ros, namespace='/r2')
    assert ours.spin_until(lambda: ours.clock_ns() >= 200_000_000)


def test_sync_parameters_are_checked(ros):
    for overrides, reason in (({'sync': False, 'real_time_factor': 0.0}, 'needs sync'),
                              ({'sync': True, 'sync_nodes': ['a', '/a']}, 'twice'),
                              ({'sync': True, 'sync_nodes': [''], 'sync_participants': 0},
                               'sync_participants'),
                              ({'sync': True, 'sync_participants': -1}, 'range'),
                              ({'sync': True, 'sync_timeout_action': 'pause'}, 'one of')):
        with pytest.raises(ParameterError, match=reason):
            OmniSimNode(context=ros.context, parameter_overrides=[
                Parameter(k, value=v) for k, v in overrides.items()]).destroy_node()
    node = ros.add(OmniSimNode(context=ros.context, parameter_overrides=[
        Parameter('sync', value=True), Parameter('real_time_factor', value='max')]))
    assert node.params.config.real_time_factor == 0.0


def test_a_participant_counts_takes_and_sends_and_acknowledges_only_to_a_listener(ros):
    node = ros.add(LockstepNode('counted', context=ros.context, parameter_overrides=[
        Parameter('use_sim_time', value=True)]))
    other = ros.add(rclpy.create_node('other', context=ros.context))
    got = []
    sub = node.create_subscription(Header, '/in', got.append, 10)
    out = node.create_publisher(Header, '/out', 10)
    node.create_timer(0.25, lambda: out.publish(Header()))
    participant = LockstepParticipant(node)
    pub = other.create_publisher(Header, '/in', 10)
    acks = []

    def spin():
        before = participant.activity
        ros.executor.spin_once(timeout_sec=0.01)
        participant.settle(ros.executor, idle=participant.activity == before)

    assert ros.spin_until(lambda: (spin(), pub.get_subscription_count() > 0)[1])
    for _ in range(3):
        pub.publish(Header())
    assert ros.spin_until(lambda: (spin(), len(got) == 3)[1])
    # The /clock subscription is the one rclpy makes for use_sim_time.
    assert participant.counts() == ((('/clock', 0), ('/in', 3)), (('/out', 0),))
    assert participant.next_timer_ns(0) == 250_000_000
    # Nobody listens on /lockstep/ack yet: nothing was sent.
    listener = other.create_subscription(LockstepAck, ACK_TOPIC, acks.append, ACK_QOS)
    assert ros.spin_until(lambda: (spin(), len(acks) > 0)[1])
    last = acks[-1]
    assert last.node == '/counted' and list(last.subscription_topics) == ['/clock', '/in']
    assert list(last.received) == [0, 3] and list(last.published) == [0]
    assert last.next_timer_ns == 250_000_000
    assert list(last.matched_publishers) == [0, 1]   # discovery, reported before the start
    # A destroyed subscription is no longer reported.
    node.destroy_subscription(sub)
    pub.publish(Header())
    assert ros.spin_until(lambda: (spin(), list(acks[-1].subscription_topics) == ['/clock'])[1])
    other.destroy_subscription(listener)


def test_a_clock_that_brings_nothing_is_not_acknowledged_until_the_next_timer(ros):
    """A node answers a clock only when it did something since its last answer or the clock
    reached the next timer it reported: a node that reacts to sensors answers the instants
    that bring it a message, and no other."""
    node = ros.add(LockstepNode('quiet', context=ros.context, parameter_overrides=[
        Parameter('use_sim_time', value=True)]))
    sim = ros.add(rclpy.create_node('fake_sim_quiet', context=ros.context))
    got, ticks, acks = [], [], []
    node.create_subscription(Header, '/in', got.append, 10)
    node.create_timer(0.25, lambda: ticks.append(node.get_clock().now().nanoseconds))
    participant = LockstepParticipant(node)
    clock = sim.create_publisher(Clock, '/clock', 10)
    data = sim.create_publisher(Header, '/in', 10)
    sim.create_subscription(LockstepAck, ACK_TOPIC, acks.append, ACK_QOS)

    def spin():
        before = participant.activity
        ros.executor.spin_once(timeout_sec=0.01)
        participant.settle(ros.executor, idle=participant.activity == before)

    def stamp(ns):
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(ns, 1_000_000_000)
        return msg

    def ack_ns(a):
        return a.header.stamp.sec * 1_000_000_000 + a.header.stamp.nanosec

    def now():
        return node.get_clock().now().nanoseconds

    assert ros.spin_until(lambda: (spin(), clock.get_subscription_count() > 0
                                   and data.get_subscription_count() > 0 and acks)[1])
    assert acks[-1].next_timer_ns == 250_000_000
    # Clocks alone, before the timer: not answered.
    for ns in (50_000_000, 100_000_000, 150_000_000):
        clock.publish(stamp(ns))
        assert ros.spin_until(lambda: (spin(), now() == ns)[1])
    data.publish(Header())                          # a message: answered at once
    assert ros.spin_until(lambda: (spin(), acks and list(acks[-1].received)[-1] == 1)[1])
    # Acknowledgements of one writer arrive in order: a clock answered alone would be here.
    assert [ack_ns(a) for a in acks if ack_ns(a) > 0] == [150_000_000]
    clock.publish(stamp(200_000_000))               # still before the timer: no answer
    assert ros.spin_until(lambda: (spin(), now() == 200_000_000)[1])
    clock.publish(stamp(250_000_000))               # the timer's instant: it runs, answered
    assert ros.spin_until(lambda: (spin(), ack_ns(acks[-1]) == 250_000_000)[1])
    assert ticks == [250_000_000] and acks[-1].next_timer_ns == 500_000_000
    assert [ack_ns(a) for a in acks if ack_ns(a) > 0] == [150_000_000, 250_000_000]


def test_a_message_that_comes_before_the_clock_of_its_instant_is_held_until_the_clock(ros):
    """A timer's output at instant t can reach a node before the simulator's /clock of t: the
    participant holds it until that clock, so the node takes it at t, as in the usual order."""
    node = ros.add(LockstepNode('held', context=ros.context, parameter_overrides=[
        Parameter('use_sim_time', value=True)]))
    sim = ros.add(rclpy.create_node('fake_sim', context=ros.context))
    seen = []   # the node clock [ns] when each message was taken
    node.create_subscription(Header, '/cmd', lambda m: seen.append(
        node.get_clock().now().nanoseconds), 10)
    participant = LockstepParticipant(node)
    instant = sim.create_publisher(Clock, INSTANT_TOPIC, ACK_QOS)
    clock = sim.create_publisher(Clock, '/clock', 10)
    cmd = sim.create_publisher(Header, '/cmd', 10)

    def spin():
        ros.executor.spin_once(timeout_sec=0.01)
        participant.settle(ros.executor)

    def stamp(ns):
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(ns, 1_000_000_000)
        return msg

    assert ros.spin_until(lambda: (spin(), instant.get_subscription_count() > 0
                                   and clock.get_subscription_count() > 0
                                   and cmd.get_subscription_count() > 0)[1])
    cmd.publish(Header())                           # no instant announced: taken at once
    assert ros.spin_until(lambda: (spin(), seen == [0])[1])
    instant.publish(stamp(50_000_000))
    assert ros.spin_until(lambda: (spin(), participant._announced == 50_000_000)[1])
    cmd.publish(Header())                           # ahead of the clock of its instant
    for _ in range(30):
        spin()
    assert seen == [0]                              # held
    clock.publish(stamp(50_000_000))
    assert ros.spin_until(lambda: (spin(), len(seen) == 2)[1])
    assert seen == [0, 50_000_000]                  # taken at its instant's clock
    assert participant.counts()[0] == (('/clock', 1), ('/cmd', 2))
