"""The live viewer's cost to the graph and its latency (`./omni bench`, key 'viewer').

  rtf_without / rtf_with   the DDS graph in lock-step as fast as it goes (bench_graph's
                           real_time_factor_seen), alone and with `./omni view` running and a
                           client subscribed to every channel it advertises (as a Foxglove app
                           showing everything would be); four runs in the order alone, with,
                           with, alone, so that a drift of the machine's load cancels, and the
                           mean of each pair (the runs in rtf_runs_without / rtf_runs_with).
  latency_ms_p50 / _p99    publication -> client: a probe publishes a 683-beam LaserScan at
                           20 Hz (best effort, as the simulator's scan) stamped with the wall
                           time of publish(); the client's wall receive time minus that stamp,
                           same host, same clock. It includes the relay's DDS reception, the
                           WebSocket hop and the client's own reception.
  client_messages_per_s    what the client received from every channel, per wall second.
  viewer_cpu_percent       the viewer process's CPU time over the runs with it, % of one core;
                           client_cpu_percent the same for the probe (client and publisher).

The probe (publisher and client) is a process of its own, so it shares no interpreter with the
bench's graph probe.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Callable

LATENCY_TOPIC = '/viewer_bench/latency'
LATENCY_RATE = 20.0          # [Hz]
STARTUP_TIMEOUT = 60.0       # [s]


def _percentile_ms(values_ns, q: float):
    import numpy as np
    return float(np.percentile(np.asarray(values_ns) / 1e6, q)) if len(values_ns) else None


def _mean(values):
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def _cpu_seconds(pid: int) -> float | None:
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        return None


def _wait_for_url(proc: subprocess.Popen, timeout: float) -> str | None:
    import re
    import selectors
    selector = selectors.DefaultSelector()
    selector.register(proc.stderr, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if selector.select(timeout=0.2):
            match = re.search(r'listening on (ws://\S+)', proc.stderr.readline())
            if match:
                # keep draining: a full pipe would block the viewer's next write
                threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
                return match.group(1)
    return None


def bench_viewer(settings, checks, graph_run: Callable) -> dict:
    """graph_run(settings, checks) -> bench_graph's dict (lock-step, as fast as it goes)."""
    without = [graph_run(settings, checks)]
    viewer = subprocess.Popen([sys.executable, '-m', 'modelo_omnidireccional.cli', 'view',
                               '--port', '0'], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    probe = None
    try:
        url = _wait_for_url(viewer, STARTUP_TIMEOUT)
        if not checks.add('viewer_started', url is not None, url or 'no listening line'):
            return {'rtf_without': without[0].get('real_time_factor_seen')}
        probe = subprocess.Popen([sys.executable, '-m', __name__, url],
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        cpu0, wall0 = _cpu_seconds(viewer.pid), time.monotonic()
        with_viewer = [graph_run(settings, checks), graph_run(settings, checks)]
        cpu1, wall1 = _cpu_seconds(viewer.pid), time.monotonic()
        probe.send_signal(signal.SIGINT)
        out, _ = probe.communicate(timeout=30)
        seen = json.loads(out or '{}')
    finally:
        for proc in (probe, viewer):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    without.append(graph_run(settings, checks))
    latencies = seen.get('latencies_ns', [])
    checks.add('viewer_latency_measured', len(latencies) > 0,
               f'{len(latencies)} probe messages through the viewer')
    checks.add('viewer_stopped_cleanly', viewer.returncode == 0,
               f'exit status {viewer.returncode}')
    runs0 = [run.get('real_time_factor_seen') for run in without]
    runs1 = [run.get('real_time_factor_seen') for run in with_viewer]
    rtf0, rtf1 = _mean(runs0), _mean(runs1)
    return {
        'rtf_without': rtf0, 'rtf_with': rtf1,
        'rtf_ratio': rtf1 / rtf0 if rtf0 and rtf1 else None,
        'rtf_runs_without': runs0, 'rtf_runs_with': runs1,
        'graph_latency_ms_p50_without': _mean([r.get('latency_ms_p50') for r in without]),
        'graph_latency_ms_p50_with': _mean([r.get('latency_ms_p50') for r in with_viewer]),
        'latency_ms_p50': _percentile_ms(latencies, 50),
        'latency_ms_p99': _percentile_ms(latencies, 99),
        'latency_samples': len(latencies),
        'client_messages_per_s': seen.get('messages_per_s'),
        'client_channels': seen.get('channels'),
        'client_cpu_percent': seen.get('cpu_percent'),
        'viewer_cpu_percent': (100 * (cpu1 - cpu0) / (wall1 - wall0)
                               if cpu0 is not None and cpu1 is not None else None)}


# --- the probe process ----------------------------------------------------------------------
def _probe(url: str) -> dict:
    """Publish the latency scans and read every channel of `url` until SIGINT."""
    import asyncio

    import rclpy
    from rclpy.context import Context
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import LaserScan

    from ..ros import qos
    from ..ros.node_main import StopSignals
    from ..viewer.client import collect

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('viewer_bench_probe', context=context)
    publisher = node.create_publisher(LaserScan, LATENCY_TOPIC, qos.SENSOR)
    stopped = threading.Event()

    def publish():
        scan = LaserScan()
        scan.header.frame_id = 'front_laser'
        scan.ranges = [1.0] * 683
        period = 1.0 / LATENCY_RATE
        next_at = time.monotonic()
        while not stopped.wait(max(0.0, next_at - time.monotonic())):
            next_at += period
            now = time.time_ns()
            scan.header.stamp.sec, scan.header.stamp.nanosec = divmod(now, 1_000_000_000)
            publisher.publish(scan)

    thread = threading.Thread(target=publish, daemon=True)
    start, cpu = time.monotonic(), time.process_time()
    with StopSignals() as stop:
        thread.start()
        session = asyncio.run(collect(url, None, done=lambda _s: bool(stop),
                                      timeout=3600.0))
    stopped.set()
    thread.join(2)
    seconds, cpu = time.monotonic() - start, time.process_time() - cpu
    node.destroy_node()
    rclpy.shutdown(context=context)
    latencies = []
    for _, payload, received in session.messages.get(LATENCY_TOPIC, []):
        stamp = deserialize_message(payload, LaserScan).header.stamp
        latencies.append(received - (stamp.sec * 1_000_000_000 + stamp.nanosec))
    # The first second is discovery and matching, not the steady state.
    latencies = latencies[int(LATENCY_RATE):]
    total = sum(len(m) for m in session.messages.values())
    return {'latencies_ns': latencies, 'messages_per_s': total / seconds,
            'cpu_percent': 100 * cpu / seconds,
            'channels': len(session.channels)}


if __name__ == '__main__':
    print(json.dumps(_probe(sys.argv[1])))
