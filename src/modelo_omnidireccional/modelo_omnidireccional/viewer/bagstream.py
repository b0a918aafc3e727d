"""A recorded rosbag2 bag (MCAP or sqlite3, read by offline.bags) streamed to the viewer's
WebSocket server at its own timing, so a recording looks like a live run. No DDS, no rclpy.

One channel per (topic, type): CDR bytes as stored, the bag's own message definition as the
ros2msg schema (the installed .msg files when the bag has none, as course-scene bags may),
log time = the bag's timestamp. The server advertises `time` (it follows the bag's clock) and
`playbackControl` over the bag's span, so Foxglove shows a playback bar that pauses, changes
speed and seeks. Playback starts when the first client subscribes to a channel, so the app
sees the bag from its beginning. At the end the stream pauses (a seek plays it again) unless
`loop`.

Latched (transient-local) topics (/tf_static, /posts, the waypoints: sent once by their
publishers) are what a late DDS subscriber would still get, so the stream gives them the same
way: to a client that subscribes after they were played, and at every restart of the playback
(a loop or a seek) the ones stamped before the restart, which playing from there would skip.
A restart first moves the client's clock (a `time` back to the restart: Foxglove-family
clients take a clock that goes back as a seek, reset their panels and drop what they had
queued) and sends the first message RESTART_GAP of wall time later, so that the latched state
arrives after the reset and not before it (it was lost otherwise: the 3D panel emptied, with
"Missing transform from frame <front_laser> to frame <map>", at each loop). A client that
renders slowly (Lichtblick on a software rasterizer: a frame can take longer than the gap)
may still take the reset and the state in one frame and drop the state, so the latched state
goes once more LATCHED_AGAIN later.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

from ..offline.bags import open_bag, summarize_qos
from . import server as servers
from .schema import DefinitionNotFound, ros2msg_schema

LATCHED_KEEP = 100   # latched messages re-sent per topic (the newest before the time)
WAIT_STEP = 0.05     # [s] longest sleep before a stop, pause or seek is seen
RESTART_GAP = 0.5    # [s] of wall time between a restart's `time` and its first message
LATCHED_AGAIN = 2.0  # [s] of wall time after that, the latched state once more


def schema_text(connection) -> str | None:
    """The bag's definition of the connection's type, else the installed one, else None."""
    definition = getattr(connection, 'msgdef', None)
    data = getattr(definition, 'data', None) if definition is not None else None
    if data:
        return data
    try:
        return ros2msg_schema(connection.msgtype)
    except DefinitionNotFound:
        return None


class BagStream:
    """Streams an opened rosbags Reader; also the server's listener (subscriptions, playback)."""

    def __init__(self, reader, rate: float = 1.0, loop: bool = False,
                 say: Callable[[str], None] = print):
        self.reader = reader
        self.start_ns, self.end_ns = int(reader.start_time), int(reader.end_time)
        self.clock = servers.PlaybackClock(self.start_ns, speed=rate)
        self.loop = loop
        self.say = say
        self.lock = threading.Lock()
        self.seek_to: int | None = None
        self.current_ns = self.start_ns
        self.stop = threading.Event()
        self.subscribed = threading.Event()
        self.server = None
        self.context = None
        self.channel_of: dict[int, object] = {}      # connection id -> channel
        self.topic_of: dict[int, str] = {}           # channel id -> topic
        self.latched: dict[str, list] = {}           # topic -> every (log time, raw), in order
        self.played = 0

    def make_channels(self, context) -> None:
        from foxglove import Channel, Schema
        self.context = context
        by_key: dict[tuple[str, str], object] = {}
        for connection in self.reader.connections:
            key = (connection.topic, connection.msgtype)
            if key not in by_key:
                text = schema_text(connection)
                schema = None if text is None else Schema(
                    name=connection.msgtype, encoding='ros2msg', data=text.encode())
                channel = Channel(connection.topic, message_encoding='cdr', schema=schema,
                                  context=context)
                by_key[key] = channel
                self.topic_of[channel.id()] = connection.topic
            offered = getattr(connection.ext, 'offered_qos_profiles', None) or []
            if summarize_qos(connection.topic, offered).transient_local:
                self.latched.setdefault(connection.topic, [])
            self.channel_of[connection.id] = by_key[key]
        # The latched messages, read once (publishers send them once or seldom).
        latched = [c for c in self.reader.connections if c.topic in self.latched]
        if latched:
            for connection, t, raw in self.reader.messages(connections=latched):
                self.latched[connection.topic].append((int(t), bytes(raw)))

    def latched_before(self, t_ns: int, topic: str | None = None) -> list:
        """(channel, log time, raw) of the latched messages stamped before t_ns (on `topic`, or
        every latched topic), the newest LATCHED_KEEP per topic, oldest first."""
        out = []
        for name, messages in self.latched.items():
            if topic is None or name == topic:
                channel = self.channel_by_topic[name]
                out += [(channel, t, raw) for t, raw in messages if t < t_ns][-LATCHED_KEEP:]
        out.sort(key=lambda item: item[1])
        return out

    @property
    def channel_by_topic(self) -> dict:
        return {self.topic_of[c.id()]: c for c in self.channel_of.values()}

    # --- foxglove-sdk listener (its threads) --------------------------------------------------
    def on_subscribe(self, client, channel) -> None:
        self.subscribed.set()
        topic = self.topic_of.get(channel.id)
        if topic in self.latched and self.played:   # before the first play: it sends them
            # The bridge's subscription exists before this call, so these reach the new client
            # (and, the Python API having no per-client send, the others again: harmless).
            # Those at the current time itself are about to be played, or were just played.
            for target, t, raw in self.latched_before(self.current_ns + 1, topic):
                target.log(raw, log_time=t)

    def on_unsubscribe(self, client, channel) -> None:
        pass

    def on_playback_control_request(self, request):
        from foxglove.websocket import PlaybackCommand
        now = time.monotonic()
        with self.lock:
            self.clock.set_paused(request.playback_command == PlaybackCommand.Pause, now)
            if request.playback_speed and request.playback_speed > 0:
                self.clock.set_speed(float(request.playback_speed), now)
            if request.seek_time is not None:
                self.seek_to = min(max(int(request.seek_time), self.start_ns), self.end_ns)
            return self._state(request_id=request.request_id,
                               did_seek=request.seek_time is not None)

    def _state(self, request_id=None, did_seek=False, ended=False):
        from foxglove.websocket import PlaybackState, PlaybackStatus
        status = (PlaybackStatus.Ended if ended else
                  PlaybackStatus.Paused if self.clock.paused else PlaybackStatus.Playing)
        t = self.seek_to if self.seek_to is not None else self.current_ns
        return PlaybackState(status=status, current_time=int(t),
                             playback_speed=float(self.clock.speed), did_seek=did_seek,
                             request_id=request_id)

    # --- playback (its own thread) -------------------------------------------------------------
    def run(self) -> None:
        while not self.subscribed.is_set():
            if self.stop.wait(WAIT_STEP):
                return
        t_from = self.start_ns
        while not self.stop.is_set():
            ended = self._play_from(t_from)
            if self.stop.is_set():
                return
            if ended and self.loop:
                t_from = self.start_ns        # a restart: see the module doc
                continue
            if ended:
                with self.lock:
                    self.clock.set_paused(True, time.monotonic())
                self.server.broadcast_playback_state(self._state(ended=True))
                self.say('end of the bag (seek in the app to play it again; Ctrl-C stops)')
                while not self.stop.is_set() and self.seek_to is None:
                    self.stop.wait(WAIT_STEP)
            with self.lock:
                t_from, self.seek_to = (self.start_ns if self.seek_to is None
                                        else self.seek_to), None

    def _play_from(self, t_from: int) -> bool:
        """Plays from t_from to the end (True), or until a stop or a seek (False): first the
        client's clock and, RESTART_GAP later, the latched state before t_from."""
        throttle = servers.TimeThrottle()
        with self.lock:
            self.clock.seek(t_from, time.monotonic() + RESTART_GAP)
        self.current_ns = t_from
        self.server.broadcast_time(t_from)
        throttle.due(t_from)
        if self.stop.wait(RESTART_GAP):
            return False
        self._send_latched(t_from)
        again_at = time.monotonic() + LATCHED_AGAIN
        for connection, t, raw in self.reader.messages(start=t_from):
            while True:
                if self.stop.is_set():
                    return False
                with self.lock:
                    if self.seek_to is not None:
                        return False
                    paused, due = self.clock.paused, self.clock.due(t)
                delay = due - time.monotonic()
                if again_at is not None and time.monotonic() >= again_at:
                    again_at = None
                    self._send_latched(self.current_ns + 1)   # all played so far, too
                if not paused and delay <= 0:
                    break
                self.stop.wait(WAIT_STEP if paused else min(delay, WAIT_STEP))
            self.current_ns = t
            channel = self.channel_of.get(connection.id)
            channel.log(bytes(raw), log_time=t)
            self.played += 1
            if throttle.due(t):
                self.server.broadcast_time(t)
        return True

    def _send_latched(self, t_ns: int) -> None:
        for channel, t, raw in self.latched_before(t_ns):
            channel.log(raw, log_time=t)
            self.played += 1


def run(bag, host: str, port: int, stop, rate: float = 1.0, loop: bool = False,
        say: Callable[[str], None] = print, on_ready: Callable[[int], None] | None = None) -> int:
    """Stream `bag` until `stop` is true; returns the number of messages sent."""
    reader = open_bag(bag)
    try:
        stream = BagStream(reader, rate=rate, loop=loop, say=say)
        server, context = servers.start('omni view (bag)', host, port, listener=stream,
                                        playback_range=(stream.start_ns, stream.end_ns))
        try:
            stream.server = server
            stream.make_channels(context)
            span = (stream.end_ns - stream.start_ns) / 1e9
            say(f'{bag}: {len(stream.topic_of)} topics, {span:.1f} s at {rate:g}x; listening on '
                f'{servers.url(host, server.port)} (subprotocol {servers.SUBPROTOCOL}); '
                'playback starts when a client subscribes; Ctrl-C stops')
            if on_ready is not None:
                on_ready(server.port)
            thread = threading.Thread(target=stream.run, name='bag stream', daemon=True)
            thread.start()
            while not stop and thread.is_alive():
                time.sleep(WAIT_STEP)
            stream.stop.set()
            thread.join(2.0)
        finally:
            server.stop()
    finally:
        reader.close()
    return stream.played
