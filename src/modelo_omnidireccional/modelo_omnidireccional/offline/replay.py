"""Offline replay of a recorded rosbag2 bag through the nodes' logic (`./omni replay`).

`replay_bag(BAG, OUT, nodes=('odometry', 'detector', 'ekf'))` reads BAG (sqlite3 or MCAP, e.g.
a course-scene recording) in log-time order and hands each message to the chosen nodes' own
processors (modelo_omnidireccional.nodelogic: the nodes' checks, message building and log
lines, written once; same parameter tables and `build_config`), which build rosbags messages
here where the nodes have them build rclpy ones. It runs as fast as the machine allows,
without DDS or clocks, so the result is a function of the bag and the parameters only. It writes the MCAP bag OUT: every recorded
message (bytes untouched) except what a replayed node produces, plus the new outputs, each
stamped with the log time of the input message that produced it.

    node      consumes                         produces (recorded copies are dropped)
    odometry  /robot/encoders                  /robot/odometry; /robot/odometry/pose;
                                               /tf odom -> base_link
    detector  /robot/front_laser/scan; TF      /landmarks; /landmarks/markers
    ekf       /robot/odometry; /landmarks;     /robot/odometry_ekf; /ekf/pose; /tf map ->
              /posts; TF (map -> odom)         base_link_ekf (and map -> odom with
                                               publish_map_to_odom); /ekf/hypotheses;
                                               /ekf/diagnostics at diagnostics_rate on the
                                               bag's log time

A replayed node's input that another replayed node produces comes from that node only (the
recorded copy is dropped): `--nodes odometry,ekf` runs the EKF on the new odometry. Not
re-made: the odometry node's wheel commands (timer-driven; the recorded ones drove the robot).
The EKF's diagnostics, timer-driven on the node, are made by the same code (the processor's
``diagnostics``) every 1 / diagnostics_rate of log time from the first message, with the log
time as the node's clock.

Parameters: each node's declared defaults (PARAMS), then the package's config/<node>.yaml,
then `params_file` (ROS 2 format: `node_name: ros__parameters: ...` or `/**:`), checked as
rclpy and the node check them (type, range, choices, then build_config); an error is one line.

Where the node would wait for /posts and the bag has none (course-scene recordings hold only
/tf and the sensors) and map_file is empty, the EKF uses the default world's posts (the course
scene's) and says so.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import yaml

from . import bags
from ..core.ekf import validate_posts
from ..core.errors import ConfigError, OmniError
from ..launching import config_path
from ..nodelogic import detector, ekf, odometry
from ..nodelogic.detector import LANDMARKS, LANDMARKS_T, MARKERS, MARKERS_T, DetectorProcessor
from ..nodelogic.ekf import ODOMETRY_EKF, EkfProcessor, load_map_file
from ..nodelogic.messages import ODOMETRY_T, POSE_WITH_COVARIANCE_T, TF_T, RosbagsMessages
from ..nodelogic.odometry import ODOMETRY, TF, OdometryProcessor
from ..ros import qos
from ..nodelogic.params import checked_value, defaults
from ..nodelogic.tf import TransformTree

NODE_CHOICES = ('odometry', 'detector', 'ekf')

ENCODERS, SCAN, POSTS = '/robot/encoders', '/robot/front_laser/scan', '/posts'
DIAGNOSTICS, TF_STATIC = '/ekf/diagnostics', '/tf_static'
# Parameters rclpy declares itself; a params file may set them for any node.
_ROS_OWNED = frozenset({'use_sim_time', 'start_type_description_service', 'qos_overrides'})
# Outputs of a replayed node that depend on its timers, not on its inputs: dropped, not re-made.
_NOT_REMADE: frozenset = frozenset()
_REFUSALS_LOGGED = 10   # per node; later ones are only counted (the node throttles its warnings)


class ReplayError(OmniError):
    """The replay cannot start: bad arguments, parameters or bag."""


KINDS = {'odometry': odometry, 'detector': detector, 'ekf': ekf}   # their node logic


# --- parameters ---------------------------------------------------------------------------------
def parse_nodes(text: str | Iterable[str]) -> tuple[str, ...]:
    """'odometry,ekf' (or a list) -> the names in pipeline order; unknown or empty: ReplayError."""
    names = [n.strip() for n in (text.split(',') if isinstance(text, str) else text)]
    names = [n for n in names if n]
    unknown = [n for n in names if n not in KINDS]
    if unknown or not names:
        raise ReplayError(f"--nodes must list some of {', '.join(NODE_CHOICES)}, got "
                          f"{','.join(names) if names else 'nothing'}")
    return tuple(n for n in NODE_CHOICES if n in names)


def _file_values(path: str, node_name: str) -> tuple[dict, dict]:
    """(the `/**` section's values, the node's section's values) of a ROS 2 parameters file,
    read by rclpy's own parser; ReplayError with one line when the file is unusable."""
    from rclpy.parameter import parameter_dict_from_yaml_file, parameter_value_to_python
    try:
        with open(path, encoding='utf-8') as f:
            document = yaml.safe_load(f)
    except OSError as error:
        raise ReplayError(f'parameters file {path}: {error.strerror or error}') from None
    except yaml.YAMLError as error:
        raise ReplayError(f'parameters file {path} is not valid YAML: '
                          f'{" ".join(str(error).split())}') from None
    if document is None:
        return {}, {}
    if not isinstance(document, dict):
        raise ReplayError(f'parameters file {path}: expected `node_name: ros__parameters: '
                          '{...}` entries')
    sections = []
    if '/**' in document:
        sections.append('/**')
    own = [key for key in document
           if str(key).lstrip('/') == node_name or str(key) == f'/**/{node_name}']
    values = []
    for keys in (sections, own):
        found = {}
        for key in keys:
            section = document[key]
            if isinstance(section, dict) and 'ros__parameters' in section \
                    and section['ros__parameters'] is None:
                continue   # `ros__parameters:` with nothing under it
            try:
                parsed = parameter_dict_from_yaml_file(path, use_wildcard=False,
                                                       target_nodes=[key])
            except (RuntimeError, TypeError, ValueError) as error:
                raise ReplayError(f'parameters file {path}: {key}: '
                                  f'{" ".join(str(error).split())}') from None
            raw = section.get('ros__parameters') if isinstance(section, dict) else None
            raw = raw if isinstance(raw, dict) else {}
            for name, msg in parsed.items():
                value = parameter_value_to_python(msg.value)
                if isinstance(value, str) and isinstance(raw.get(name), float):
                    # rclpy's parser passes each value through str() and YAML again, and
                    # str(1e-06) reads back as text; the file holds a float (as rcl reads it).
                    value = raw[name]
                found[name] = value
        values.append(found)
    return values[0], values[1]


def _apply_params_file(path: str, kind, values: dict) -> None:
    specs = {p.name: p for p in kind.PARAMS}
    wildcard, own = _file_values(path, kind.NODE_NAME)
    for name, value in list(wildcard.items()) + list(own.items()):
        spec = specs.get(name)
        if spec is None:
            if name in own and name not in _ROS_OWNED:
                raise ReplayError(f'parameters file {path}: {kind.NODE_NAME} has no '
                                  f'parameter {name!r}')
            continue   # /** is for every node: the others' parameters are not ours
        try:
            values[name] = checked_value(spec, value)
        except ConfigError as error:
            raise ReplayError(f'{path}: {kind.NODE_NAME} parameter {error}') from None


def node_parameters(node: str, params_file: str | None = None) -> dict:
    """The parameter values node ('odometry', 'detector', 'ekf') runs with under ./omni up:
    declared defaults, then config/<node>.yaml, then params_file."""
    kind = KINDS[node]
    values = defaults(kind.PARAMS)
    default_file = config_path(kind.EXECUTABLE)
    for path in ([default_file] if default_file else []) + ([params_file] if params_file else []):
        _apply_params_file(str(path), kind, values)
    return values


def node_config(node: str, params_file: str | None = None):
    """The node's build_config of node_parameters (its validated configuration dataclass)."""
    kind = KINDS[node]
    try:
        return kind.build_config(dict(node_parameters(node, params_file)))
    except ConfigError as error:
        raise ReplayError(f'{kind.NODE_NAME}: invalid parameter: {error}') from None


# --- output topics ------------------------------------------------------------------------------

def _qos(profile):
    return bags.make_qos(profile.history.value, profile.depth, profile.reliability.value,
                         profile.durability.value, profile.deadline.nanoseconds,
                         profile.lifespan.nanoseconds, profile.liveliness.value,
                         profile.liveliness_lease_duration.nanoseconds,
                         profile.avoid_ros_namespace_conventions)


def _frame(name: str) -> str:
    return name.lstrip('/')


# --- the replay ---------------------------------------------------------------------------------
@dataclass
class ReplayResult:
    """What a replay read, wrote, dropped and refused."""

    output: Path
    nodes: tuple
    messages_read: int = 0
    seconds: float = 0.0                                     # wall time of the replay
    written: dict = field(default_factory=dict)              # topic -> messages written
    produced: dict = field(default_factory=dict)             # topic -> new messages among them
    replaced: dict = field(default_factory=dict)             # topic -> recorded messages dropped
    replaced_transforms: dict = field(default_factory=dict)  # 'parent -> child' -> dropped
    not_remade: dict = field(default_factory=dict)           # topic -> recorded, dropped
    refused: dict = field(default_factory=dict)              # (node, reason) -> count
    not_copied: dict = field(default_factory=dict)           # topic -> reason (type unknown)
    notes: list = field(default_factory=list)                # what each node decided, once

    def refused_count(self, node: str | None = None) -> int:
        return sum(n for (who, _), n in self.refused.items() if node in (None, who))

    def summary_lines(self) -> list[str]:
        rate = self.messages_read / self.seconds if self.seconds > 0 else float('inf')
        lines = [f'{self.messages_read} messages replayed through {", ".join(self.nodes)} in '
                 f'{self.seconds:.2f} s ({rate:.0f} messages/s) -> {self.output}']
        if self.produced:
            lines.append('new: ' + ', '.join(f'{t} {n}' for t, n in sorted(self.produced.items())))
        dropped = [f'{t} {n}' for t, n in sorted(self.replaced.items())]
        dropped += [f'/tf {e} {n}' for e, n in sorted(self.replaced_transforms.items())]
        if dropped:
            lines.append('recorded outputs replaced: ' + ', '.join(dropped))
        if self.not_remade:
            lines.append('recorded outputs dropped, not re-made (timer-driven): ' + ', '.join(
                f'{t} {n}' for t, n in sorted(self.not_remade.items())))
        for (node, reason), n in sorted(self.refused.items()):
            lines.append(f'{node}: {n} input message(s) refused: {reason}')
        for topic, reason in sorted(self.not_copied.items()):
            lines.append(f'not copied: {topic}: {reason}')
        return lines


class _Session:
    """The message bus of one replay: the bag's messages and the nodes' outputs, in order."""

    def __init__(self, store, writer: bags.McapBagWriter, result: ReplayResult, log):
        self.store = store
        self.writer = writer
        self.result = result
        self.log = log
        self.tf = TransformTree(lambda text: self.refuse('tf', text, None))
        self.subscribers: dict[str, list] = {}
        self.replaced_topics: set[str] = set()
        self.replaced_edges: set[tuple[str, str]] = set()
        self._logged: dict[str, int] = {}
        self.log_time = 0   # [ns] of the input being processed: the stamp of every output
        self.timers: list = []   # [period ns, next ns or None, callback]: a node's timers

    def add_timer(self, period_s: float, callback) -> None:
        """callback() every period_s of log time, the first a period after the first message
        (as a node's timer fires a period after it is created)."""
        self.timers.append([max(1, int(round(period_s * 1e9))), None, callback])

    def _fire_timers(self, log_time: int) -> None:
        for timer in self.timers:
            period, due, callback = timer
            if due is None:
                timer[1] = log_time + period
                continue
            while due <= log_time:
                self.log_time = due
                callback()
                due += period
            timer[1] = due
        self.log_time = log_time

    # --- wiring -------------------------------------------------------------------------------
    def subscribe(self, topic: str, callback) -> None:
        self.subscribers.setdefault(topic, []).append(callback)

    def note(self, node: str, text: str) -> None:
        self.result.notes.append(f'{node}: {text}')
        self.log(f'{node}: {text}')

    def refuse(self, node: str, reason: str, log_time: Optional[int] = -1) -> None:
        log_time = self.log_time if log_time == -1 else log_time
        key = (node, reason)
        self.result.refused[key] = self.result.refused.get(key, 0) + 1
        shown = self._logged.get(node, 0)
        if shown < _REFUSALS_LOGGED:
            self._logged[node] = shown + 1
            when = f' (log time {log_time * 1e-9:.9f} s)' if log_time is not None else ''
            more = '; further refusals only counted' if shown + 1 == _REFUSALS_LOGGED else ''
            self.log(f'{node}: {reason}{when}{more}')

    # --- input --------------------------------------------------------------------------------
    def feed(self, connection, log_time: int, raw: bytes) -> None:
        topic = connection.topic
        if self.timers:
            self._fire_timers(log_time)
        self.log_time = log_time
        self.result.messages_read += 1
        if topic in self.replaced_topics:
            counts = self.result.not_remade if topic in _NOT_REMADE else self.result.replaced
            counts[topic] = counts.get(topic, 0) + 1
            return
        consumers = self.subscribers.get(topic, ())
        msg = None
        if topic in (TF, TF_STATIC) or consumers:
            msg = self._deserialize(topic, connection.msgtype, raw)
        if topic == TF and msg is not None and self.replaced_edges:
            kept = []
            for t in msg.transforms:
                edge = (_frame(t.header.frame_id), _frame(t.child_frame_id))
                if edge in self.replaced_edges:
                    name = f'{edge[0]} -> {edge[1]}'
                    counts = self.result.replaced_transforms
                    counts[name] = counts.get(name, 0) + 1
                else:
                    kept.append(t)
            if len(kept) != len(msg.transforms):
                if not kept:
                    return
                msg = self.store.types[TF_T](transforms=kept)
                raw = bags.serialize(self.store, msg, TF_T)
        self._write(topic, connection.msgtype, log_time, raw, connection)
        if msg is not None:
            self._deliver(topic, msg)

    def _deserialize(self, topic: str, msgtype: str, raw: bytes):
        try:
            return bags.deserialize(self.store, raw, msgtype)
        except Exception as error:   # rosbags raises several types on truncated or alien CDR
            node = next((name for name, t in (('odometry', ENCODERS), ('detector', SCAN))
                         if t == topic), 'replay')
            self.refuse(node, f'{topic}: cannot deserialize a {msgtype}: '
                              f'{" ".join(str(error).split()) or type(error).__name__}')
            return None

    def _write(self, topic: str, msgtype: str, log_time: int, raw: bytes, connection=None,
               profile=None) -> None:
        if topic in self.result.not_copied:
            return
        if not self.writer.has_topic(topic):
            offered = []
            if connection is not None:
                offered = list(getattr(getattr(connection, 'ext', None),
                                       'offered_qos_profiles', None) or [])
            elif profile is not None:
                offered = [_qos(profile)]
            try:
                self.writer.add_topic(topic, msgtype, offered)
            except bags.BagError as error:
                self.result.not_copied[topic] = str(error)
                self.log(f'{topic} not copied: {error}')
                return
        self.writer.write(topic, log_time, raw)
        self.result.written[topic] = self.result.written.get(topic, 0) + 1

    def _deliver(self, topic: str, msg) -> None:
        if topic in (TF, TF_STATIC):
            self.tf.store(msg, topic == TF_STATIC)
        for callback in self.subscribers.get(topic, ()):
            callback(msg)

    # --- output -------------------------------------------------------------------------------
    def publish(self, topic: str, msgtype: str, msg, profile) -> None:
        """Write a node's output at the current log time, then deliver it as a subscriber
        would get it: deserialized from the bytes (so float32 fields arrive rounded)."""
        raw = bags.serialize(self.store, msg, msgtype)
        self._write(topic, msgtype, self.log_time, raw, profile=profile)
        self.result.produced[topic] = self.result.produced.get(topic, 0) + 1
        self._deliver(topic, bags.deserialize(self.store, raw, msgtype))


# --- the nodes' logic: the nodes' own processors, wired to the bag -----------------------------
class _Replayed:
    """One node's processor on the session: `outputs` maps each topic it publishes to
    (message type, QoS profile); its refusals are counted, its other lines become notes."""

    def __init__(self, node: str, session: _Session, outputs: dict):
        self.node, self.session, self.outputs = node, session, outputs
        self._noted_keys: set[str] = set()
        session.replaced_topics.update(t for t in outputs if t != TF)

    def wire(self, topic: str, handler) -> None:
        self.session.subscribe(topic, lambda msg: self.handle(handler(msg)))

    def handle(self, step) -> None:
        for line in step.lines:
            if line.refusal:
                self.session.refuse(self.node, line.text)
            elif line.level == 'debug':
                continue
            elif line.throttle <= 0.0 or line.key not in self._noted_keys:
                # A warning the node repeats (throttled) while a condition lasts: said once.
                self._noted_keys.add(line.key)
                self.session.note(self.node, f'{line.text} (log time '
                                             f'{self.session.log_time * 1e-9:.9f} s)')
        for topic, msg in step.outputs:
            msgtype, profile = self.outputs[topic]
            self.session.publish(topic, msgtype, msg, profile)


def _replay_odometry(config, session: _Session) -> None:
    processor = OdometryProcessor(config, RosbagsMessages(session.store))
    outputs = {ODOMETRY: (ODOMETRY_T, qos.DEFAULT), TF: (TF_T, qos.TF),
               odometry.POSE: (POSE_WITH_COVARIANCE_T, qos.DEFAULT)}
    _Replayed('odometry', session, outputs).wire(ENCODERS, processor.on_encoders)
    if config.publish_tf:
        session.replaced_edges.add((_frame(config.odom_frame), _frame(config.base_frame)))


def _replay_detector(config, session: _Session) -> None:
    processor = DetectorProcessor(config, RosbagsMessages(session.store), session.tf)
    outputs = {LANDMARKS: (LANDMARKS_T, qos.DEFAULT), MARKERS: (MARKERS_T, qos.DEFAULT)}
    _Replayed('detector', session, outputs).wire(SCAN, processor.on_scan)


def _replay_ekf(config, session: _Session, bag_has_posts: bool) -> None:
    """The filter never restarts (parameters do not change during a replay); its diagnostics
    come at diagnostics_rate on the log time."""
    posts, map_source = None, ''
    if config.map_file:
        try:
            posts = load_map_file(config.map_file)
        except ConfigError as error:
            raise ReplayError(f'{ekf.NODE_NAME}: invalid parameter: map_file: '
                              f'{error}') from None
        map_source = config.map_file
    elif not bag_has_posts:
        from ..sim import default_world_path, load_world
        path = default_world_path()
        posts = validate_posts(load_world(path).world.posts)
        map_source = f'the default world {path.name}'
        session.note('ekf', f'map: {len(posts)} posts from {map_source} (the bag has no '
                            '/posts and map_file is empty)')
    processor = EkfProcessor(config, RosbagsMessages(session.store), session.tf, posts,
                             map_source)
    replayed = _Replayed('ekf', session, {ODOMETRY_EKF: (ODOMETRY_T, qos.DEFAULT),
                                          ekf.POSE: (POSE_WITH_COVARIANCE_T, qos.DEFAULT),
                                          TF: (TF_T, qos.TF),
                                          ekf.HYPOTHESES: (ekf.POSE_ARRAY_T, qos.DEFAULT),
                                          DIAGNOSTICS: (ekf.DIAGNOSTIC_ARRAY_T, qos.DEFAULT)})
    now = lambda: session.log_time * 1e-9   # noqa: E731 (the node's clock: the log time)
    replayed.wire(POSTS, processor.on_posts)
    replayed.wire(ODOMETRY, lambda msg: processor.on_odometry(msg, now()))
    replayed.wire(LANDMARKS, lambda msg: processor.on_landmarks(msg, now()))
    session.add_timer(1.0 / config.diagnostics_rate, lambda: session.publish(
        DIAGNOSTICS, ekf.DIAGNOSTIC_ARRAY_T, processor.diagnostics(now()), qos.DEFAULT))
    session.replaced_edges.add((_frame(config.map_frame), _frame(config.ekf_frame)))
    if config.publish_map_to_odom:
        session.replaced_edges.add((_frame(config.map_frame), _frame(config.odom_frame)))



def _stderr(text: str) -> None:
    print(f'omni replay: {text}', file=sys.stderr)


def replay_bag(bag, output, nodes=NODE_CHOICES, params_file: str | None = None,
               log: Callable[[str], None] | None = _stderr) -> ReplayResult:
    """Replay bag through `nodes` (names or 'odometry,detector,ekf') into the new MCAP bag
    `output`; see the module doc. Raises ReplayError (or bags.BagError) before writing
    anything when the arguments, parameters or bag are unusable."""
    log = log or (lambda text: None)
    names = parse_nodes(nodes)
    configs = {name: node_config(name, params_file) for name in names}
    output = Path(output)
    if output.exists():
        raise ReplayError(f'{output} exists already: give a new output directory')
    store = bags.typestore()
    reader = bags.open_bag(bag)
    result = ReplayResult(output=output, nodes=names)
    started = time.perf_counter()
    try:
        connections = list(reader.connections)
        bag_has_posts = any(c.topic == POSTS for c in connections)
        writer = bags.McapBagWriter(output, store)
        try:
            session = _Session(store, writer, result, log)
            # Built in pipeline order, so an input reaches odometry before the EKF sees it.
            if 'odometry' in configs:
                _replay_odometry(configs['odometry'], session)
            if 'detector' in configs:
                _replay_detector(configs['detector'], session)
            if 'ekf' in configs:
                _replay_ekf(configs['ekf'], session, bag_has_posts)
            for connection, timestamp, raw in reader.messages(connections=connections):
                session.feed(connection, int(timestamp), bytes(raw))
        finally:
            writer.close()
    finally:
        reader.close()
    result.seconds = time.perf_counter() - started
    return result
