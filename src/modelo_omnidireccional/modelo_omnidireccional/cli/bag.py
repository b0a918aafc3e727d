"""./omni bag record|play: rosbag2 bags without rosbag2 (rclpy moves CDR, rosbags stores it).

record -o DIR [TOPIC ...] [--all] [--use-sim-time]
    Writes a rosbag2 (version 8) MCAP bag, which `ros2 bag info|play` and Foxglove read. Each
    topic is subscribed as soon as a publisher of it appears in the graph (polled every
    0.25 s), with the type the graph reports and a QoS compatible with its publishers
    (best effort if any publisher is, transient local when all are, so /tf_static and /posts
    arrive even when latched before the recorder started); those publishers' offered QoS go
    into the bag's metadata. The QoS is chosen when the topic first appears: a publisher that
    joins later with an incompatible QoS is not heard. Messages are written as they arrive, as received (CDR).
    Timestamp of each message: its receive time, as `ros2 bag record` does. On wall time that
    is the middleware's receive stamp (system clock); with --use-sim-time it is the recorder's
    ROS time (/clock) at the callback, as `ros2 bag record --use-sim-time`, 0 before the first
    /clock. Header stamps are untouched inside the messages.
    SIGINT and SIGTERM stop it: messages already received by the middleware are taken and
    written, then the bag is closed (index, metadata.yaml) and one summary line is printed.

play BAG [--rate R] [--topics T ...] [--clock [HZ]] [--delay S] [--wait-for-subscribers S]
    Plays a rosbag2 directory, .db3 or .mcap file with its original timing scaled by 1/R,
    publishing the stored CDR bytes. Reliable unless every recorded publisher was best effort;
    transient local (latched) when a recorded publisher was, and always for /tf_static and
    /posts. --clock publishes /clock from bag time (replacing any recorded /clock).
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest='bag_command', metavar='record|play', required=True)
    rec = sub.add_parser('record', help='record topics to a rosbag2 MCAP bag',
                         description='Record topics to a rosbag2 (v8) MCAP bag until '
                                     'SIGINT/SIGTERM.')
    rec.add_argument('-o', '--output', required=True, metavar='DIR',
                     help='bag directory to create (must not exist)')
    rec.add_argument('topics', nargs='*', metavar='TOPIC', help='topics to record')
    rec.add_argument('-a', '--all', action='store_true', help='record every topic that appears')
    rec.add_argument('--use-sim-time', action='store_true',
                     help='stamp messages with /clock time instead of wall receive time')
    rec.set_defaults(bag_handler=record_main)

    play = sub.add_parser('play', help='play a rosbag2 bag (sqlite3 or MCAP)',
                          description='Play a rosbag2 bag (directory, .db3 or .mcap) with its '
                                      'original timing.')
    play.add_argument('bag', metavar='BAG')
    play.add_argument('-r', '--rate', type=float, default=1.0,
                      help='playback speed factor (default 1.0)')
    play.add_argument('--topics', nargs='+', metavar='TOPIC', default=None,
                      help='play only these topics')
    play.add_argument('--clock', type=float, nargs='?', const=40.0, default=None, metavar='HZ',
                      help='publish /clock from bag time at HZ (default 40 when given)')
    play.add_argument('-d', '--delay', type=float, default=0.0, metavar='S',
                      help='wall seconds to wait after creating the publishers (default 0)')
    play.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                      help='wait up to S s for every played topic to have a subscriber '
                           '(default 0: do not wait)')
    play.set_defaults(bag_handler=play_main)


def main(args: argparse.Namespace) -> int:
    return args.bag_handler(args)


class _StopFlag:
    """SIGINT/SIGTERM set the flag (instead of rclpy's handlers) so the work ends in order."""

    def __init__(self):
        self.signal_name: str | None = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame):
        self.signal_name = signal.Signals(signum).name

    def __bool__(self) -> bool:
        return self.signal_name is not None

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _message_class(msgtype: str):
    """'pkg/msg/Name' -> the generated Python class, or an OmniError saying why not."""
    import importlib

    from ..offline.bags import BagError
    parts = msgtype.split('/')
    if len(parts) != 3:
        raise BagError(f'unexpected type name {msgtype!r}')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError):
        raise BagError(f'type {msgtype} is not importable here (its package is not '
                       'installed)') from None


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
            msg_class = _message_class(msgtype)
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
        from ..offline.bags import make_qos
        return make_qos(q.history.value, q.depth, q.reliability.value, q.durability.value,
                        q.deadline.nanoseconds, q.lifespan.nanoseconds, q.liveliness.value,
                        q.liveliness_lease_duration.nanoseconds,
                        q.avoid_ros_namespace_conventions)

    def on_message(self, topic: str, raw: bytes, info) -> None:
        self.callbacks += 1
        if self.use_sim_time:
            stamp = self.node.get_clock().now().nanoseconds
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


def record_main(args: argparse.Namespace) -> int:
    from ..offline.bags import BagError, McapBagWriter, absolute_topic
    if not args.topics and not args.all:
        raise BagError('name the topics to record, or --all')
    topics = None if args.all else sorted({absolute_topic(t) for t in args.topics})

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    with _StopFlag() as stop:
        writer = McapBagWriter(args.output)
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        node = None
        started = time.monotonic()
        try:
            node = rclpy.create_node(f'omni_bag_record_{os.getpid()}', parameter_overrides=[
                Parameter('use_sim_time', value=bool(args.use_sim_time))])
            recorder = Recorder(node, writer, topics, args.use_sim_time)
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            what = 'every topic' if topics is None else ' '.join(topics)
            print(f'omni bag record: recording {what} to {args.output}; Ctrl-C stops',
                  file=sys.stderr, flush=True)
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
    counts = writer.counts
    missing = [t for t in (topics or []) if t not in counts]
    summary = ', '.join(f'{t}: {n}' for t, n in sorted(counts.items())) or 'no topic'
    print(f'omni bag record: {sum(counts.values())} messages in {time.monotonic() - started:.1f} s '
          f'to {args.output} ({summary})'
          + (f'; never published: {", ".join(missing)}' if missing else ''), flush=True)
    return 0


# --- play ---------------------------------------------------------------------------------------
def play_main(args: argparse.Namespace) -> int:
    from ..offline.bags import BagError, open_bag, select_connections, summarize_qos
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise BagError(f'--rate must be positive, got {args.rate!r}')
    if args.clock is not None and not (math.isfinite(args.clock) and args.clock > 0):
        raise BagError(f'--clock must be a positive rate [Hz], got {args.clock!r}')
    if args.delay < 0 or args.wait_for_subscribers < 0:
        raise BagError('--delay and --wait-for-subscribers must not be negative')

    reader = open_bag(args.bag)
    try:
        connections = select_connections(reader, args.topics)
        if args.clock is not None:
            connections = [c for c in connections if c.topic != '/clock']
        return _play(args, reader, connections, summarize_qos)
    finally:
        reader.close()


def _play(args, reader, connections, summarize_qos) -> int:
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from ..core.errors import OmniError
    by_topic: dict[str, list] = {}
    for c in connections:
        by_topic.setdefault(c.topic, []).append(c)

    with _StopFlag() as stop:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        node = None
        try:
            node = rclpy.create_node(f'omni_bag_play_{os.getpid()}')
            log = node.get_logger()
            publishers = {}
            for topic, conns in sorted(by_topic.items()):
                msgtype = conns[0].msgtype
                try:
                    msg_class = _message_class(msgtype)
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
            if args.clock is not None:
                from rosgraph_msgs.msg import Clock
                clock_pub = node.create_publisher(Clock, '/clock', 10)

            deadline = time.monotonic() + args.wait_for_subscribers
            while not stop and time.monotonic() < deadline and \
                    any(p.get_subscription_count() == 0 for p in publishers.values()):
                time.sleep(0.02)
            end = time.monotonic() + args.delay
            while not stop and time.monotonic() < end:
                time.sleep(min(0.05, max(0.0, end - time.monotonic())))

            played = _play_loop(args, reader, [c for c in connections if c.topic in publishers],
                                publishers, clock_pub, stop)
            if not stop:
                # Give reliable subscribers the last messages before the publishers go away.
                for pub in publishers.values():
                    pub.wait_for_all_acked(Duration(seconds=1.0))
        finally:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    print(f'omni bag play: {played} messages on {len(publishers)} topics'
          + (f' (stopped by {stop.signal_name})' if stop else ''), flush=True)
    return 0


def _play_loop(args, reader, connections, publishers, clock_pub, stop) -> int:
    from rosgraph_msgs.msg import Clock
    played = 0
    wall0 = bag0 = None
    clock_period = 1.0 / args.clock if clock_pub is not None else None
    next_clock = None

    def bag_now(wall: float) -> int:
        return bag0 + int((wall - wall0) * args.rate * 1e9)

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
        target = wall0 + (timestamp - bag0) / (args.rate * 1e9)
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
