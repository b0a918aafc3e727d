"""The lock-step coordinator (processing.lockstep): when the graph has settled.

The central claim is checked on a model of the graph: nodes that take messages in any order,
publish in reaction to them, and acknowledge snapshots of their counts that reach the
coordinator late and in any order across nodes. Whatever the schedule, `settled` must never
say yes while a message is still on its way to, or queued at, an awaited node."""
from types import SimpleNamespace

import numpy as np
import pytest

from modelo_omnidireccional.nodelogic.lockstep import CLOCK, Ack, Coordinator, node_key


def ack(node, stamp_ns=0, subs=(), pubs=(), next_timer_ns=0, matched_pubs=(),
        matched_subs=()):
    # next_timer_ns 0: a timer due at every instant, so the node owes an answer to each clock
    # (a node without timers, -1, owes only what it is sent: see the tests of that rule).
    return Ack(node_key(node), stamp_ns, next_timer_ns, tuple(subs), tuple(pubs),
               tuple(matched_pubs), tuple(matched_subs))


def test_node_names_are_fully_qualified():
    assert node_key('ekf_localizer') == node_key('/ekf_localizer') == '/ekf_localizer'
    assert Coordinator(['a', '/b']).expected == {'/a', '/b'}


def test_a_count_of_participants_waits_for_whoever_answers_first():
    c = Coordinator(participants=2)
    c.own((), ((CLOCK, 0),), (), (2,))
    assert c.start_blockers() == ['0 of 2 participants have answered (none)']
    c.receive(ack('/r2/omni_odometry', 0, subs=((CLOCK, 0),), matched_pubs=(1,)))
    assert c.start_blockers() == ['1 of 2 participants have answered (/r2/omni_odometry)']
    c.receive(ack('/r3/anything', 0, subs=((CLOCK, 0),), matched_pubs=(1,)))
    assert c.start_blockers() == []
    # A third before the start is waited for too (the count is the least); after it, nobody
    # joins by answering.
    c.receive(ack('/late_but_before', 0))
    c.start()
    c.receive(ack('/after_the_start', 0))
    assert c.expected == c.awaited == {'/r2/omni_odometry', '/r3/anything', '/late_but_before'}
    for name in sorted(c.expected):
        assert not c.settled(50)
        c.receive(ack(name, 50))
    assert c.settled(50)


def test_named_nodes_and_a_count_combine_and_one_of_them_is_needed():
    c = Coordinator(['/r2/ekf_localizer'], participants=2)
    c.receive(ack('/r2/other', 0))
    c.receive(ack('/r2/third', 0))
    assert c.start_blockers() == ['/r2/ekf_localizer has not answered']
    with pytest.raises(ValueError, match='participant count'):
        Coordinator([])
    with pytest.raises(ValueError, match='0 or more'):
        Coordinator(['a'], participants=-1)


def test_settled_needs_every_awaited_node_at_the_clock():
    c = Coordinator(['a', 'b'])
    c.own((), ((CLOCK, 1),))
    c.receive(ack('a', 50))
    assert not c.settled(50)                     # b has not answered
    c.receive(ack('b', 0))
    assert not c.settled(50)                     # b is behind the clock
    c.receive(ack('b', 50))
    assert c.settled(50)
    assert not c.settled(100)


def test_a_node_without_a_timer_due_owes_no_answer_to_the_clock_alone():
    ms = 1_000_000
    c = Coordinator(['sensor', 'timed', 'later'])
    c.own((), (('/scan', 0),))
    c.receive(ack('sensor', 0, subs=(('/scan', 0),), next_timer_ns=-1))   # no timer at all
    c.receive(ack('timed', 0, next_timer_ns=50 * ms))                     # due at 50 ms
    c.receive(ack('later', 0, next_timer_ns=200 * ms))                    # due at 200 ms
    c.start()
    assert not c.settled(50 * ms)                # the timer due at 50 ms has not run
    assert c.lagging(50 * ms) == ['/timed'] and c.behind(50 * ms) == ['/timed']
    assert c.owed(50 * ms) == ['/timed is at 0.000 s of sim time, its timer due at 0.050 s']
    c.receive(ack('timed', 50 * ms, next_timer_ns=100 * ms))
    assert c.settled(50 * ms)                    # neither of the others had anything to do
    # A message counts whatever the timers: the sensor node owes the scan it was sent.
    c.own((), (('/scan', 1),))
    assert not c.settled(50 * ms) and c.behind(50 * ms) == ['/sensor']
    c.receive(ack('sensor', 50 * ms, subs=(('/scan', 1),), next_timer_ns=-1))
    assert c.settled(50 * ms)
    c.receive(ack('timed', 200 * ms, next_timer_ns=250 * ms))
    assert not c.settled(200 * ms)               # from 200 ms on, 'later' must answer too
    assert c.lagging(200 * ms) == ['/later']
    c.receive(ack('later', 200 * ms, next_timer_ns=400 * ms))
    assert c.settled(200 * ms)


def test_clock_is_checked_by_stamp_not_by_count():
    # /clock is best effort in rclpy: a resent clock must not leave anyone owing one.
    c = Coordinator(['a'])
    c.own((), ((CLOCK, 3),))
    c.receive(ack('a', 50, subs=((CLOCK, 1),)))
    assert c.settled(50)


def test_a_message_published_and_not_yet_taken_keeps_the_graph_busy():
    c = Coordinator(['odometry', 'ekf'])
    c.own((), (('/robot/encoders', 1),))
    c.receive(ack('odometry', 50, subs=(('/robot/encoders', 0),), pubs=(('/robot/odometry', 0),)))
    c.receive(ack('ekf', 50, subs=(('/robot/odometry', 0),)))
    assert not c.settled(50)                     # the encoders are not taken yet
    c.receive(ack('odometry', 50, subs=(('/robot/encoders', 1),),
                  pubs=(('/robot/odometry', 1),)))
    assert not c.settled(50)                     # the odometry is not taken yet
    assert c.owed(50) == ['/ekf has not taken 1 on /robot/odometry']
    c.receive(ack('ekf', 50, subs=(('/robot/odometry', 1),)))
    assert c.settled(50) and c.owed(50) == []


def test_the_simulators_own_subscriptions_count():
    c = Coordinator(['odometry'])
    c.own((('/wheel', 3),), ())
    c.receive(ack('odometry', 50, pubs=(('/wheel', 4),)))
    assert not c.settled(50)
    assert c.owed(50) == ['the simulator has not taken 1 on /wheel']
    c.own((('/wheel', 4),), ())
    assert c.settled(50)


def test_messages_of_nodes_that_take_no_part_are_taken_but_not_waited_for():
    c = Coordinator(['a'])
    c.receive(ack('a', 50, subs=(('/cmd', 7),)))   # 7 from a publisher that never answers
    assert c.settled(50)


def test_several_subscriptions_of_one_topic_in_one_node_each_count():
    c = Coordinator(['a'])
    c.own((), (('/tf', 2),))
    c.receive(ack('a', 50, subs=(('/tf', 2), ('/tf', 1))))
    assert not c.settled(50)
    c.receive(ack('a', 50, subs=(('/tf', 2), ('/tf', 2))))
    assert c.settled(50)


def test_a_subscription_made_after_the_start_counts_from_then():
    c = Coordinator(['rec'])
    c.own((), (('/scan', 10),))
    c.receive(ack('rec', 0))
    c.started = True
    c.receive(ack('rec', 50, subs=(('/scan', 0),)))    # it could not have the first 10
    assert c.settled(50)
    c.own((), (('/scan', 11),))
    assert not c.settled(50)
    c.receive(ack('rec', 50, subs=(('/scan', 1),)))
    assert c.settled(50)


def test_a_destroyed_subscription_is_not_waited_for_and_the_others_keep_their_count():
    c = Coordinator(['ekf'])
    c.started = True
    c.own((), (('/tf', 5), ('/odom', 5)))
    c.receive(ack('ekf', 50, subs=(('/tf', 5), ('/odom', 5))))
    assert c.settled(50)
    c.own((), (('/tf', 9), ('/odom', 6)))
    c.receive(ack('ekf', 50, subs=(('/odom', 5),)))   # /tf gone, one odometry owed
    assert not c.settled(50)
    c.receive(ack('ekf', 50, subs=(('/odom', 6),)))
    assert c.settled(50)


def test_start_waits_for_every_node_for_matching_and_for_latched_messages():
    c = Coordinator(['ekf', 'follower'])
    c.own((), (('/posts', 1), (CLOCK, 0)), (), (1, 2))
    assert c.start_blockers() == ['/ekf has not answered', '/follower has not answered']
    c.receive(ack('ekf', 0, subs=(('/posts', 0), (CLOCK, 0)), matched_pubs=(1, 1)))
    c.receive(ack('follower', 0, subs=((CLOCK, 0),), matched_pubs=(0,)))
    assert c.start_blockers() == ['/follower: its subscription to /clock sees 0 of 1 publishers']
    c.receive(ack('follower', 0, subs=((CLOCK, 0),), matched_pubs=(1,)))
    assert c.start_blockers() == ['/ekf has not taken 1 on /posts']   # latched, in flight
    c.receive(ack('ekf', 0, subs=(('/posts', 1), (CLOCK, 0)), matched_pubs=(1, 1)))
    assert c.start_blockers() == []


def test_a_publisher_must_see_every_subscription_before_the_start():
    c = Coordinator(['a', 'b'])
    c.receive(ack('a', 0, pubs=(('/x', 0),), matched_subs=(1,)))
    c.receive(ack('b', 0, subs=(('/x', 0),), matched_pubs=(1,)))
    c.receive(ack('c', 0, subs=(('/x', 0),), matched_pubs=(1,)))   # not awaited: not counted
    assert c.start_blockers() == []
    c.own((('/x', 0),), (), (1,), ())
    assert c.start_blockers() == ['/a: its publisher on /x sees 1 of 2 subscriptions']


def test_next_timer_is_the_earliest_among_awaited_nodes():
    c = Coordinator(['a', 'b'])
    assert c.next_timer_ns() is None
    c.receive(ack('a', 0, next_timer_ns=100))
    c.receive(ack('b', 0, next_timer_ns=-1))
    c.receive(ack('other', 0, next_timer_ns=10))      # not awaited
    assert c.next_timer_ns() == 100
    c.receive(ack('b', 0, next_timer_ns=70))
    assert c.next_timer_ns() == 70
    c.drop(['b'], 0)
    assert c.next_timer_ns() == 100


def test_after_a_timeout_the_laggard_is_dropped_lost_messages_forgiven_and_it_comes_back():
    c = Coordinator(['a', 'b'])
    c.receive(ack('a', 0, subs=(('/scan', 0),)))
    c.started = True
    c.own((), (('/scan', 3),))
    c.receive(ack('a', 50, subs=(('/scan', 2),)))      # one scan lost by the middleware
    c.receive(ack('b', 0))
    assert c.lagging(50) == ['/b'] and c.behind(50) == ['/a', '/b']
    c.drop(c.behind(50), 50)
    c.forgive()
    assert c.settled(50)
    c.own((), (('/scan', 4),))
    c.receive(ack('b', 50))                            # in flight before the drop
    assert c.readmit() == []
    c.receive(ack('a', 100, subs=(('/scan', 4),)))     # answers a later instant: back
    assert c.readmit() == ['/a'] and c.awaited == {'/a'}
    assert not c.settled(150)                          # ... and waited for again
    c.receive(ack('a', 150, subs=(('/scan', 4),)))
    assert c.settled(150)


def test_a_node_back_after_a_drop_is_not_owed_what_it_lost_meanwhile_and_is_exact_again():
    """Dropped, the node misses messages the simulator no longer waited for (its queue
    overflowed): once back it is counted from then, or every instant would wait for those
    lost messages until the next timeout, for ever; and from then on it is waited for exactly."""
    c = Coordinator(['a'])
    c.receive(ack('a', 0, subs=(('/scan', 0),)))
    c.start()
    c.own((), (('/scan', 1),))
    c.drop(c.behind(50), 50)                           # a stalls at 50
    c.forgive()
    c.own((), (('/scan', 40),))                        # the simulator goes on without it
    c.receive(ack('a', 900, subs=(('/scan', 30),)))    # 10 lost in its queue, answers 900
    assert c.readmit() == ['/a']
    assert c.settled(900)                              # the lost ten are not owed
    c.own((), (('/scan', 41),))                        # one more scan: owed again, exactly
    assert not c.settled(900) and c.behind(900) == ['/a']
    c.receive(ack('a', 900, subs=(('/scan', 31),)))
    assert c.settled(900)


def test_acks_parse_from_messages_and_refuse_inconsistent_ones():
    msg = SimpleNamespace(
        node='ekf_localizer', next_timer_ns=150_000_000,
        header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=50)),
        subscription_topics=['/tf', '/odom'], received=[3, 4], publisher_topics=['/out'],
        published=[2], matched_publishers=[], matched_subscriptions=[1])
    a = Ack.from_msg(msg)
    assert a.node == '/ekf_localizer' and a.stamp_ns == 1_000_000_050
    assert a.subscriptions == (('/tf', 3), ('/odom', 4)) and a.publishers == (('/out', 2),)
    assert a.matched_publishers == () and a.matched_subscriptions == (1,)
    for field, value in (('received', [3]), ('published', []), ('matched_publishers', [1]),
                         ('node', '')):
        bad = SimpleNamespace(**{**vars(msg), field: value})
        with pytest.raises(ValueError):
            Ack.from_msg(bad)


# --- the central claim, on a model of the graph --------------------------------------------------
class Graph:
    """Nodes with subscriptions and reactions; messages queue per subscriber and are taken
    one at a time in an order the scheduler picks; acknowledgements are snapshots that
    travel to the coordinator with arbitrary delays (in order per node, as DDS keeps them)."""

    def __init__(self, rng, n_nodes: int, n_topics: int, namespace: str = ''):
        self.rng = rng
        self.names = [f'{namespace}/n{i}' for i in range(n_nodes)]
        self.topics = topics = [f'{namespace}/t{k}' for k in range(n_topics)]
        # Each node subscribes to some topics and, on taking one, publishes on some others
        # (acyclic: a node only publishes on topics of higher index than the one it took).
        self.subs = {n: sorted(rng.choice(topics, rng.integers(1, 3), replace=False))
                     for n in self.names}
        self.reactions = {}
        for n in self.names:
            for t in self.subs[n]:
                later = [u for u in topics if u > t]
                k = min(len(later), int(rng.integers(0, 3)))
                self.reactions[(n, t)] = list(rng.choice(later, k, replace=False)) if k else []
        self.queues = {(n, t): 0 for n in self.names for t in self.subs[n]}
        self.received = {(n, t): 0 for n in self.names for t in self.subs[n]}
        self.published = {n: {} for n in self.names + ['sim']}
        self.in_flight_acks = {n: [] for n in self.names}

    def publish(self, publisher: str, topic: str) -> None:
        self.published[publisher][topic] = self.published[publisher].get(topic, 0) + 1
        for n in self.names:
            if topic in self.subs[n]:
                self.queues[(n, topic)] += 1

    def take(self, node: str, topic: str) -> None:
        self.queues[(node, topic)] -= 1
        self.received[(node, topic)] += 1
        for out in self.reactions[(node, topic)]:
            self.publish(node, out)

    def snapshot(self, node: str, clock_ns: int) -> Ack:
        return ack(node, clock_ns, subs=[(t, self.received[(node, t)]) for t in self.subs[node]],
                   pubs=sorted(self.published[node].items()))

    def busy(self) -> bool:
        return any(self.queues.values())

    def deliver_one_ack(self, rng, coordinator) -> bool:
        """One node's oldest acknowledgement in flight reaches the coordinator (False: none)."""
        waiting = [n for n in self.names if self.in_flight_acks[n]]
        if not waiting:
            return False
        node = waiting[int(rng.integers(len(waiting)))]
        coordinator.receive(self.in_flight_acks[node].pop(0))
        return True

    def deliver_all_acks(self, coordinator) -> None:
        for node in self.names:
            while self.in_flight_acks[node]:
                coordinator.receive(self.in_flight_acks[node].pop(0))


@pytest.mark.parametrize('named', [True, False], ids=['named', 'counted'])
@pytest.mark.parametrize('seed', range(40))
def test_settled_never_says_yes_while_a_message_is_on_its_way(seed, named):
    """named: the coordinator knows the nodes; counted: only how many, each announcing its
    fully qualified name (namespaced here) with its first acknowledgement."""
    rng = np.random.default_rng(seed)
    graph = Graph(rng, n_nodes=int(rng.integers(2, 6)), n_topics=int(rng.integers(3, 7)),
                  namespace='' if named else '/r2')
    coordinator = Coordinator(graph.names) if named \
        else Coordinator(participants=len(graph.names))
    clock = 0
    for node in graph.names:
        coordinator.receive(graph.snapshot(node, clock))
    assert coordinator.start_blockers() == []
    coordinator.start()
    assert coordinator.awaited == {node_key(n) for n in graph.names}
    settled_seen = 0
    for instant in range(1, 30):
        clock = instant * 50
        for node in graph.names:                 # the clock reaches every node
            graph.in_flight_acks[node].append(graph.snapshot(node, clock))
        for _ in range(int(rng.integers(1, 4))):  # the simulator publishes a batch
            graph.publish('sim', str(rng.choice(graph.topics[:3])))
        coordinator.own((), sorted(graph.published['sim'].items()))
        for _ in range(10_000):
            choice = rng.random()
            pending = [key for key, count in graph.queues.items() if count]
            if choice < 0.5 and pending:
                node, topic = pending[int(rng.integers(len(pending)))]
                graph.take(node, topic)
                if rng.random() < 0.7:           # an idle moment: the node acknowledges
                    graph.in_flight_acks[node].append(graph.snapshot(node, clock))
            elif not graph.deliver_one_ack(rng, coordinator):
                if not pending:
                    break
                continue
            if coordinator.settled(clock):
                assert not graph.busy(), 'settled while a message was still queued'
                settled_seen += 1
                break
        # Every node idles and acknowledges at the end: the instant must then settle.
        for node in graph.names:
            graph.in_flight_acks[node].append(graph.snapshot(node, clock))
        while graph.busy():
            node, topic = next(k for k, c in graph.queues.items() if c)
            graph.take(node, topic)
            graph.in_flight_acks[node].append(graph.snapshot(node, clock))
        graph.deliver_all_acks(coordinator)
        assert coordinator.settled(clock)
    assert settled_seen > 0


class TimedGraph(Graph):
    """Graph with timers and with the participants' rule for answering: each node may have a
    timer that fires every few instants (publishing on some topics) when the node processes a
    clock that reached it; the clock reaches each node at a moment the scheduler picks; a
    message of an instant is only run once the node's clock has reached that instant (the
    participant holds it till then); and a node acknowledges only when it did something since
    its last acknowledgement, or when its clock reached the next timer it reported."""

    def __init__(self, rng, n_nodes: int, n_topics: int):
        super().__init__(rng, n_nodes, n_topics)
        self.period = {n: (None if rng.random() < 0.4 else int(rng.integers(1, 4)))
                       for n in self.names}
        self.next_due = {n: (None if p is None else int(rng.integers(1, p + 1)))
                         for n, p in self.period.items()}
        self.timer_topics = {n: list(rng.choice(self.topics, int(rng.integers(0, 3)),
                                                replace=False)) for n in self.names}
        self.clock_seen = dict.fromkeys(self.names, 0)   # the last instant each node processed
        self.work = dict.fromkeys(self.names, 0)
        self.reported = {n: None for n in self.names}    # (work, received) last acknowledged
        self.reported_timer = dict.fromkeys(self.names, -1)
        self.skipped = 0          # clocks a node did not answer (nothing else had changed)

    def next_timer_ns(self, node: str) -> int:
        due = self.next_due[node]
        return -1 if due is None else due * 50

    def process_clock(self, node: str, instant: int) -> None:
        self.clock_seen[node] = instant
        due = self.next_due[node]
        while due is not None and due <= instant:        # every timer due by now runs
            for topic in self.timer_topics[node]:
                self.publish(node, topic)
            self.work[node] += 1
            due += self.period[node]
        self.next_due[node] = due

    def take(self, node: str, topic: str) -> None:
        super().take(node, topic)
        self.work[node] += 1

    def timer_owed(self, instant: int) -> list:
        """Nodes whose timer is due by `instant` and has not run: the instant is not over."""
        return [n for n in self.names
                if self.next_due[n] is not None and self.next_due[n] <= instant]

    def maybe_acknowledge(self, node: str) -> None:
        """The participant's rule (ros.lockstep.LockstepParticipant.acknowledge)."""
        now = self.clock_seen[node] * 50
        state = (self.work[node], tuple(sorted(self.published[node].items())),
                 self.next_timer_ns(node))
        if state == self.reported[node] and not 0 <= self.reported_timer[node] <= now:
            self.skipped += 1
            return
        self.reported[node] = state
        self.reported_timer[node] = self.next_timer_ns(node)
        snapshot = self.snapshot(node, now)
        self.in_flight_acks[node].append(Ack(snapshot.node, snapshot.stamp_ns,
                                             self.next_timer_ns(node), snapshot.subscriptions,
                                             snapshot.publishers))


@pytest.mark.parametrize('seed', range(40))
def test_settled_never_says_yes_while_a_timer_or_a_message_is_due_with_quiet_nodes(seed):
    """The central claim again, with timers and with nodes that do not answer a clock that
    brought them nothing: settled never says yes while a message is queued, or while a node
    has a timer due that has not run; and every instant settles once the nodes are idle."""
    rng = np.random.default_rng(1000 + seed)
    graph = TimedGraph(rng, n_nodes=int(rng.integers(2, 6)), n_topics=int(rng.integers(3, 7)))
    coordinator = Coordinator(graph.names)
    for node in graph.names:
        graph.maybe_acknowledge(node)
        coordinator.receive(graph.in_flight_acks[node].pop(0))
    assert coordinator.start_blockers() == []
    coordinator.start()
    settled_seen = 0
    for instant in range(1, 30):
        clock = instant * 50
        for _ in range(int(rng.integers(0, 3))):      # the simulator publishes a batch
            graph.publish('sim', str(rng.choice(graph.topics[:3])))
        coordinator.own((), sorted(graph.published['sim'].items()))
        for _ in range(10_000):
            choice = rng.random()
            behind = [n for n in graph.names if graph.clock_seen[n] < instant]
            # Only a node whose clock reached the instant runs its messages (the others hold).
            pending = [key for key, count in graph.queues.items()
                       if count and graph.clock_seen[key[0]] == instant]
            if choice < 0.25 and behind:
                node = behind[int(rng.integers(len(behind)))]
                graph.process_clock(node, instant)
                if rng.random() < 0.7:
                    graph.maybe_acknowledge(node)
            elif choice < 0.6 and pending:
                node, topic = pending[int(rng.integers(len(pending)))]
                graph.take(node, topic)
                if rng.random() < 0.7:               # an idle moment
                    graph.maybe_acknowledge(node)
            elif not graph.deliver_one_ack(rng, coordinator):
                if not pending and not behind:
                    break
                continue
            if coordinator.settled(clock):
                assert not graph.busy(), 'settled while a message was still queued'
                assert not graph.timer_owed(instant), 'settled while a timer was due'
                settled_seen += 1
                break
        # Every node idles: processes the clock, runs what it holds, answers by the rule.
        for node in graph.names:
            if graph.clock_seen[node] < instant:
                graph.process_clock(node, instant)
            graph.maybe_acknowledge(node)
        while graph.busy():
            node, topic = next(k for k, c in graph.queues.items() if c)
            graph.take(node, topic)
            graph.maybe_acknowledge(node)
        graph.deliver_all_acks(coordinator)
        assert coordinator.settled(clock)
    assert settled_seen > 0
    if any(p != 1 for p in graph.period.values()):
        assert graph.skipped > 0                 # the rule under test was exercised
