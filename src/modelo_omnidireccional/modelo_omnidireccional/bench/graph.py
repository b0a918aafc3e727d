"""The DDS graph of the five nodes, in lock-step and on wall time: achieved real-time
factor, messages per sim second, scan-to-EKF latency, memory."""
from __future__ import annotations

import os
import time
from typing import Optional

import numpy as np

from .common import Checks, Settings


WALL_RTF = 4.0                # the wall-time graph's factor, for comparison


class _Sink:
    """Keeps the node set's output (prefixed lines) instead of mixing it into ours."""

    def __init__(self, keep: int = 200):
        self.lines: list[str] = []
        self.keep = keep

    def write(self, text: str) -> None:
        self.lines.extend(text.splitlines())
        del self.lines[:-self.keep]

    def flush(self) -> None:
        pass


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def answer_times(scans, outputs, not_before=None) -> list:
    """For each (stamp_ns, received) in scans: the reception time of the first output
    (stamp_ns, received), in reception order, received after it (and after not_before[i]
    when given) with a stamp >= its stamp; None when no output answered it."""
    answers = []
    start = 0
    for i, (stamp, received) in enumerate(scans):
        since = received if not_before is None else max(received, not_before[i])
        while start < len(outputs) and outputs[start][1] < received:
            start += 1   # scans are in reception order, so this only moves forward
        answer = None
        for out_stamp, out_received in outputs[start:]:
            if out_received >= since and out_stamp >= stamp:
                answer = out_received
                break
        answers.append(answer)
    return answers


def first_output_after(scans, outputs, not_before=None) -> list[float]:
    """Latencies [s] of the answered scans (answer_times minus the scan's reception)."""
    return [answer - received for (_, received), answer
            in zip(scans, answer_times(scans, outputs, not_before)) if answer is not None]


def _percentile_ms(values, q: float) -> Optional[float]:
    return float(np.percentile(np.asarray(values) * 1e3, q)) if values else None


def read_rss_mb(pid: int) -> tuple[Optional[float], Optional[float]]:
    """(VmRSS, VmHWM) of a process in MiB from /proc/PID/status; None where unreadable."""
    values = {}
    try:
        with open(f'/proc/{pid}/status') as status:
            for line in status:
                key, _, rest = line.partition(':')
                if key in ('VmRSS', 'VmHWM'):
                    values[key] = int(rest.split()[0]) / 1024.0   # kB -> MiB
    except (OSError, ValueError, IndexError):
        pass
    return values.get('VmRSS'), values.get('VmHWM')


def bench_graph(settings: Settings, checks: Checks, startup_timeout: float = 90.0,
                sync: bool = True, real_time_factor: float = 0.0) -> dict:
    """The five processes of `./omni up --rtf max --pose-source ekf` (lock-step; or, with
    sync=False, on wall time at real_time_factor) and a probe node in this process (its own
    rclpy context, ROS_DOMAIN_ID from the environment, use_sim_time). The probe does not take
    part in lock-step: the graph does not wait for it.

    real_time_factor_seen: sim seconds / wall seconds over the collection, from the scans'
    stamps and receptions. messages_per_sim_s: every message the probe received on every
    topic of the graph (it subscribes to each, raw, as `ros2 topic hz` would), per second of
    sim time; by topic in messages_by_topic.
    graph_latency_ms_*: for every /robot/front_laser/scan the probe receives, the wall time
    (perf_counter, in the probe's callback) from that reception to the reception of the first
    /robot/odometry_ekf received after it whose header stamp >= the scan's header stamp. It
    includes the probe's own reception of both messages and sim-time ordering only: the
    first such output can come from the odometry at the scan's stamp rather than from the
    scan's landmarks. graph_latency_landmarks_ms_*: the same, counted only from the EKF
    output received after the probe received the scan's /landmarks (scans with detections
    only), i.e. an output the EKF sent after it could have used them, still from the scan's
    reception; detector_latency_ms_p50: scan to its /landmarks. rss_mb: VmRSS of each node
    process at the end of collection."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from robmovil_msgs.msg import LandmarkArray
    from sensor_msgs.msg import LaserScan

    from ..launching import NodeSet, system_specs
    from ..nodelogic.lockstep import ACK_TOPIC
    from ..ros import qos
    from ..ros.node_main import make_executor

    domain = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    sink = _Sink()
    scans, outputs, landmarks = [], [], []
    counts: dict = {}
    clock = time.perf_counter
    nodes = NodeSet(system_specs(real_time_factor=real_time_factor, pose_source='ekf',
                                 sync=sync), stdout=sink, stderr=sink)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node('bench_probe', context=context,
                                 parameter_overrides=[Parameter('use_sim_time', value=True)])
        executor = make_executor(context=context)
        executor.add_node(node)
        collecting = [False]

        def on_scan(msg):
            if collecting[0]:
                scans.append((_stamp_ns(msg.header.stamp), clock()))

        def on_ekf(msg):
            outputs.append((_stamp_ns(msg.header.stamp), clock()))

        def on_landmarks(msg):
            if collecting[0]:
                landmarks.append((_stamp_ns(msg.header.stamp), clock(), len(msg.landmarks)))

        def count(topic):
            def on_raw(_raw):
                if collecting[0]:
                    counts[topic] = counts.get(topic, 0) + 1
            return on_raw

        # The same QoS as the nodes that consume these topics.
        node.create_subscription(LaserScan, '/robot/front_laser/scan', on_scan, qos.SENSOR)
        node.create_subscription(Odometry, '/robot/odometry_ekf', on_ekf, qos.DEFAULT)
        node.create_subscription(LandmarkArray, '/landmarks', on_landmarks, qos.DEFAULT)
        counted: set = set()

        def subscribe_all():
            """A raw, best-effort, deep subscription to each topic not counted yet."""
            from ..offline.recorder import message_class as _message_class
            for topic, types in node.get_topic_names_and_types():
                if topic in counted or topic in ('/rosout', '/parameter_events'):
                    continue
                if not sync and topic == ACK_TOPIC:
                    continue   # a listener would make the nodes acknowledge on wall time
                counted.add(topic)
                node.create_subscription(
                    _message_class(types[0]), topic, count(topic),
                    QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT),
                    raw=True)

        with nodes:
            deadline = time.monotonic() + startup_timeout
            while not outputs and time.monotonic() < deadline and not nodes.exited():
                executor.spin_once(timeout_sec=0.05)
                subscribe_all()
            if not outputs:
                tail = ' | '.join(sink.lines[-5:])
                checks.add('graph_started', False,
                           f'no /robot/odometry_ekf within {startup_timeout:g} s '
                           f'(exited: {nodes.exited()}); last output: {tail}')
                return {}
            checks.add('graph_started', True, f'domain {domain}')
            # Start-up (discovery, first TF, imports finishing) is not the steady state.
            settle = clock()
            while clock() - settle < settings.graph_settle_seconds and not nodes.exited():
                executor.spin_once(timeout_sec=0.05)
                subscribe_all()
            outputs.clear()
            collecting[0] = True
            start = clock()
            while clock() - start < settings.graph_seconds and not nodes.exited():
                executor.spin_once(timeout_sec=0.05)
            collecting[0] = False
            # Let the outputs answering the last scans arrive (bounded).
            last_stamp = scans[-1][0] if scans else 0
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and not (outputs and outputs[-1][0] >= last_stamp):
                executor.spin_once(timeout_sec=0.05)
            wall = clock() - start
            memory = {name: read_rss_mb(pid) for name, pid in nodes.pids.items()}
            crashed = nodes.exited()
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    mode = 'lock-step' if sync else 'wall time'
    checks.add(f'graph_nodes_ran_and_stopped_cleanly ({mode})', not crashed and nodes.ok,
               '; '.join(nodes.failures()) or 'every node stopped on SIGINT')

    latencies = first_output_after(scans, outputs)
    used = {stamp: received for stamp, received, count in landmarks if count}
    with_landmarks = [(stamp, received) for stamp, received in scans if stamp in used]
    after_landmarks = first_output_after(with_landmarks, outputs,
                                         not_before=[used[stamp] for stamp, _ in with_landmarks])
    scan_of = dict(scans)
    detector = [received - scan_of[stamp] for stamp, received in used.items() if stamp in scan_of]
    checks.add(f'graph_latency_measured ({mode})', len(latencies) >= 0.9 * len(scans) > 0,
               f'{len(latencies)} of {len(scans)} scans answered by an EKF output')
    sim_span = (scans[-1][0] - scans[0][0]) * 1e-9 if len(scans) > 1 else 0.0
    wall_span = scans[-1][1] - scans[0][1] if len(scans) > 1 else 0.0
    # The probe counted from the first scan it collected to the end: the same span, give or
    # take a scan period.
    per_sim_s = {t: n / sim_span for t, n in sorted(counts.items())} if sim_span else {}
    return {
        'sync': sync, 'real_time_factor_asked': real_time_factor or 'max',
        'real_time_factor_seen': sim_span / wall_span if wall_span > 0 else None,
        'messages_per_sim_s': sum(per_sim_s.values()) if per_sim_s else None,
        'messages_by_topic': per_sim_s,
        'latency_ms_p50': _percentile_ms(latencies, 50),
        'latency_ms_p99': _percentile_ms(latencies, 99),
        'latency_ms_max': _percentile_ms(latencies, 100),
        'latency_landmarks_ms_p50': _percentile_ms(after_landmarks, 50),
        'latency_landmarks_ms_p99': _percentile_ms(after_landmarks, 99),
        'detector_latency_ms_p50': _percentile_ms(detector, 50),
        'seconds': wall, 'scans': len(scans), 'answered': len(latencies),
        'rss_mb': {name: rss for name, (rss, _) in memory.items()},
        'rss_peak_mb': {name: hwm for name, (_, hwm) in memory.items()},
        'domain_id': domain}


def graph_figures(lockstep: dict, wall: dict) -> dict:
    """The table's graph keys from the lock-step run and the wall-time one (side by side)."""
    return {'graph_rtf_lockstep': lockstep.get('real_time_factor_seen'),
            'graph_messages_per_sim_s': lockstep.get('messages_per_sim_s'),
            'graph_messages_per_sim_s_wall': wall.get('messages_per_sim_s'),
            'graph_latency_ms_p50': lockstep.get('latency_ms_p50'),
            'graph_latency_ms_p99': lockstep.get('latency_ms_p99'),
            'rss_mb': lockstep.get('rss_mb'),
            'graph': lockstep, 'graph_wall': wall}
