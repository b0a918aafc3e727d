"""A minimal client of the viewer's WebSocket protocol (foxglove.sdk.v1), on `websockets`:
what the tests and the bench use to see what a Foxglove app would receive.

It reads serverInfo, subscribes to the advertised channels it wants as they come, and keeps
every messageData frame (opcode 1: u32 subscription id, u64 log time, the CDR payload) with
its wall receive time, and every `time` broadcast (opcode 2).
"""
from __future__ import annotations

import asyncio
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

from .server import SUBPROTOCOL

MESSAGE_DATA, TIME = 0x01, 0x02


@dataclass
class Session:
    info: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)           # topic -> advertised channel
    subscribed: set = field(default_factory=set)           # topics subscribed to
    messages: dict = field(default_factory=dict)           # topic -> [(log_time, payload, t)]
    times: list = field(default_factory=list)              # broadcast times [ns]
    statuses: list = field(default_factory=list)
    unadvertised: list = field(default_factory=list)       # channel ids
    # Both kinds of frame in the order they came: (topic, log time) or ('time', broadcast time).
    timeline: list = field(default_factory=list)

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, ()))


async def collect(url: str, topics: Iterable[str] | None, done: Callable[[Session], bool],
                  timeout: float, clock: Callable[[], int] = time.time_ns) -> Session:
    """Subscribes to `topics` (every advertised one when None; every advertised channel is
    kept in session.channels) until done(session) or
    `timeout` [s] of wall time; receive times are clock() at each frame."""
    import websockets
    wanted = None if topics is None else set(topics)
    session = Session()
    by_sub: dict[int, str] = {}
    sub_of_channel: dict[int, int] = {}
    deadline = time.monotonic() + timeout
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None,
                                  open_timeout=timeout) as ws:
        while time.monotonic() < deadline and not done(session):
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, bytes):
                if frame[0] == MESSAGE_DATA:
                    _, sid, log_time = struct.unpack_from('<BIQ', frame)
                    topic = by_sub.get(sid)
                    if topic is not None:
                        session.messages.setdefault(topic, []).append(
                            (log_time, frame[13:], clock()))
                        session.timeline.append((topic, log_time))
                elif frame[0] == TIME:
                    session.times.append(struct.unpack_from('<Q', frame, 1)[0])
                    session.timeline.append(('time', session.times[-1]))
                continue
            message = json.loads(frame)
            op = message.get('op')
            if op == 'serverInfo':
                session.info = message
            elif op == 'advertise':
                new = []
                for channel in message['channels']:
                    topic = channel['topic']
                    session.channels[topic] = channel
                    if (wanted is None or topic in wanted) and topic not in session.subscribed:
                        session.subscribed.add(topic)
                        sid = len(by_sub) + 1
                        by_sub[sid] = topic
                        sub_of_channel[channel['id']] = sid
                        new.append({'id': sid, 'channelId': channel['id']})
                if new:
                    await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': new}))
            elif op == 'unadvertise':
                session.unadvertised += message.get('channelIds', [])
            elif op == 'status':
                session.statuses.append(message)
                text = message.get('message', '')
                # foxglove-sdk 0.30.3 may send a channel's advertise before the channel is
                # registered for this client: a subscription sent at once is then refused
                # with this status, and is simply sent again.
                if text.startswith('Unknown channel ID'):
                    channel_id = int(text.rsplit(':', 1)[1])
                    sid = sub_of_channel.get(channel_id)
                    if sid is not None:
                        await asyncio.sleep(0.05)
                        await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                            {'id': sid, 'channelId': channel_id}]}))
    return session
