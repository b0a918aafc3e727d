"""Live DDS topics to the viewer's WebSocket server, as foxglove_bridge relays them.

Every topic with a publisher in the graph (polled: rclpy has no graph-event wait) becomes a
channel: CDR messages, the type's ros2msg schema. A ROS subscription exists only while a client
is subscribed to its channel, raw (the bytes rclpy received, never re-encoded); channels of
topics that leave the graph are closed. Latched topics (every publisher transient local:
/tf_static, /posts, the waypoints) are subscribed transient local and re-sent to a client that
subscribes later. Log times and the `time` broadcast follow /clock when it is published (sim
time), else the receive time.

Not in the control path: a node of its own that is in no simulator's `sync_nodes` and never
acknowledges (the lock-step topics themselves are not relayed: listening to them would change
what the nodes do), best-effort subscriptions (a best-effort reader never holds back a reliable
writer) with shallow queues, and foxglove-sdk's non-blocking log() into bounded outboxes.
"""
from __future__ import annotations

import collections
import queue
import time
from typing import Callable

from ..nodelogic.lockstep import ACK_TOPIC, CLOCK, INSTANT_TOPIC
from . import server as servers
from .schema import DefinitionNotFound, ros2msg_schema

POLL_PERIOD = 0.5       # [s] graph polling
SPIN_PERIOD = 0.05      # [s] longest wait before a client's (un)subscription or a stop is seen
DEPTH = 10              # DDS queue of a volatile subscription
NOT_RELAYED = frozenset({'/parameter_events', ACK_TOPIC, INSTANT_TOPIC})
NODE_NAME = 'omni_viewer'
# The viewer's process yields the CPU to the nodes when they compete for it (two cores here).
NICENESS = 10


class _Listener:
    """foxglove-sdk calls these on its own threads: only queue the event; the ROS work is done
    on the spinning thread."""

    def __init__(self):
        self.events: queue.SimpleQueue = queue.SimpleQueue()

    def on_subscribe(self, client, channel):
        self.events.put((True, client.id, channel.id))

    def on_unsubscribe(self, client, channel):
        self.events.put((False, client.id, channel.id))


class Relay:
    """The relay's state, driven by `spin_once()` from one thread."""

    def __init__(self, node, context, server, say: Callable[[str], None]):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        self.node = node
        self.context = context          # foxglove context the channels belong to
        self.server = server
        self.say = say
        self.listener: _Listener | None = None
        self.channels: dict[str, tuple[str, object]] = {}   # topic -> (type, channel)
        self.topic_of: dict[int, str] = {}                   # channel id -> topic
        self.clients: dict[str, set[int]] = collections.defaultdict(set)
        self.subscriptions: dict[str, object] = {}
        self.latched: dict[str, collections.deque] = {}
        self.refused: set[str] = set()
        self.sim_ns: int | None = None   # latest /clock
        self.throttle = servers.TimeThrottle()
        node.create_subscription(Clock, CLOCK, self._on_clock,
                                 QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        self._next_poll = 0.0

    # --- time -------------------------------------------------------------------------------
    def _on_clock(self, msg) -> None:
        self.sim_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        if self.throttle.due(self.sim_ns):
            self.server.broadcast_time(self.sim_ns)

    def _log_time(self) -> int:
        # The latest /clock heard; rclpy's EventsExecutor hands no message info to a raw
        # callback, so on wall time it is the callback's time.
        return self.sim_ns if self.sim_ns is not None else time.time_ns()

    # --- graph -> channels ---------------------------------------------------------------------
    def poll(self) -> None:
        from foxglove import Channel, Schema
        graph = dict(self.node.get_topic_names_and_types())
        for topic, types in sorted(graph.items()):
            if topic in NOT_RELAYED or topic in self.refused:
                continue
            msgtype = types[0]
            have = self.channels.get(topic)
            if have and have[0] == msgtype:
                continue
            if have:
                self._drop(topic)
            if not self.node.count_publishers(topic):
                continue   # only subscribers: nothing to relay
            try:
                _message_class(msgtype)
                schema = Schema(name=msgtype, encoding='ros2msg',
                                data=ros2msg_schema(msgtype).encode())
            except DefinitionNotFound:
                schema = None   # advertised without a schema, as the bridge does
            except ImportError as exc:
                self.say(f'{topic} ({msgtype}) not relayed: {exc}')
                self.refused.add(topic)
                continue
            channel = Channel(topic, message_encoding='cdr', schema=schema,
                              context=self.context)
            self.channels[topic] = (msgtype, channel)
            self.topic_of[channel.id()] = topic
        for topic in list(self.channels):
            if topic not in graph or not self.node.count_publishers(topic):
                self._drop(topic)

    def _drop(self, topic: str) -> None:
        _, channel = self.channels.pop(topic)
        self.topic_of.pop(channel.id(), None)
        self._unsubscribe(topic)
        self.clients.pop(topic, None)
        self.latched.pop(topic, None)
        channel.close()   # unadvertised to every client

    # --- client subscriptions -> ROS subscriptions ------------------------------------------
    def handle_events(self) -> None:
        while True:
            try:
                subscribe, client_id, channel_id = self.listener.events.get_nowait()
            except queue.Empty:
                return
            topic = self.topic_of.get(channel_id)
            if topic is None:
                continue
            if subscribe:
                self.clients[topic].add(client_id)
                if topic not in self.subscriptions:
                    self._subscribe(topic)
                elif topic in self.latched:
                    # The SDK's Python API cannot address one client, so every subscriber gets
                    # the latched messages again; a repeated latched message is harmless.
                    channel = self.channels[topic][1]
                    for log_time, raw in self.latched[topic]:
                        channel.log(raw, log_time=log_time)
            else:
                self.clients[topic].discard(client_id)
                if not self.clients[topic]:
                    self._unsubscribe(topic)

    def _subscribe(self, topic: str) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        msgtype, channel = self.channels[topic]
        publishers = [p for p in self.node.get_publishers_info_by_topic(topic)
                      if p.topic_type == msgtype]
        latched = bool(publishers) and all(
            p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers)
        cache = None
        if latched:   # the bridge's rule: depth = what the publishers keep
            depth = max(1, sum(max(1, p.qos_profile.depth) for p in publishers))
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
            cache = self.latched[topic] = collections.deque(maxlen=depth)
        else:
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                             reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
        log = channel.log
        log_time = self._log_time

        def on_message(raw: bytes) -> None:
            t = log_time()
            log(raw, log_time=t)
            if cache is not None:
                cache.append((t, raw))

        self.subscriptions[topic] = self.node.create_subscription(
            _message_class(msgtype), topic, on_message, qos, raw=True)

    def _unsubscribe(self, topic: str) -> None:
        subscription = self.subscriptions.pop(topic, None)
        if subscription is not None:
            self.node.destroy_subscription(subscription)

    def spin_once(self, executor) -> None:
        now = time.monotonic()
        if now >= self._next_poll:
            self._next_poll = now + POLL_PERIOD
            self.poll()
        self.handle_events()
        executor.spin_once(timeout_sec=SPIN_PERIOD)


def _message_class(msgtype: str):
    import importlib
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def run(host: str, port: int, stop, say: Callable[[str], None] = print,
        on_ready: Callable[[int], None] | None = None) -> None:
    """Relay until `stop` is true (a StopSignals or anything with a truth value). The server
    is stopped and the node destroyed on the way out, whatever happened."""
    import rclpy
    from rclpy.context import Context

    import os

    from ..ros.node_main import make_executor
    os.nice(NICENESS)
    listener = _Listener()
    server, context = servers.start('omni view', host, port, listener=listener, time=True)
    ros = Context()
    node = executor = None
    try:
        from rclpy.signals import SignalHandlerOptions
        rclpy.init(context=ros, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node(NODE_NAME, context=ros)
        executor = make_executor(context=ros)
        executor.add_node(node)
        relay = Relay(node, context, server, say)
        relay.listener = listener
        say(f'listening on {servers.url(host, server.port)} '
            f'(subprotocol {servers.SUBPROTOCOL}); Ctrl-C stops')
        if on_ready is not None:
            on_ready(server.port)
        while not stop:
            relay.spin_once(executor)
    finally:
        server.stop()
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=ros)
