"""Recording and playing rosbag2 bags over DDS without rosbag2: rclpy moves the CDR bytes,
rosbags stores them (offline.bags). `./omni bag` is the command line over this; the
experiments record their runs with the Recorder.

Recorder: each topic is subscribed as soon as a publisher of it appears in the graph (polled
every 0.25 s), with the type the graph reports and a QoS compatible with its publishers (best
effort if any publisher is, transient local when all are, so /tf_static and /posts arrive even
when latched before the recorder started); those publishers' offered QoS go into the bag's
metadata. Each message's timestamp is its receive time, as `ros2 bag record` writes it: the
middleware's receive stamp on wall time, the recorder's ROS time (/clock) with sim time.

play: the stored CDR bytes at their original timing scaled by 1/rate; reliable unless every
recorded publisher was best effort, transient local where a recorded publisher was.
"""
from __future__ import annotations

import os
import time

from .bags import BagError, summarize_qos


def message_class(msgtype: str):
    """'pkg/msg/Name' -> the generated Python class, or an OmniError saying why not."""
    import importlib

    parts = msgtype.split('/')
    if len(parts) != 3:
        raise BagError(f'unexpected type name {msgtype!r}')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError):
        raise BagError(f'type {msgtype} is not importable here (its package is not '
                       'installed)') from None


def _clock_ns(raw: bytes) -> int:
    """The time [ns] a serialized rosgraph_msgs/Clock carries."""
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock
    clock = deserialize_message(raw, Clock).clock
    return clock.sec * 1_000_000_000 + clock.nanosec


# --- record -------------------------------------------------------------------------------------
class Recorder:
    """Subscribes (raw) to topics as they appear and writes what arrives to an McapBagWriter."""

    POLL_PERIOD = 0.25   # [s] graph polling for topics that appear late
    DEPTH = 1000         # queue depth of each subscription: generous, nothing is dropped there

    def __init__(self, node, writer, topics: list[str] | None, use_sim_time: bool):
        self.node = node
        self.writer = writer
        self.topics = topics          # None: every topic
        self.use_sim_time = use_sim_time
        self.subscriptions = {}
        self.refused: set[str] = set()
        self.callbacks = 0
        # With sim time: the last instant [ns] the bag keeps (None: no end yet); messages
        # taken at a later clock are counted in after_end, not written.
        self.until_ns = None
        self.after_end = 0
        self._last_clock = None      # [ns] the last /clock recorded (sim time)
        self.repeated_clocks = 0
        self.poll()
        self.timer = node.create_timer(self.POLL_PERIOD, self.poll)

    def poll(self) -> None:
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or topic in self.refused:
                continue
            if self.topics is not None and topic not in self.topics:
                continue
            if self.topics is None and topic in ('/rosout', '/parameter_events'):
                continue
            publishers = self.node.get_publishers_info_by_topic(topic)
            if not publishers:
                continue            # only subscribers so far: the QoS to ask for is unknown
            self.subscribe(topic, types, publishers)

    def subscribe(self, topic: str, types: list[str], publishers) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from ..core.errors import OmniError
        log = self.node.get_logger()
        msgtype = types[0]
        if len(types) > 1:
            log.warning(f'{topic} has several types {types}: recording {msgtype}')
        try:
            msg_class = message_class(msgtype)
            offered = [self._offered(p.qos_profile) for p in publishers
                       if p.topic_type == msgtype]
            self.writer.add_topic(topic, msgtype, offered)
        except OmniError as exc:
            log.error(f'{topic} not recorded: {exc}')
            self.refused.add(topic)
            return
        profiles = [p.qos_profile for p in publishers if p.topic_type == msgtype]
        best_effort = any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in profiles)
        latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in profiles)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.DEPTH,
                         reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                                      else ReliabilityPolicy.RELIABLE),
                         durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                     else DurabilityPolicy.VOLATILE))
        if self.use_sim_time:
            # Stamped with the node's clock: no MessageInfo needed (rclpy's EventsExecutor
            # fails on callbacks that take one, rclpy 7.1.6).
            callback = lambda raw, t=topic: self.on_message(t, raw, None)   # noqa: E731
        else:
            callback = lambda raw, info, t=topic: self.on_message(t, raw, info)   # noqa: E731
        self.subscriptions[topic] = self.node.create_subscription(
            msg_class, topic, callback, qos, raw=True)
        log.info(f'recording {topic} ({msgtype}, {"best effort" if best_effort else "reliable"}'
                 f'{", transient local" if latched else ""})')

    @staticmethod
    def _offered(q):
        from .bags import make_qos
        return make_qos(q.history.value, q.depth, q.reliability.value, q.durability.value,
                        q.deadline.nanoseconds, q.lifespan.nanoseconds, q.liveliness.value,
                        q.liveliness_lease_duration.nanoseconds,
                        q.avoid_ros_namespace_conventions)

    def on_message(self, topic: str, raw: bytes, info) -> None:
        self.callbacks += 1
        if self.use_sim_time:
            stamp = self.node.get_clock().now().nanoseconds
            if topic == '/clock':
                # The node's clock and this recording take the same /clock in either order,
                # and a lock-step simulator sends a clock again when a node still owes
                # something for it half a wall second later: a /clock is stamped with the time
                # it carries, and recorded once, so its record does not depend on the machine's
                # speed.
                stamp = _clock_ns(raw)
                if stamp == self._last_clock:
                    self.repeated_clocks += 1
                    return
                self._last_clock = stamp
            if self.until_ns is not None and stamp > self.until_ns:
                self.after_end += 1
                return
        else:
            stamp = info.get('received_timestamp') or time.time_ns()
        self.writer.write(topic, stamp, raw)

    def drain(self, executor, budget: float = 2.0) -> None:
        """Take what the middleware already holds: spin until a spin runs no callback."""
        self.timer.cancel()
        deadline = time.monotonic() + budget
        while time.monotonic() < deadline:
            before = self.callbacks
            executor.spin_once(timeout_sec=0.05)
            if self.callbacks == before:
                break




def record(output, topics, use_sim_time: bool, stop, say=print) -> dict:
    """Record `topics` (None: every topic) to the new MCAP bag `output` until `stop` is
    true (a StopSignals); returns {topic: messages}."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from ..ros.node_main import make_executor
    from .bags import McapBagWriter
    writer = McapBagWriter(output)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node(f'omni_bag_record_{os.getpid()}', parameter_overrides=[
            Parameter('use_sim_time', value=bool(use_sim_time))])
        recorder = Recorder(node, writer, topics, use_sim_time)
        # MessageInfo callbacks (the receive stamps on wall time) need this executor.
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor() if not use_sim_time else make_executor()
        executor.add_node(node)
        what = 'every topic' if topics is None else ' '.join(topics)
        say(f'recording {what} to {output}; Ctrl-C stops')
        while not stop:
            executor.spin_once(timeout_sec=0.1)
        recorder.drain(executor)
    finally:
        try:
            writer.close()
        finally:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    return dict(writer.counts)


def play(reader, connections, stop, rate: float = 1.0, clock: float | None = None,
         delay: float = 0.0, wait_for_subscribers: float = 0.0) -> tuple[int, int]:
    """Play the bag's `connections` (offline.bags.select_connections) until the end or
    `stop`; clock: publish /clock at this rate [Hz] from bag time. Returns (messages played,
    topics)."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from ..core.errors import OmniError
    by_topic: dict[str, list] = {}
    for c in connections:
        by_topic.setdefault(c.topic, []).append(c)

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node(f'omni_bag_play_{os.getpid()}')
        log = node.get_logger()
        publishers = {}
        for topic, conns in sorted(by_topic.items()):
            msgtype = conns[0].msgtype
            try:
                msg_class = message_class(msgtype)
            except OmniError as exc:
                log.error(f'{topic} not played: {exc}')
                continue
            offered = [q for c in conns for q in getattr(c.ext, 'offered_qos_profiles', [])]
            summary = summarize_qos(topic, offered)
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=100,
                reliability=(ReliabilityPolicy.RELIABLE if summary.reliable
                             else ReliabilityPolicy.BEST_EFFORT),
                durability=(DurabilityPolicy.TRANSIENT_LOCAL if summary.transient_local
                            else DurabilityPolicy.VOLATILE))
            publishers[topic] = node.create_publisher(msg_class, topic, qos)
        clock_pub = None
        if clock is not None:
            from rosgraph_msgs.msg import Clock
            clock_pub = node.create_publisher(Clock, '/clock', 10)

        deadline = time.monotonic() + wait_for_subscribers
        while not stop and time.monotonic() < deadline and \
                any(p.get_subscription_count() == 0 for p in publishers.values()):
            time.sleep(0.02)
        end = time.monotonic() + delay
        while not stop and time.monotonic() < end:
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))

        played = _play_loop(rate, clock, reader, [c for c in connections if c.topic in publishers],
                            publishers, clock_pub, stop)
        if not stop:
            # Give reliable subscribers the last messages before the publishers go away.
            for pub in publishers.values():
                pub.wait_for_all_acked(Duration(seconds=1.0))
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return played, len(publishers)


def _play_loop(rate, clock, reader, connections, publishers, clock_pub, stop) -> int:
    from rosgraph_msgs.msg import Clock
    played = 0
    wall0 = bag0 = None
    clock_period = 1.0 / clock if clock_pub is not None else None
    next_clock = None

    def bag_now(wall: float) -> int:
        return bag0 + int((wall - wall0) * rate * 1e9)

    def publish_clock(stamp_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(max(0, stamp_ns), 1_000_000_000)
        clock_pub.publish(msg)

    for connection, timestamp, raw in reader.messages(connections=connections):
        if stop:
            break
        if wall0 is None:
            wall0, bag0 = time.monotonic(), timestamp
            if clock_pub is not None:
                publish_clock(bag0)
                next_clock = wall0 + clock_period
        target = wall0 + (timestamp - bag0) / (rate * 1e9)
        while not stop:
            now = time.monotonic()
            if next_clock is not None and now >= next_clock:
                publish_clock(bag_now(now))
                next_clock += clock_period
                continue
            if now >= target:
                break
            wake = target if next_clock is None else min(target, next_clock)
            time.sleep(min(0.05, max(0.0, wake - now)))
        if stop:
            break
        publishers[connection.topic].publish(bytes(raw))
        played += 1
    return played
