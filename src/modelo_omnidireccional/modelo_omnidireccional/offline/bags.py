"""rosbag2 files with the `rosbags` library: types, reading (sqlite3 and MCAP), writing (MCAP).

No rclpy here: the recorder and the player (offline/recorder.py) move the bytes over DDS; replay and
reports read bags through these helpers without ROS.

- `typestore()`: the ROS 2 Jazzy message definitions plus the project's interfaces
  (robmovil_msgs, and tf2_msgs where the library lacks it), registered from the `.msg` text
  installed with each package, so hashes and definitions match what rosidl generated.
- `open_bag(path)`: a rosbag2 directory (metadata.yaml + .db3/.mcap files) or a single .db3 or
  .mcap file; `bag_messages()` yields (topic, msgtype, timestamp [ns], CDR bytes) in time order.
- `McapBagWriter`: rosbag2 version 8 MCAP (what Jazzy's `ros2 bag` writes and reads, and what
  Foxglove opens), one connection per topic with the QoS its publishers offered, CDR bytes stored
  as received.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

from ..core.errors import OmniError

# Packages whose messages are not (or not all) in rosbags' Jazzy store and are looked up in the
# ament index. Any other unknown `pkg/msg/Name` is looked up the same way when it is first seen.
PROJECT_INTERFACE_PACKAGES = ('robmovil_msgs',)

# Topics that are latched whatever a bag says (the map of posts, static transforms).
LATCHED_TOPICS = frozenset({'/tf_static', '/posts'})


class BagError(OmniError):
    """A bag that cannot be opened, read or written, or a type that cannot be resolved."""


# --- types --------------------------------------------------------------------------------------
def typestore(extra_packages: Iterable[str] = PROJECT_INTERFACE_PACKAGES):
    """A rosbags typestore: ROS 2 Jazzy's messages plus the project's (from their .msg files)."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    for package in extra_packages:
        register_package(store, package)
    ensure_types(store, ['tf2_msgs/msg/TFMessage'])
    return store


def _package_msg_dir(package: str) -> Path:
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    try:
        return Path(get_package_share_directory(package)) / 'msg'
    except PackageNotFoundError:
        raise BagError(f'message package {package!r} is not installed (not in the ament '
                       'index): was the workspace sourced?') from None


def register_package(store, package: str) -> list[str]:
    """Register every `<share>/<package>/msg/*.msg` in the store; returns the names registered."""
    from rosbags.typesys import get_types_from_msg
    msg_dir = _package_msg_dir(package)
    files = sorted(msg_dir.glob('*.msg'))
    if not files:
        raise BagError(f'no .msg files in {msg_dir}')
    types = {}
    for path in files:
        types.update(get_types_from_msg(path.read_text(encoding='utf-8'),
                                        f'{package}/msg/{path.stem}'))
    new = {name: fields for name, fields in types.items() if name not in store.fielddefs}
    store.register(new)
    return sorted(new)


def ensure_types(store, msgtypes: Iterable[str]) -> None:
    """Make each `pkg/msg/Name`, and every type it refers to, known to the store, registering
    the packages concerned from their installed .msg files."""
    tried: set[str] = set()
    for msgtype in msgtypes:
        while (missing := _first_unknown(store, msgtype)) is not None:
            package = missing.split('/')[0]
            if package in tried:
                raise BagError(f'type {missing!r} (needed by {msgtype!r}) is not defined by '
                               f'package {package!r}')
            tried.add(package)
            register_package(store, package)


_UNKNOWN = re.compile(r"Type '([^']+)' is unknown")


def _first_unknown(store, msgtype: str) -> str | None:
    """None when msgtype and all it refers to are known; else one unknown type's name."""
    from rosbags.typesys import TypesysError
    if msgtype not in store.fielddefs:
        return msgtype
    try:
        store.generate_msgdef(msgtype, ros_version=2)
    except TypesysError as exc:
        match = _UNKNOWN.search(str(exc))
        if match is None:
            raise BagError(f'type {msgtype!r}: {exc}') from None
        return match.group(1)
    return None


def deserialize(store, raw: bytes, msgtype: str):
    """CDR bytes -> a rosbags message object (attributes named as in the .msg)."""
    return store.deserialize_cdr(raw, msgtype)


def serialize(store, message, msgtype: str) -> bytes:
    return bytes(store.serialize_cdr(message, msgtype))


# --- QoS ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class QosSummary:
    """What a player needs from the QoS the recorded publishers offered."""
    reliable: bool
    transient_local: bool


def summarize_qos(topic: str, offered: Sequence) -> QosSummary:
    """Reliable unless every offered profile was best effort (a reliable publisher matches both
    kinds of subscriber); transient local if any publisher latched, or for LATCHED_TOPICS."""
    from rosbags.interfaces import QosDurability, QosReliability
    best_effort = bool(offered) and all(q.reliability == QosReliability.BEST_EFFORT
                                        for q in offered)
    latched = topic in LATCHED_TOPICS or any(q.durability == QosDurability.TRANSIENT_LOCAL
                                             for q in offered)
    return QosSummary(reliable=not best_effort, transient_local=latched)


def make_qos(history: int, depth: int, reliability: int, durability: int,
             deadline_ns: int, lifespan_ns: int, liveliness: int, lease_ns: int,
             avoid_ros_namespace_conventions: bool = False):
    """A rosbags Qos from rmw's enum values and durations in nanoseconds (what rclpy reports)."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    def enum(cls, value, fallback):
        try:
            return cls(int(value))
        except ValueError:
            return fallback

    def span(ns: int):
        ns = max(0, int(ns))
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(enum(QosHistory, history, QosHistory.UNKNOWN), max(0, int(depth)),
               enum(QosReliability, reliability, QosReliability.UNKNOWN),
               enum(QosDurability, durability, QosDurability.UNKNOWN),
               span(deadline_ns), span(lifespan_ns),
               enum(QosLiveliness, liveliness, QosLiveliness.UNKNOWN), span(lease_ns),
               bool(avoid_ros_namespace_conventions))


# --- reading ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    timestamp: int      # [ns] the bag's timestamp (receive time when recorded by ros2 bag / us)
    raw: bytes          # CDR, as published


def open_bag(path: str | os.PathLike):
    """An opened rosbags Reader for a rosbag2 directory, a .db3 or an .mcap file; close it (or
    use it as a context manager)."""
    from rosbags.rosbag2 import Reader
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:      # rosbags raises ReaderError, FileNotFoundError, yaml errors
        raise BagError(f'{path}: cannot open as a rosbag2 bag: {exc}') from None
    return reader


def select_connections(reader, topics: Iterable[str] | None = None) -> list:
    """The reader's connections on the given topics (all when None); unknown topics are an error."""
    connections = list(reader.connections)
    if topics is None:
        return connections
    wanted = {absolute_topic(t) for t in topics}
    missing = wanted - {c.topic for c in connections}
    if missing:
        raise BagError(f'not in the bag: {", ".join(sorted(missing))}; the bag has '
                       f'{", ".join(sorted({c.topic for c in connections})) or "no topics"}')
    return [c for c in connections if c.topic in wanted]


def bag_messages(path: str | os.PathLike, topics: Iterable[str] | None = None
                 ) -> Iterator[BagMessage]:
    """Every message of the bag (or of `topics`), in timestamp order."""
    reader = open_bag(path)
    try:
        connections = select_connections(reader, topics)
        for connection, timestamp, raw in reader.messages(connections=connections):
            yield BagMessage(connection.topic, connection.msgtype, int(timestamp), bytes(raw))
    finally:
        reader.close()


def absolute_topic(name: str) -> str:
    return name if name.startswith('/') else '/' + name


# --- writing ------------------------------------------------------------------------------------
class McapBagWriter:
    """rosbag2 (version 8) MCAP bag, written as messages arrive; always `close()` it (finally).

    The storage flushes a chunk to the file every MiB; `close()` writes the last chunk, the index
    and metadata.yaml, which `ros2 bag info`/`play` and Foxglove need."""

    def __init__(self, path: str | os.PathLike, store=None):
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
        self.path = Path(path)
        self.store = store if store is not None else typestore()
        try:
            self._writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise BagError(f'{self.path}: cannot create the bag: {exc}') from None
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self._closed = False

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence = ()) -> None:
        if topic in self._connections:
            return
        ensure_types(self.store, [msgtype])
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.store, offered_qos_profiles=list(offered_qos))
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self._connections

    def write(self, topic: str, timestamp_ns: int, raw: bytes) -> None:
        self._writer.write(self._connections[topic], int(timestamp_ns), raw)
        self.counts[topic] += 1

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
