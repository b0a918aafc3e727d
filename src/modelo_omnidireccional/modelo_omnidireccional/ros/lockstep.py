"""Lock-step simulation, a node's half: count what the node takes and sends, and tell the
simulator (on /lockstep/ack, robmovil_msgs/LockstepAck) each time the node is idle.

    class MyNode(LockstepNode): ...              # or LockstepMixin before another Node class
    participant = LockstepParticipant(node)      # before the node first spins
    ...
    executor.spin_once(timeout_sec=...)
    participant.settle(executor)                 # run what is ready, then acknowledge

The shared node runner (node_main) does this for every node on sim time (every node class of
nodes/ is a LockstepNode); the experiment runner does it for its recorder and Twist driver. A
node on wall time (the course scene, a robot) never acknowledges, and a node that does not take
part is simply not waited for.

Only rclpy's public API is used, so a node's code does not change and a newer rclpy does not
break the counting: LockstepMixin's create_subscription and create_timer hand rclpy a wrapper
of the callback (with the original's arity, decided as rclpy decides it: a subscription
callback that takes the message alone, or the message and its info; a timer callback with or
without an argument), create_publisher makes a CountedPublisher (rclpy's publisher_class), and
the destroy_* methods tell the node's LockstepEntities what is gone. So the node knows every
entity it has made and not destroyed without reading rclpy's lists, and no message a callback
takes escapes the count, whenever the subscription was made. The wrappers count only once the
participant is made: messages published before it are not counted (a latched message sent
from a constructor: the simulator cannot wait for it). Subscriptions and publishers are
reported from the adopt() after they were made (each acknowledgement adopts what is new; call
it after making subscriptions to report them before the next spin); subscriptions first
adopted once the run is under way are counted but not reported. Acknowledgements are only sent
while a lock-step simulator listens.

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
import inspect
from functools import lru_cache, wraps

from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from robmovil_msgs.msg import LockstepAck
from rosgraph_msgs.msg import Clock

from ..nodelogic.lockstep import ACK_TOPIC, CLOCK, INSTANT_TOPIC, NOT_COUNTED

# Acknowledgements are cumulative, so a lost one is replaced by the next: a short queue will do.
ACK_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
MAX_SETTLE_ROUNDS = 10_000   # callbacks run back to back before an acknowledgement at the latest

# What a subscription's messages are to the participant (by topic):
_COUNTED = 'counted'     # data: counted, reported, held while early
_CLOCK = 'clock'         # /clock: counted, reported; what was held runs after it
_CONTROL = 'control'     # NOT_COUNTED (the protocol's own, parameter events): counted only


class _Counted:
    """One subscription or counted publisher of a node, and its count since the participant."""

    __slots__ = ('entities', 'topic', 'entity', 'kind', 'count', 'adopted')

    def __init__(self, entities: 'LockstepEntities'):
        self.entities = entities
        self.topic = self.entity = self.kind = None
        self.count = 0
        self.adopted = False     # the participant has looked at it (reported, or not)

    def bind(self, entity, topic: str) -> None:
        self.entity, self.topic = entity, topic
        self.kind = _CLOCK if topic == CLOCK else _CONTROL if topic in NOT_COUNTED else _COUNTED

    def published(self) -> None:
        participant = self.entities.participant
        if participant is not None:
            self.count += 1
            participant.sent += 1


class LockstepEntities:
    """What a LockstepMixin node has made and not destroyed, in the order made (subscriptions
    and counted publishers as _Counted, rclpy Timers), and the participant that counts them
    (None until one is made). `version` changes whenever an entity is made or destroyed."""

    def __init__(self):
        self.participant = None
        self.subscriptions: list[_Counted] = []
        self.publishers: list[_Counted] = []
        self.timers: list = []
        self.version = 0

    def subscription_callback(self, callback):
        """(record, the callback to hand rclpy): the callback with its arity, its messages
        counted by the participant once there is one."""
        record = _Counted(self)

        def deliver(*args):
            participant = self.participant
            if participant is None:
                return callback(*args)   # no participant (yet): as rclpy would run it
            participant.deliver(record, callback, args)

        arity = _message_arity(callback)
        if arity == 1:
            return record, lambda msg: deliver(msg)
        if arity == 2:
            return record, lambda msg, info: deliver(msg, info)
        return record, callback   # neither: rclpy refuses it, with its own message

    def timer_callback(self, callback):
        """The timer callback to hand rclpy: with the original's arity, its calls counted as
        activity once there is a participant (None stays None: a Rate's timer)."""
        if callback is None:
            return None

        def run(*args):
            participant = self.participant
            if participant is None:
                return callback(*args)
            try:
                return callback(*args)
            finally:
                participant.activity += 1
                participant.work += 1

        return (lambda: run()) if _takes_no_argument(callback) else run

    def add_subscription(self, record: _Counted, subscription) -> None:
        record.bind(subscription, subscription.topic_name)
        self.subscriptions.append(record)
        self.version += 1

    def add_publisher(self, publisher) -> None:
        topic = publisher.topic_name
        if topic not in NOT_COUNTED:
            record = _Counted(self)
            record.bind(publisher, topic)
            publisher.lockstep_record = record
            self.publishers.append(record)
        self.version += 1

    def add_timer(self, timer) -> None:
        self.timers.append(timer)
        self.version += 1

    def forget(self, entity) -> None:
        """The node destroyed `entity` (a subscription, publisher or timer)."""
        self.subscriptions = [r for r in self.subscriptions if r.entity is not entity]
        self.publishers = [r for r in self.publishers if r.entity is not entity]
        self.timers = [t for t in self.timers if t is not entity]
        self.version += 1
        if self.participant is not None:
            self.participant.forget(entity)


def _message_arity(callback):
    """1 or 2 as rclpy's Subscription decides it (the message alone if the callback can take
    just that, else the message and its info), None if neither binds."""
    for arguments in ((object(),), (object(), object())):
        try:
            inspect.signature(callback).bind(*arguments)
        except (TypeError, ValueError):
            continue
        return len(arguments)
    return None


def _takes_no_argument(callback) -> bool:
    """A timer callback without parameters (a newer rclpy passes a TimerInfo to the others)."""
    try:
        return not inspect.signature(callback).parameters
    except (TypeError, ValueError):
        return True


class CountedPublisher(Publisher):
    """rclpy's Publisher, its publish() counted for the node's participant (made by
    LockstepMixin.create_publisher through rclpy's publisher_class)."""

    def __init__(self, *args, **kwargs):
        self.lockstep_record = None   # set by the node; stays None on NOT_COUNTED topics
        super().__init__(*args, **kwargs)

    def publish(self, msg) -> None:
        super().publish(msg)
        record = self.lockstep_record
        if record is not None:
            record.published()


@lru_cache(maxsize=None)
def _counted_class(publisher_class: type) -> type:
    if issubclass(publisher_class, CountedPublisher):
        return publisher_class
    if publisher_class is Publisher:
        return CountedPublisher
    return type(f'Counted{publisher_class.__name__}', (CountedPublisher, publisher_class), {})


def _destroyed_if_it_raises(init):
    @wraps(init)
    def __init__(self, *args, **kwargs):
        try:
            init(self, *args, **kwargs)
        except BaseException:
            # Once: an outer subclass's wrapper sees the same error.
            if not getattr(self, '_destroyed_in_init', False):
                self._destroyed_in_init = True
                try:
                    self.destroy_node()
                except Exception:      # Node.__init__ itself failed: there is no node
                    pass
            raise
    return __init__


class LockstepMixin:
    """Mixed in before an rclpy Node class (LockstepNode is the plain one): every
    subscription, publisher and timer the node makes, or rclpy makes for it (the /clock of
    use_sim_time, /parameter_events), is known to its `lockstep_entities` and counted for a
    LockstepParticipant, through rclpy's public API only (see the module doc)."""

    def __init__(self, *args, **kwargs):
        # First: Node.__init__ already makes entities through the methods below.
        self.lockstep_entities = LockstepEntities()
        super().__init__(*args, **kwargs)

    def __init_subclass__(cls, **kwargs):
        """A subclass's constructor that raises (an invalid parameter, a bad map file) destroys
        the node before the error leaves it: else the rcl node it already made stays in the
        graph, under its name, for as long as the process and its context live (harmless in
        an executable, which then exits; not in a process that makes nodes, as tests do)."""
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get('__init__')
        if init is not None:
            cls.__init__ = _destroyed_if_it_raises(init)

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        entities = self.lockstep_entities
        record, wrapped = entities.subscription_callback(callback)
        subscription = super().create_subscription(msg_type, topic, wrapped, qos_profile,
                                                   **kwargs)
        entities.add_subscription(record, subscription)
        return subscription

    def create_publisher(self, msg_type, topic, qos_profile, **kwargs):
        kwargs['publisher_class'] = _counted_class(kwargs.get('publisher_class', Publisher))
        publisher = super().create_publisher(msg_type, topic, qos_profile, **kwargs)
        self.lockstep_entities.add_publisher(publisher)
        return publisher

    def create_timer(self, timer_period_sec, callback, *args, **kwargs):
        timer = super().create_timer(timer_period_sec,
                                     self.lockstep_entities.timer_callback(callback),
                                     *args, **kwargs)
        self.lockstep_entities.add_timer(timer)
        return timer

    def destroy_subscription(self, subscription) -> bool:
        destroyed = super().destroy_subscription(subscription)
        self.lockstep_entities.forget(subscription)
        return destroyed

    def destroy_publisher(self, publisher) -> bool:
        destroyed = super().destroy_publisher(publisher)
        self.lockstep_entities.forget(publisher)
        return destroyed

    def destroy_timer(self, timer) -> bool:
        destroyed = super().destroy_timer(timer)
        self.lockstep_entities.forget(timer)
        return destroyed


class LockstepNode(LockstepMixin, Node):
    """An rclpy Node that can take part in a lock-step run (a LockstepParticipant)."""


class LockstepParticipant:
    """See the module doc. With `acknowledge=False` it only counts (the simulator's own)."""

    def __init__(self, node: Node, acknowledge: bool = True):
        entities = getattr(node, 'lockstep_entities', None)
        if not isinstance(entities, LockstepEntities):
            raise TypeError(f'a lock-step participant needs a node made with LockstepMixin (a '
                            f'LockstepNode, say), not a {type(node).__name__}: a plain node '
                            'hands rclpy callbacks that nobody counts')
        if entities.participant is not None:
            raise ValueError(f'{node.get_fully_qualified_name()} already has a lock-step '
                             'participant')
        self._node = node
        self._entities = entities
        self.activity = 0            # callbacks run so far (subscriptions and timers)
        self.work = 0                # of which timers and data messages (not /clock, control)
        self.sent = 0                # messages sent by the counted publishers
        self._subscriptions: list[_Counted] = []   # reported, in the order made
        self._publishers: list[_Counted] = []
        self._version = None         # the entities' version at the last adoption
        self._started = False        # the clock has moved: the run is under way
        self._paused = False
        # What the last acknowledgement said: its counts and next timer, its clock, and the
        # discovery it reported last (reported before the run and when idle).
        self._last_work = None
        self._reported_timer = -1    # [ns] (-1: no timer)
        self._acked_ns = -1
        self._matched = None
        self._listened = False       # a lock-step simulator subscribes to the acknowledgements
        self._announced = -1         # [ns] the instant the simulator said it moves to
        self._held: list = []        # messages taken before the clock of their instant
        self._ack_pub = None
        entities.participant = self   # counted from here on
        if acknowledge:
            self._ack_pub = node.create_publisher(LockstepAck, ACK_TOPIC, ACK_QOS)
            node.create_subscription(Clock, INSTANT_TOPIC, self._on_instant, ACK_QOS)
        self._msg = LockstepAck()    # reused: only what changed is assigned again
        self._msg.node = node.get_fully_qualified_name()
        self._topics = None
        self.adopt()

    # --- counting -------------------------------------------------------------------------------
    def adopt(self) -> None:
        """Report the node's subscriptions and publishers made since the last adoption (their
        messages are counted from when they were made, or from the participant's making).
        Subscriptions adopted once the run is under way are not reported (module doc)."""
        entities = self._entities
        for record in entities.subscriptions:
            if not record.adopted:
                record.adopted = True
                if record.kind is not _CONTROL and not self._started:
                    self._subscriptions.append(record)
        for record in entities.publishers:
            if not record.adopted:
                record.adopted = True
                self._publishers.append(record)
        self._version = entities.version

    def forget(self, entity) -> None:
        """The node destroyed `entity`: no longer reported (nor waited for)."""
        self._subscriptions = [r for r in self._subscriptions if r.entity is not entity]
        self._publishers = [r for r in self._publishers if r.entity is not entity]

    def deliver(self, record: _Counted, callback, args) -> None:
        """A message a subscription took: run now, or held until the clock of its instant."""
        kind = record.kind
        if kind is _COUNTED and self._early():
            self._held.append((record, callback, args))
            return
        self._run(record, callback, args)
        if kind is _CLOCK:
            self._release()

    def _run(self, record: _Counted, callback, args) -> None:
        try:
            callback(*args)
        finally:
            record.count += 1
            self.activity += 1
            if record.kind is _COUNTED:
                self.work += 1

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
            for record, callback, args in held:
                self._run(record, callback, args)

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
        for timer in self._entities.timers:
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

    def acknowledge(self, with_discovery: bool = False) -> None:
        """Send what the node has done, if it changed since the last acknowledgement (and a
        lock-step simulator listens: checked when idle, the only time it can have changed
        meaningfully: before a run and between runs). A clock that moved while nothing else
        did is not acknowledged unless it reached the next timer the node reported: the
        simulator does not wait for that answer (nodelogic.lockstep), and a node that only
        reacts to sensors then answers only the instants that bring it a message."""
        if self._ack_pub is None or self._paused:
            return
        if with_discovery or not self._listened:
            self._listened = self._ack_pub.get_subscription_count() > 0
            if not self._listened:
                return
        if self._entities.version != self._version:
            self.adopt()   # what the node made since
        now_ns = self._node.get_clock().now().nanoseconds
        if now_ns > 0:
            self._started = True
        matched = self.matched() if (with_discovery or not self._started) else None
        next_timer = self.next_timer_ns(now_ns)
        work = (self.work, self.sent, self._version, next_timer)   # _version: entities made
        news = work != self._last_work or (matched is not None and matched != self._matched)
        if not news and not (0 <= self._reported_timer <= now_ns and now_ns > self._acked_ns):
            return   # nothing done, no discovery news, no timer due: nothing to say
        self._last_work, self._reported_timer, self._acked_ns = work, next_timer, now_ns
        if matched is not None:
            self._matched = matched
        msg = self._msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now_ns, 1_000_000_000)
        msg.next_timer_ns = next_timer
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
