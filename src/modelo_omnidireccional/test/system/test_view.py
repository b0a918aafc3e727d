"""./omni view over a running graph: a real WebSocket client (websockets, subprotocol
foxglove.sdk.v1) reads serverInfo and the advertised channels, subscribes to the scan and the
EKF pose, and gets the CDR bytes the nodes published, which decode to the messages a plain DDS
subscriber received. The viewer takes no part in lock-step and stops cleanly on SIGINT."""
from __future__ import annotations

import asyncio
import io
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import LaserScan

from modelo_omnidireccional import launching
from modelo_omnidireccional.nodelogic.lockstep import ACK_TOPIC
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.viewer import rerun_view
from modelo_omnidireccional.viewer.client import collect
from modelo_omnidireccional.viewer.relay import NODE_NAME

pytestmark = [pytest.mark.system, pytest.mark.ros]

SCAN, EKF = '/robot/front_laser/scan', '/robot/odometry_ekf'
CLASSES = {SCAN: LaserScan, EKF: Odometry}
# What the system publishes and a Foxglove layout draws.
SYSTEM_TOPICS = {'/tf', '/tf_static', SCAN, '/robot/ground_truth', '/robot/odometry', EKF,
                 '/posts', '/landmarks/markers', '/trajectory_waypoints', '/trajectory/goal',
                 '/ekf/diagnostics'}
STARTUP = 60.0   # [s] bounded waits: discovery and start-up on a loaded machine
SHUTDOWN = 30.0  # [s] bounded wait for the exit after SIGINT, on a loaded machine
WANT = 5         # messages of each subscribed topic


class Viewer:
    """`./omni view --port 0` as its own process; its stderr is read on a thread."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'modelo_omnidireccional.cli', 'view', '--port', '0', *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.put(line)

    def wait_for(self, pattern: str, timeout: float):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            self.seen.append(line)
            match = re.search(pattern, line)
            if match:
                return match
        return None

    def finish(self, timeout: float) -> str:
        """Waits for the exit (bounded); everything it wrote to stderr."""
        self.proc.wait(timeout)
        self.reader.join(5)
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return ''.join(self.seen)

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _stamp(payload: bytes, topic: str) -> tuple:
    stamp = deserialize_message(payload, CLASSES[topic]).header.stamp
    return stamp.sec, stamp.nanosec


class Probe:
    """A plain DDS subscriber (raw) to the scan and the EKF pose, spinning on a thread."""

    def __init__(self, domain_id: int):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('view_test_probe', context=self.context)
        self.received: dict[str, dict[tuple, list]] = {SCAN: {}, EKF: {}}
        self.lock = threading.Lock()
        self.client_stamps: dict[str, list] = {SCAN: [], EKF: []}
        for topic, profile in ((SCAN, qos.SENSOR), (EKF, qos.DEFAULT)):
            self.node.create_subscription(CLASSES[topic], topic, self._keep(topic), profile,
                                          raw=True)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _keep(self, topic):
        def keep(raw):
            stamp = deserialize_message(raw, CLASSES[topic]).header.stamp
            with self.lock:   # the EKF may publish twice at one stamp (predict, update)
                self.received[topic].setdefault((stamp.sec, stamp.nanosec), []).append(raw)
        return keep

    def heard(self, session) -> int:
        """The fewest, over the scan and the EKF pose, of the messages the client got whose
        stamp the probe has received too (once the probe has matched the publishers)."""
        counts = []
        for topic in (SCAN, EKF):
            got = self.client_stamps[topic]
            got += [_stamp(payload, topic)
                    for _, payload, _ in session.messages.get(topic, [])[len(got):]]
            with self.lock:
                counts.append(sum(1 for stamp in got if stamp in self.received[topic]))
        return min(counts)

    def _spin(self):
        while not self.stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def ack_publishers(self) -> set[str]:
        return {p.node_name for p in self.node.get_publishers_info_by_topic(ACK_TOPIC)}

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def viewer():
    started = []

    def start(*args):
        v = Viewer(*args)
        started.append(v)
        return v
    yield start
    for v in started:
        v.close()


def test_a_websocket_client_gets_what_the_graph_published(viewer, ros_domain_id):
    view = viewer()
    match = view.wait_for(r'listening on (ws://\S+)', STARTUP)
    assert match, ''.join(view.seen)
    url = match.group(1)
    probe = Probe(ros_domain_id)
    output = io.StringIO()
    nodes = launching.NodeSet(launching.system_specs(pose_source='ekf', real_time_factor=1.0),
                              stdout=output, stderr=output)
    try:
        with nodes:
            session = asyncio.run(collect(
                url, None, timeout=2 * STARTUP,
                done=lambda s: SYSTEM_TOPICS <= set(s.channels) and probe.heard(s) >= WANT))
            acknowledging = probe.ack_publishers()
            # Every message the client got has reached the probe too (bounded wait).
            last = {t: deserialize_message(session.messages[t][-1][1], CLASSES[t]).header.stamp
                    for t in (SCAN, EKF) if session.messages.get(t)}
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not all(
                    (s.sec, s.nanosec) in probe.received[t] for t, s in last.items()):
                probe.stop.wait(0.05)
    finally:
        probe.close()

    assert session.info['op'] == 'serverInfo' and session.info['name'] == 'omni view'
    assert 'cdr' in session.info['supportedEncodings'] and 'time' in session.info['capabilities']
    assert SYSTEM_TOPICS <= set(session.channels), (sorted(session.channels),
                                                    output.getvalue()[-2000:])
    assert not [t for t in session.channels if t.startswith('/lockstep/')]
    for topic, type_name in ((SCAN, 'sensor_msgs/msg/LaserScan'), (EKF, 'nav_msgs/msg/Odometry')):
        channel = session.channels[topic]
        assert channel['encoding'] == 'cdr' and channel['schemaEncoding'] == 'ros2msg'
        assert channel['schemaName'] == type_name
        assert '\nMSG: std_msgs/Header\n' in channel['schema']
        matched = 0
        for _log_time, payload, _ in session.messages[topic]:
            message = deserialize_message(payload, CLASSES[topic])
            published = probe.received[topic].get((message.header.stamp.sec,
                                                   message.header.stamp.nanosec))
            if published:
                assert payload in published                  # the bytes, never re-encoded
                assert message in [deserialize_message(raw, CLASSES[topic])
                                   for raw in published]
                matched += 1
        assert matched >= WANT, (topic, matched, len(session.messages[topic]))
    # Sim time is broadcast, and the viewer is no lock-step participant.
    assert session.times and session.times[-1] > 0
    assert acknowledging and f'{NODE_NAME}' not in acknowledging
    assert nodes.ok, nodes.failures()

    view.proc.send_signal(signal.SIGINT)
    assert view.proc.wait(SHUTDOWN) == 0


def test_a_port_in_use_is_one_line_and_status_1(viewer):
    first = viewer()
    match = first.wait_for(r'listening on ws://[\d.]+:(\d+)', STARTUP)
    assert match, ''.join(first.seen)
    second = viewer('--port', match.group(1))
    stderr = second.finish(STARTUP)
    assert second.proc.returncode == 1
    assert f'port {match.group(1)} is already in use' in stderr
    assert len(stderr.strip().splitlines()) == 1, stderr


def test_the_rerun_viewer_without_its_extra_says_how_to_get_it(viewer):
    if rerun_view.available():
        pytest.skip('rerun-sdk is installed here (make setup-viewer): the hint is not shown')
    view = viewer('--rerun')
    stderr = view.finish(STARTUP)
    assert view.proc.returncode == 1
    assert 'make setup-viewer' in stderr and len(stderr.strip().splitlines()) == 1


def test_up_with_view_serves_the_system_and_stops_with_it():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, '-m', 'modelo_omnidireccional.cli', 'up',
                             '--view', '--view-port', str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        session = None
        deadline = time.monotonic() + STARTUP
        while session is None and time.monotonic() < deadline:
            try:
                session = asyncio.run(collect(f'ws://127.0.0.1:{port}', {EKF}, timeout=STARTUP,
                                              done=lambda s: s.count(EKF) >= WANT))
            except OSError:         # the viewer is not listening yet
                time.sleep(0.2)
        assert session is not None and session.count(EKF) >= WANT, ''.join(output[-30:])
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0, ''.join(output[-30:])
        reader.join(5)
        assert any('[omni_view] omni view: stopped' in line for line in output)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
