"""Lock-step simulation, a node's half: count what the node takes and sends, and tell the
simulator (on /lockstep/ack, robmovil_msgs/LockstepAck) each time the node is idle.

    participant = LockstepParticipant(node)      # after the node has made its entities
    ...
    executor.spin_once(timeout_sec=...)
    participant.settle(executor)                 # run what is ready, then acknowledge

The shared node runner (node_main) does this for every node on sim time; the experiment
runner does it for its recorder and Twist driver. A node on wall time (the course scene, a
robot) never acknowledges, and a node that does not take part is simply not waited for.

The participant wraps the callbacks of the node's subscriptions and timers and the publish()
of its publishers, so a node's code does not change. Make it before the node first spins, and
call adopt() after making more subscriptions, before spinning again: a message taken by an
unwrapped callback is never counted, and the simulator would wait for it. Messages published
before the participant was made are not counted either (a latched message sent from a
constructor: the simulator cannot wait for it). Acknowledgements are only sent while a
lock-step simulator listens.

One more thing the participant does, for a determinism the counts alone cannot give: a timer's
output at instant t (the follower's Twist) can reach another node before the simulator's
/clock of t does (the simulator writes /clock to one reader after another, and may be
preempted in between), and that node would then take it at its previous clock. So the
simulator announces each instant on /lockstep/instant before its /clock, and a message taken
while the node's clock is behind the announced instant is held and run right after the /clock
arrives: every node then sees every message of an instant at that instant's clock.
"""
from __future__ import annotations

import array

from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from robmovil_msgs.msg import LockstepAck
from rosgraph_msgs.msg import Clock

from ..nodelogic.lockstep import ACK_TOPIC, CLOCK, INSTANT_TOPIC, NOT_COUNTED

# Acknowledgements are cumulative, so a lost one is replaced by the next: a short queue will do.
ACK_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
MAX_SETTLE_ROUNDS = 10_000   # callbacks run back to back before an acknowledgement at the latest


class _Counted:
    __slots__ = ('topic', 'count', 'entity')

    def __init__(self, topic: str, entity):
        self.topic, self.count, self.entity = topic, 0, entity


class LockstepParticipant:
    """See the module doc. With `acknowledge=False` it only counts (the simulator's own)."""

    def __init__(self, node: Node, acknowledge: bool = True):
        self._node = node
        self.activity = 0            # callbacks run so far (subscriptions and timers)
        self._subscriptions: list[_Counted] = []
        self._publishers: list[_Counted] = []
        self._adopted: set[int] = set()
        self._started = False        # the clock has moved: the run is under way
        self._paused = False
        self._sent = 0               # messages sent by the counted publishers
        self._last_state = None      # what the last acknowledgement said
        self._listened = False       # a lock-step simulator subscribes to the acknowledgements
        self._sizes = None           # entity counts at the last adoption
        self._announced = -1         # [ns] the instant the simulator said it moves to
        self._held: list = []        # messages taken before the clock of their instant
        self._ack_pub = None
        if acknowledge:
            self._ack_pub = node.create_publisher(LockstepAck, ACK_TOPIC, ACK_QOS)
            node.create_subscription(Clock, INSTANT_TOPIC, self._on_instant, ACK_QOS)
        self._msg = LockstepAck()    # reused: only what changed is assigned again
        self._msg.node = node.get_fully_qualified_name()
        self._topics = None
        self.adopt()

    # --- counting -------------------------------------------------------------------------------
    def adopt(self) -> None:
        """Wrap the node's subscriptions, publishers and timers not wrapped yet. Subscriptions
        made once the run is under way are wrapped but not reported (see the module doc)."""
        node = self._node
        for sub in node.subscriptions:
            if id(sub) not in self._adopted:
                self._adopted.add(id(sub))
                counted = _Counted(sub.topic_name, sub)
                self._wrap_subscription(sub, counted)
                if counted.topic not in NOT_COUNTED and not self._started:
                    self._subscriptions.append(counted)
        for pub in node.publishers:
            if id(pub) not in self._adopted:
                self._adopted.add(id(pub))
                topic = pub.topic_name
                if topic not in NOT_COUNTED:
                    counted = _Counted(topic, pub)
                    self._wrap_publisher(pub, counted)
                    self._publishers.append(counted)
        for timer in node.timers:
            if id(timer) not in self._adopted:
                self._adopted.add(id(timer))
                self._wrap_timer(timer)

    def _forget(self, alive: set) -> None:
        """Drop what the node has destroyed (a destroyed subscription is not waited for)."""
        self._adopted &= alive
        self._subscriptions = [c for c in self._subscriptions if id(c.entity) in alive]
        self._publishers = [c for c in self._publishers if id(c.entity) in alive]

    def _on_instant(self, msg: Clock) -> None:
        self._announced = max(self._announced,
                              msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)

    def _early(self) -> bool:
        """The simulator announced an instant this node's clock has not reached yet."""
        return self._announced >= 0 and \
            self._announced > self._node.get_clock().now().nanoseconds

    def _release(self) -> None:
        """Run what was held, in the order it came, once the clock has caught up."""
        if self._held and not self._early():
            held, self._held = self._held, []
            for run, args in held:
                run(*args)

    def _wrap_subscription(self, sub: Subscription, counted: _Counted) -> None:
        original = sub.callback
        control = counted.topic in NOT_COUNTED

        def run(*args):
            try:
                original(*args)
            finally:
                counted.count += 1
                self.activity += 1

        if counted.topic == CLOCK:
            def deliver(*args):
                run(*args)
                self._release()
        elif control:
            deliver = run
        else:
            def deliver(*args):
                if self._early():
                    self._held.append((run, args))
                else:
                    run(*args)
        if sub._callback_type is Subscription.CallbackType.WithMessageInfo:
            sub.callback = lambda msg, info: deliver(msg, info)
        else:
            sub.callback = lambda msg: deliver(msg)

    def _wrap_publisher(self, pub, counted: _Counted) -> None:
        original = pub.publish

        def publish(msg):
            original(msg)
            counted.count += 1
            self._sent += 1
        pub.publish = publish

    def _wrap_timer(self, timer) -> None:
        original = timer.callback

        def callback():
            try:
                return original()
            finally:
                self.activity += 1
        timer.callback = callback

    def counts(self):
        """((topic, received) per subscription, (topic, published) per publisher)."""
        return (tuple((c.topic, c.count) for c in self._subscriptions),
                tuple((c.topic, c.count) for c in self._publishers))

    def matched(self):
        """(publishers matched per subscription, subscriptions matched per publisher)."""
        return (tuple(c.entity.get_publisher_count() for c in self._subscriptions),
                tuple(c.entity.get_subscription_count() for c in self._publishers))

    # --- timers ---------------------------------------------------------------------------------
    def _ros_timers(self):
        for timer in self._node.timers:
            if timer.clock.clock_type == ClockType.ROS_TIME and not timer.is_canceled():
                yield timer

    def timer_due(self) -> bool:
        """A timer on the node's ROS clock is ready to run (the clock has reached it)."""
        return any(t.time_until_next_call() <= 0 for t in self._ros_timers())

    def next_timer_ns(self, now_ns: int) -> int:
        """[ns] ROS time of the earliest next timer call, -1 without timers."""
        waits = [t.time_until_next_call() for t in self._ros_timers()]
        waits = [w for w in waits if w is not None]
        return now_ns + max(0, min(waits)) if waits else -1

    # --- acknowledging --------------------------------------------------------------------------
    def pause(self) -> None:
        """Stop acknowledging: a lock-step simulator then waits (not ready yet, or a run
        that is over)."""
        self._paused = True

    def resume(self) -> None:
        self._paused = False

    def settle(self, executor, idle: bool = False) -> None:
        """Run the callbacks that are ready, then acknowledge. idle: nothing ran since the
        last call (a quiet spin): the acknowledgement then also reports discovery."""
        for _ in range(MAX_SETTLE_ROUNDS):
            before = self.activity
            if not self.timer_due():
                executor.spin_once(timeout_sec=0.0)
                if self.activity == before:
                    break
            else:
                executor.spin_once(timeout_sec=0.0)
        self.acknowledge(with_discovery=idle)

    def _entity_sizes(self) -> tuple:
        node = self._node
        try:   # rclpy keeps them in lists; the public properties are generators
            return (len(node._subscriptions), len(node._publishers), len(node._timers))
        except (AttributeError, TypeError):
            return (sum(1 for _ in node.subscriptions), sum(1 for _ in node.publishers),
                    sum(1 for _ in node.timers))

    def acknowledge(self, with_discovery: bool = False) -> None:
        """Send what the node has done, if it changed since the last acknowledgement (and a
        lock-step simulator listens: checked when idle, the only time it can have changed
        meaningfully: before a run and between runs)."""
        if self._ack_pub is None or self._paused:
            return
        if with_discovery or not self._listened:
            self._listened = self._ack_pub.get_subscription_count() > 0
            if not self._listened:
                return
        sizes = self._entity_sizes()
        if sizes != self._sizes:
            node = self._node
            self._forget({id(e) for e in node.subscriptions} | {id(e) for e in node.publishers}
                         | {id(e) for e in node.timers})
            self.adopt()
            self._sizes = sizes
        now_ns = self._node.get_clock().now().nanoseconds
        if now_ns > 0:
            self._started = True
        matched = self.matched() if (with_discovery or not self._started) else None
        state = (now_ns, self.activity, self._sent, len(self._subscriptions), matched)
        if state == self._last_state:
            return
        self._last_state = state
        msg = self._msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now_ns, 1_000_000_000)
        msg.next_timer_ns = self.next_timer_ns(now_ns)
        topics = (tuple(c.topic for c in self._subscriptions),
                  tuple(c.topic for c in self._publishers))
        if topics != self._topics:
            self._topics = topics
            msg.subscription_topics, msg.publisher_topics = list(topics[0]), list(topics[1])
        msg.received = array.array('Q', [c.count for c in self._subscriptions])
        msg.published = array.array('Q', [c.count for c in self._publishers])
        if matched is not None:
            msg.matched_publishers = array.array('I', matched[0])
            msg.matched_subscriptions = array.array('I', matched[1])
        elif len(msg.matched_publishers) or len(msg.matched_subscriptions):
            msg.matched_publishers = array.array('I')
            msg.matched_subscriptions = array.array('I')
        self._ack_pub.publish(msg)
