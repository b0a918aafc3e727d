"""The viewer's WebSocket server (foxglove-sdk) and the bag's playback clock; no rclpy here.

Each server has a foxglove Context of its own, so its channels go to it alone (a test or the
bench may run several). Every client gets a bounded outbox that drops the oldest message when
full (foxglove-sdk's `message_backlog_size`): a slow client loses frames, it never slows the
relay. It is kept small because the loopback socket buffers already hold megabytes.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..core.errors import OmniError

DEFAULT_HOST = '127.0.0.1'
DEFAULT_PORT = 8765
SUBPROTOCOL = 'foxglove.sdk.v1'
BACKLOG = 256              # messages per client before the oldest are dropped
TIME_PERIOD_NS = 50_000_000   # the `time` broadcast: at most 20 Hz


class ViewerError(OmniError):
    """The server cannot start (port in use, bad address) or a bag cannot be streamed."""


def start(name: str, host: str, port: int, *, listener=None, time: bool = False,
          playback_range: tuple[int, int] | None = None):
    """(server, context): a started foxglove WebSocket server speaking CDR, on its own context."""
    import foxglove
    from foxglove.websocket import Capability
    context = foxglove.Context()
    capabilities = [Capability.Time] if time or playback_range else []
    if playback_range is not None:
        capabilities.append(Capability.PlaybackControl)
    try:
        server = foxglove.start_server(
            name=name, host=host, port=port, capabilities=capabilities,
            server_listener=listener, supported_encodings=['cdr'], context=context,
            playback_time_range=playback_range, message_backlog_size=BACKLOG)
    except RuntimeError as exc:
        reason = str(exc).removeprefix('FoxgloveError: ')
        if 'in use' in reason:
            reason = f'port {port} is already in use (another viewer? pick one with --port)'
        raise ViewerError(f'cannot listen on {host}:{port}: {reason}') from None
    return server, context


def url(host: str, port: int) -> str:
    return f'ws://{host}:{port}'


class TimeThrottle:
    """Says when to broadcast the `time`: at most every TIME_PERIOD_NS of the clock it follows,
    and at once when that clock goes back (a loop or a seek)."""

    def __init__(self, period_ns: int = TIME_PERIOD_NS):
        self.period_ns = period_ns
        self.last: int | None = None

    def due(self, t_ns: int) -> bool:
        if self.last is None or t_ns < self.last or t_ns - self.last >= self.period_ns:
            self.last = t_ns
            return True
        return False


@dataclass
class PlaybackClock:
    """Bag time <-> wall time for streaming at `speed` (bag seconds per wall second), with
    pause and seek: `due(t)` is the wall time [s] at which the message stamped t [ns] is due.
    Re-anchored at each change so that a change never makes time jump."""

    start_ns: int
    speed: float = 1.0
    paused: bool = False
    anchor_bag_ns: int = 0
    anchor_wall: float = 0.0

    def __post_init__(self):
        if not self.speed > 0:
            raise ViewerError(f'the playback speed must be positive, got {self.speed!r}')
        self.anchor_bag_ns = self.start_ns

    def start(self, wall: float) -> None:
        self.anchor_wall = wall

    def now_ns(self, wall: float) -> int:
        """Bag time at this wall time (the anchor while paused)."""
        if self.paused:
            return self.anchor_bag_ns
        return self.anchor_bag_ns + int((wall - self.anchor_wall) * self.speed * 1e9)

    def due(self, t_ns: int) -> float:
        return self.anchor_wall + (t_ns - self.anchor_bag_ns) / 1e9 / self.speed

    def set_speed(self, speed: float, wall: float) -> None:
        if speed > 0 and speed != self.speed:
            self.anchor_bag_ns, self.anchor_wall = self.now_ns(wall), wall
            self.speed = speed

    def set_paused(self, paused: bool, wall: float) -> None:
        if paused != self.paused:
            self.anchor_bag_ns, self.anchor_wall = self.now_ns(wall), wall
            self.paused = paused

    def seek(self, t_ns: int, wall: float) -> None:
        self.anchor_bag_ns, self.anchor_wall = t_ns, wall
