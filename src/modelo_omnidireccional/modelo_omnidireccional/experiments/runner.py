"""One experiment run: the real nodes as processes over DDS, recorded to a real bag.

    LiveRun(RunSpec(...)).execute()  ->  RunRecord (the bag, the start time, the parameters)

What happens, in order:
1. The run's parameters are written to `OUT/params.yaml` (one section per node, applied after
   each node's config/*.yaml) and, when the experiment changes the world, `OUT/world.yaml`:
   the run can be repeated by hand with `./omni up --params OUT/params.yaml`.
2. The nodes start as `./omni up` starts them (launching.NodeSet). This process records the
   run's topics into `OUT/bag` and, for experiments that command a Twist themselves, drives
   /robot/cmd_vel at 20 Hz of sim time.
3. Lock-step (sync, the default): this process takes part in the lock-step run like the nodes
   (ros.lockstep): it acknowledges once its recorder has subscribed to every required topic,
   and the simulator does not start its clock before that, nor move it before the recorder
   has taken every message of an instant. The run starts at sim time 0 (`t0`), the bag holds
   it from its first instant, and it is the same run whatever the machine's load.
   Wall time (sync false): the simulator starts at a crawl (real-time factor 0.01) until the
   recorder has found every publisher, then runs at the run's factor from `t0`; a busy
   machine changes the run (see `largest_twist_gap_s`).
4. The run ends at `t0 + duration` or when `stop_when` says so (asked at each driver tick on
   sim time, with the watched messages taken before that instant). Lock-step: the run ends
   with the instant of that tick, whole, on sim time: the bag keeps every message taken at or
   before it and nothing after, so the last instant is the same on every machine; this
   process waits until the clock has moved past it, then stops acknowledging (the simulator
   waits there) and stops every node (SIGINT first). Wall time: it drains the last messages
   into the bag and stops every node.
The bag's timestamps are this process's ROS time (/clock) at reception, as
`ros2 bag record --use-sim-time` writes them.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import yaml

from ..core.errors import OmniError

SIMULATOR_NODE = 'omni_sim'
CRAWL_RTF = 0.01                 # wall time: the simulator's factor while the graph connects
DRIVER_RATE = 20.0               # [Hz] of sim time, the follower's default control rate
CONNECT_TIMEOUT = 45.0           # [s] of wall time for discovery and subscription matching
CMD_TIMEOUT = 0.5                # [s] omni_odometry_node's default cmd_timeout

# Topics every run records (those that exist in it); experiments add their own.
BASE_TOPICS = ('/tf', '/tf_static', '/robot/ground_truth', '/robot/odometry', '/robot/cmd_vel',
               '/robot/encoders', '/posts', '/clock')


class ExperimentError(OmniError):
    """A run could not be carried out (a node died, the graph never connected, ...)."""


@dataclass
class RunSpec:
    out_dir: Path
    executables: Sequence[str]                 # the nodes of the run (launching names)
    record_topics: Sequence[str]               # recorded; each must appear, or the run fails
    duration: float                            # [s] of sim time after t0 (an upper bound)
    real_time_factor: float = 0.0              # 0: as fast as the nodes go (lock-step only)
    sync: bool = True                          # lock-step (see the module doc)
    pose_source: Optional[str] = None
    params: dict = field(default_factory=dict)   # node name -> {parameter: value}
    world: Optional[dict] = None               # a world file's content, written to world.yaml
    # (t_from_t0 [s], vx [m/s], vy [m/s], wz [rad/s]) rows; each holds until the next one.
    # A row (t, None) stops publishing: /robot/cmd_vel goes silent from t.
    twist_schedule: Sequence[tuple] = ()
    # Called at each driver tick with (sim seconds since t0, the watched messages by topic, the
    # last of each taken before that instant); True ends the run early.
    stop_when: Optional[Callable[[float, dict], bool]] = None
    watch_topics: dict = field(default_factory=dict)   # topic -> message class, for stop_when
    label: str = 'run'
    progress_every: float = 10.0               # [s] of sim time between progress lines
    robots: int = 1                            # 2: two robots in one world (launching)


@dataclass
class RunRecord:
    bag: Path
    t0: float                    # [s] sim time at the start of the run
    t_end: float                 # [s] sim time at its end
    wall_s: float
    spec: RunSpec
    counts: dict                 # topic -> messages recorded


def default_world() -> dict:
    from ..sim.world import default_world_path
    with open(default_world_path(), encoding='utf-8') as f:
        return yaml.safe_load(f)


def twist_at(schedule: Sequence[tuple], t: float) -> Optional[tuple]:
    """The (vx, vy, wz) of the last row that started at or before t; zero before the first;
    None where a (t, None) row made the topic silent."""
    current: Optional[tuple] = (0.0, 0.0, 0.0)
    for row in schedule:
        if t + 1e-9 >= row[0]:
            current = None if row[1] is None else tuple(float(v) for v in row[1:4])
    return current


class TwistGaps:
    """The largest sim-time gap between two Twists the driver sent while its schedule was
    not silent. Beyond the odometry node's cmd_timeout the node stopped the wheels in
    between: the machine did not keep the run's real-time factor, and the run is not the one
    asked for."""

    def __init__(self):
        self.largest = 0.0   # [s] of sim time
        self._last: Optional[float] = None

    def sent(self, t: float) -> None:
        if self._last is not None:
            self.largest = max(self.largest, t - self._last)
        self._last = t

    def silent(self) -> None:
        self._last = None


class LiveRun:
    def __init__(self, spec: RunSpec, log=None):
        self.spec = spec
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))

    def _write_inputs(self) -> Optional[str]:
        out = Path(self.spec.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        params = {node: {'ros__parameters': dict(values)}
                  for node, values in self.spec.params.items()}
        if self.spec.world is not None:
            world_path = out / 'world.yaml'
            world_path.write_text(yaml.safe_dump(self.spec.world, sort_keys=False))
            params.setdefault(SIMULATOR_NODE, {'ros__parameters': {}})
            params[SIMULATOR_NODE]['ros__parameters']['world'] = str(world_path.resolve())
        if not params:
            return None
        path = out / 'params.yaml'
        path.write_text('# Parameters of this run, applied after each node\'s config/*.yaml.\n'
                        + yaml.safe_dump(params, sort_keys=True))
        return str(path)

    def execute(self) -> RunRecord:
        import rclpy
        import rclpy.logging
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile

        from geometry_msgs.msg import Twist

        from ..ros.node_main import StopSignals, make_executor
        from ..offline.bags import McapBagWriter
        from ..offline.recorder import Recorder
        from ..launching import NodeSet, system_specs

        spec = self.spec
        if not (math.isfinite(spec.real_time_factor) and spec.real_time_factor >= 0) or \
                (spec.real_time_factor == 0 and not spec.sync):
            raise ExperimentError(f'{spec.label}: real-time factor {spec.real_time_factor!r}: '
                                  'positive, or 0 (as fast as possible) in lock-step')
        params_file = self._write_inputs()
        bag_path = Path(spec.out_dir) / 'bag'
        if bag_path.exists():
            import shutil
            shutil.rmtree(bag_path)
        node_name = f'omni_experiment_{os.getpid()}'
        specs = system_specs(use_sim=True, pose_source=spec.pose_source,
                             real_time_factor=spec.real_time_factor if spec.sync else CRAWL_RTF,
                             params_file=params_file, executables=spec.executables,
                             sync=spec.sync, sync_extra=[node_name], robots=spec.robots)
        stop_requested = StopSignals().__enter__()
        context = rclpy.Context()
        rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        node = writer = None
        node_log = open(Path(spec.out_dir) / 'nodes.log', 'w', encoding='utf-8')
        nodes = NodeSet(specs, stdout=node_log, stderr=node_log)
        wall_start = time.monotonic()
        try:
            from ..ros.lockstep import LockstepNode   # a node a LockstepParticipant can count
            node = LockstepNode(node_name, context=context,
                                parameter_overrides=[Parameter('use_sim_time', value=True)])
            # The recorder's "recording TOPIC" lines are noise here; warnings still show.
            node.get_logger().set_level(rclpy.logging.LoggingSeverity.WARN)
            executor = make_executor(context=context)
            executor.add_node(node)
            writer = McapBagWriter(bag_path)
            recorder = Recorder(node, writer, list(spec.record_topics), use_sim_time=True)
            # Its graph polling runs on wall time here: a sim-time timer would not move
            # until the graph is connected.
            recorder.timer.cancel()
            next_poll = [0.0]
            # topic -> (clock [ns] it was taken at, the message, the last one taken at an
            # earlier instant): stop_when at instant t sees what was taken before t, so its
            # answer does not depend on whether a message of t arrived before the tick of t.
            watched: dict = {}

            def watch(msg, topic: str) -> None:
                at = node.get_clock().now().nanoseconds
                before, last, earlier = watched.get(topic, (-1, None, None))
                watched[topic] = (at, msg, last if at > before else earlier)

            def seen_before(now_ns: int) -> dict:
                view = {topic: (msg if at < now_ns else earlier)
                        for topic, (at, msg, earlier) in watched.items()}
                return {topic: msg for topic, msg in view.items() if msg is not None}

            for topic, msg_class in spec.watch_topics.items():
                node.create_subscription(msg_class, topic, lambda m, t=topic: watch(m, t),
                                         QoSProfile(depth=10))
            cmd_pub = node.create_publisher(Twist, '/robot/cmd_vel', 10)
            participant = [None]
            if spec.sync:
                from ..ros.lockstep import LockstepParticipant
                # Made before anything is taken (each message must be counted), silent until
                # the recorder is connected: the simulator does not start before that.
                participant[0] = LockstepParticipant(node)
                participant[0].pause()
            nodes.start()

            def spin_until(done: Callable[[], bool], timeout: float, what: str) -> None:
                deadline = time.monotonic() + timeout
                while not done():
                    self._check(nodes, stop_requested)
                    wall = time.monotonic()
                    if wall > deadline:
                        raise ExperimentError(f'{spec.label}: {what()} after {timeout:.0f} s')
                    if wall >= next_poll[0] and not state['running']:
                        next_poll[0] = wall + Recorder.POLL_PERIOD
                        recorder.poll()
                        if participant[0] is not None:
                            participant[0].adopt()   # the new subscriptions, before they spin
                    if participant[0] is None:
                        executor.spin_once(timeout_sec=0.005)
                    else:
                        before = participant[0].activity
                        executor.spin_once(timeout_sec=0.05)
                        participant[0].settle(executor, idle=participant[0].activity == before)

            def connected() -> bool:
                subs = recorder.subscriptions
                return all(t in subs and subs[t].get_publisher_count() > 0
                           for t in spec.record_topics) and (
                    not spec.twist_schedule or cmd_pub.get_subscription_count() > 0)

            def missing() -> str:
                gone = [t for t in spec.record_topics if t not in recorder.subscriptions]
                return 'never published: ' + ', '.join(gone) if gone else 'not matched'

            state = {'done': False, 't0': 0.0, 'running': False}
            spin_until(connected, CONNECT_TIMEOUT, missing)
            state['running'] = True
            gaps = TwistGaps()

            def sim_now() -> float:
                return node.get_clock().now().nanoseconds * 1e-9

            def tick() -> None:
                """The driver, on sim time: Twists, progress lines, the end of the run."""
                if state['done']:
                    return
                now_ns = node.get_clock().now().nanoseconds
                now = now_ns * 1e-9
                elapsed = now - state['t0']
                command = twist_at(spec.twist_schedule, elapsed) if spec.twist_schedule \
                    else None
                if command is not None:
                    msg = Twist()
                    msg.linear.x, msg.linear.y, msg.angular.z = command
                    cmd_pub.publish(msg)
                    gaps.sent(now)
                else:
                    gaps.silent()
                if now >= state['next_report']:
                    state['next_report'] += spec.progress_every
                    self.log(f'{spec.label}: {elapsed:5.0f} / {spec.duration:.0f} s')
                if elapsed >= spec.duration or (spec.stop_when and
                                                spec.stop_when(elapsed, seen_before(now_ns))):
                    state['done'], state['end_ns'] = True, now_ns
                    if participant[0] is not None:
                        # Lock-step: the run ends with this instant, whole. The bag keeps
                        # what was taken at or before it, and the run waits until the clock
                        # has moved past it: the simulator then had every message of it
                        # taken (the recorder's included). The last instant is the same on
                        # every machine, however loaded.
                        recorder.until_ns = now_ns

            if spec.sync:
                node.create_timer(1.0 / DRIVER_RATE, tick)
                participant[0].adopt()
                participant[0].resume()
                state['next_report'] = spec.progress_every
                rate = 'as fast as the nodes go' if spec.real_time_factor == 0 \
                    else f'at most {spec.real_time_factor:g}x real time'
                self.log(f'{spec.label}: running {spec.duration:.0f} s of sim time in '
                         f'lock-step, {rate}')
            else:
                state['t0'] = self._set_rate(node, executor, spin_until, spec.real_time_factor)
                state['next_report'] = state['t0'] + spec.progress_every
                node.create_timer(1.0 / DRIVER_RATE, tick)
                self.log(f'{spec.label}: running {spec.duration:.0f} s of sim time at '
                         f'{spec.real_time_factor:g}x real time')
            wall_t0 = time.monotonic()
            # A generous bound: a lock-step run at "max" is assumed no slower than real time.
            wall_budget = spec.duration / max(spec.real_time_factor, 1.0) * 4.0 + 60.0
            def over() -> bool:
                return state['done'] and (participant[0] is None or
                                          node.get_clock().now().nanoseconds > state['end_ns'])

            spin_until(over, wall_budget,
                       lambda: f'sim time reached {sim_now() - state["t0"]:.1f} of '
                               f'{spec.duration:.0f} s')
            if participant[0] is not None:
                participant[0].pause()   # the simulator waits here from now on
                t_end = state['end_ns'] * 1e-9
            else:
                t_end = sim_now()
            t0 = state['t0']
            rtf_seen = (t_end - t0) / max(time.monotonic() - wall_t0, 1e-9)
            cmd_timeout = spec.params.get('omni_odometry', {}).get('cmd_timeout', CMD_TIMEOUT)
            if gaps.largest > cmd_timeout:
                self.log(f'{spec.label}: warning: the driver fell behind, {gaps.largest:.2f} s '
                         f'of sim time between two Twists (the odometry node stops the wheels '
                         f'after {cmd_timeout:g} s): this machine did not keep up at '
                         f'{spec.real_time_factor:g}x, and the run is not the one asked for '
                         '(try a lower --rtf, or lock-step)')
            if spec.twist_schedule and twist_at(spec.twist_schedule, t_end - t0) is not None:
                cmd_pub.publish(Twist())
            if participant[0] is None:
                # Wall time: take what the middleware already holds. (Lock-step: the bag is
                # complete once the clock has passed its last instant; later messages are
                # not kept, so there is nothing to drain.)
                recorder.drain(executor)
        finally:
            try:
                if writer is not None:
                    writer.close()
            finally:
                nodes.stop()
                if node is not None:
                    node.destroy_node()
                rclpy.try_shutdown(context=context)
                node_log.close()
                stop_requested.__exit__(None, None, None)
        failures = [n for n in nodes.failures() if n]
        if failures:
            raise ExperimentError(f'{spec.label}: node(s) failed: {", ".join(failures)} '
                                  f'(see {Path(spec.out_dir) / "nodes.log"})')
        record = RunRecord(bag_path, t0, t_end, time.monotonic() - wall_start, spec,
                           dict(writer.counts))
        (Path(spec.out_dir) / 'run.json').write_text(json.dumps(
            {'t0_s': t0, 't_end_s': t_end, 'wall_s': record.wall_s,
             'real_time_factor': spec.real_time_factor, 'sync': spec.sync,
             'executables': list(spec.executables), 'robots': spec.robots,
             'pose_source': spec.pose_source, 'messages': record.counts,
             'real_time_factor_seen': rtf_seen, 'largest_twist_gap_s': gaps.largest},
            indent=2) + '\n')
        return record

    @staticmethod
    def _check(nodes, stop_requested) -> None:
        if stop_requested:
            raise KeyboardInterrupt
        gone = nodes.exited()
        if gone:
            raise ExperimentError(f'node(s) exited during the run: {", ".join(gone)}')

    def _set_rate(self, node, executor, spin_until, rtf: float) -> float:
        """Sets the simulator's real-time factor; returns the sim time it took effect."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        client = node.create_client(SetParameters, f'/{SIMULATOR_NODE}/set_parameters')
        spin_until(client.service_is_ready, CONNECT_TIMEOUT,
                   lambda: 'the simulator\'s parameter service is not available')
        request = SetParameters.Request()
        request.parameters = [Parameter('real_time_factor', value=float(rtf)).to_parameter_msg()]
        future = client.call_async(request)
        spin_until(future.done, CONNECT_TIMEOUT, lambda: 'the simulator did not answer')
        result = future.result().results[0]
        if not result.successful:
            raise ExperimentError(f'the simulator refused real_time_factor {rtf}: '
                                  f'{result.reason}')
        return node.get_clock().now().nanoseconds * 1e-9


# --- reading a run back ------------------------------------------------------------------------
@dataclass
class BagData:
    """A bag's messages, deserialized (rosbags objects), by topic: lists of (t [s], msg)."""
    topics: dict

    def get(self, topic: str) -> list:
        return self.topics.get(topic, [])

    def timeline(self):
        from .timeline import Timeline
        timeline = Timeline()
        for topic in ('/tf_static', '/tf', '/robot/ground_truth', '/robot/odometry_ekf'):
            for _, msg in self.get(topic):
                timeline.add(topic, msg)
        return timeline


GLOBAL_TOPICS = ('/tf', '/tf_static', '/clock')


def robot_view(data: BagData, namespace: str) -> BagData:
    """One robot's run out of a bag of several (robots in namespaces, frames prefixed
    NAMESPACE/): its topics under /NAMESPACE as the root's names, the transforms of its
    frames with the prefix removed (map stays), /clock as it is; what the single-robot
    analyses read."""
    import dataclasses
    ns = namespace.strip('/')
    under, prefix = f'/{ns}/', f'{ns}/'

    def own(frame: str) -> str | None:
        frame = frame.lstrip('/')
        if frame.startswith(prefix):
            return frame[len(prefix):]
        return frame if frame == 'map' else None

    topics: dict = {}
    for topic, messages in data.topics.items():
        if topic in ('/tf', '/tf_static'):
            kept = []
            for t, msg in messages:
                transforms = []
                for tr in msg.transforms:
                    parent, child = own(tr.header.frame_id), own(tr.child_frame_id)
                    if parent is not None and child is not None and child != 'map':
                        transforms.append(dataclasses.replace(
                            tr, header=dataclasses.replace(tr.header, frame_id=parent),
                            child_frame_id=child))
                if transforms:
                    kept.append((t, dataclasses.replace(msg, transforms=transforms)))
            topics[topic] = kept
        elif topic in GLOBAL_TOPICS:
            topics[topic] = messages
        elif topic.startswith(under):
            topics['/' + topic[len(under):]] = messages
    return BagData(topics)


def robot_topics(topics: Sequence[str], namespace: str) -> tuple:
    """Root-namespace topic names as a robot in `namespace` publishes them (the graph-wide
    /tf, /tf_static and /clock stay)."""
    ns = namespace.strip('/')
    return tuple(t if t in GLOBAL_TOPICS else f'/{ns}{t}' for t in topics)


def read_bag(path, topics: Optional[Sequence[str]] = None) -> BagData:
    from ..offline.bags import bag_messages, deserialize, typestore
    store = typestore()
    by_topic: dict = {}
    for m in bag_messages(path, topics):
        by_topic.setdefault(m.topic, []).append((m.timestamp * 1e-9,
                                                 deserialize(store, m.raw, m.msgtype)))
    return BagData(by_topic)


def posts_of(data: BagData):
    """(N, 2) post positions from the recorded /posts (PoseArray), or None."""
    import numpy as np
    msgs = data.get('/posts')
    if not msgs:
        return None
    return np.array([[p.position.x, p.position.y] for p in msgs[-1][1].poses]).reshape(-1, 2)


def stamp_of(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def finite_or_none(value):
    return float(value) if value is not None and math.isfinite(value) else None


def twists_of(data: BagData, topic: str):
    """(t [s] header stamps, (N, 3) body twists vx, vy, wz) of a nav_msgs/Odometry topic."""
    import numpy as np
    msgs = data.get(topic)
    t = np.array([stamp_of(m) for _, m in msgs], dtype=float)
    v = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.angular.z]
                  for _, m in msgs], dtype=float).reshape(-1, 3)
    return t, v
