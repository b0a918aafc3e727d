"""./omni bag record|play as processes over DDS: nothing received is lost, bags replay on time."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from robmovil_msgs.msg import MultiEncoderTicks
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import StoragePlugin, Writer
from std_msgs.msg import Float64, String
from tf2_msgs.msg import TFMessage

from modelo_omnidireccional.offline import bags
from modelo_omnidireccional.ros import qos
from modelo_omnidireccional.ros.conversions import transform_stamped

pytestmark = [pytest.mark.system, pytest.mark.ros]

N = 50  # messages per topic


class Ros:
    """A private context, one node, bounded spins (never a sleep as synchronisation)."""

    def __init__(self, domain_id: int):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('bag_test', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, condition, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def ros(ros_domain_id):
    harness = Ros(ros_domain_id)
    yield harness
    harness.close()


@pytest.fixture
def omni_cli():
    """`./omni ARGS` (the CLI module in this interpreter); every process is gone at the end."""
    started: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, '-m', 'modelo_omnidireccional.cli', *args],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def static_transforms():
    return TFMessage(transforms=[transform_stamped('base_link', 'front_laser', (0.2736, 0, 0),
                                                   rclpy.time.Time().to_msg())])


def encoder_msg(i: int) -> MultiEncoderTicks:
    msg = MultiEncoderTicks()
    msg.header.stamp.sec, msg.header.frame_id = i, 'base_link'
    msg.ticks = [i, -i, 2 * i, -2 * i]
    return msg


# --- record -------------------------------------------------------------------------------------
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_record_keeps_every_message_received_before_the_stop(ros, omni_cli, tmp_path, sig):
    ns = f'/record_{sig.name.lower()}'
    topics = {'static': '/tf_static', 'chatter': f'{ns}/chatter', 'enc': f'{ns}/encoders',
              'be': f'{ns}/best_effort'}
    node = ros.node
    static_pub = node.create_publisher(TFMessage, topics['static'], qos.TF_STATIC)
    static_pub.publish(static_transforms())        # latched before the recorder exists

    out = tmp_path / 'bag'
    wall_start = time.time_ns()
    proc = omni_cli('bag', 'record', '-o', str(out), *topics.values())
    recorder_node = f'omni_bag_record_{proc.pid}'
    # Created after the recorder started: it must find them by polling the graph.
    chatter = node.create_publisher(String, topics['chatter'], qos.DEFAULT)
    enc = node.create_publisher(MultiEncoderTicks, topics['enc'], qos.DEFAULT)
    be = node.create_publisher(Float64, topics['be'], qos.SENSOR)

    def subscribed():
        return all(any(info.node_name == recorder_node
                       for info in node.get_subscriptions_info_by_topic(t))
                   for t in topics.values())
    assert ros.spin_until(subscribed, 20.0), proc.stderr.read() if proc.poll() else 'no match'

    for i in range(N):
        chatter.publish(String(data=f'hello {i}'))
        enc.publish(encoder_msg(i))
        be.publish(Float64(data=float(i)))
    for pub in (static_pub, chatter, enc):   # in the recorder's middleware: "received"
        assert pub.wait_for_all_acked(Duration(seconds=10.0))
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=20)
    wall_end = time.time_ns()
    assert proc.returncode == 0, stderr

    summary = [line for line in stdout.splitlines() if line.startswith('omni bag record:')]
    assert len(summary) == 1, stdout
    said = {t: int(n) for t, n in re.findall(r'(/[\w/]+): (\d+)', summary[0])}

    reader = bags.open_bag(out)
    try:
        assert (out / 'metadata.yaml').is_file() and list(out.glob('*.mcap'))
        conns = {c.topic: c for c in reader.connections}
        assert conns[topics['enc']].msgtype == 'robmovil_msgs/msg/MultiEncoderTicks'
        static_qos = conns['/tf_static'].ext.offered_qos_profiles
        assert static_qos and static_qos[0].durability == QosDurability.TRANSIENT_LOCAL
        assert conns[topics['be']].ext.offered_qos_profiles[0].reliability == \
            QosReliability.BEST_EFFORT
    finally:
        reader.close()

    store = bags.typestore()
    got: dict[str, list] = {t: [] for t in topics.values()}
    for m in bags.bag_messages(out):
        assert wall_start <= m.timestamp <= wall_end      # receive time, wall clock
        got[m.topic].append(bags.deserialize(store, m.raw, m.msgtype))
    counts = {t: len(v) for t, v in got.items()}
    assert counts == said
    assert counts['/tf_static'] == 1 and counts[topics['chatter']] == N \
        and counts[topics['enc']] == N
    assert 0 < counts[topics['be']] <= N
    assert [m.data for m in got[topics['chatter']]] == [f'hello {i}' for i in range(N)]
    assert [list(m.ticks) for m in got[topics['enc']]] == \
        [[i, -i, 2 * i, -2 * i] for i in range(N)]
    assert got['/tf_static'][0].transforms[0].child_frame_id == 'front_laser'


def test_record_refuses_an_existing_bag(omni_cli, tmp_path):
    proc = omni_cli('bag', 'record', '-o', str(tmp_path), '/chatter')
    _, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 1 and 'exists already' in stderr


# --- play ---------------------------------------------------------------------------------------
T0 = 1_700_000_000 * 10**9           # [ns] bag time of the first message
CHATTER_AT = [0.0, 0.10, 0.25, 0.40, 0.70]   # [s] after T0
ENCODERS_AT = [0.05, 0.30, 0.55]


def write_bag(path, storage: StoragePlugin, ns: str) -> None:
    store = bags.typestore()
    String_ = store.types['std_msgs/msg/String']
    Ticks = store.types['robmovil_msgs/msg/MultiEncoderTicks']
    Header = store.types['std_msgs/msg/Header']
    Time = store.types['builtin_interfaces/msg/Time']
    TF = store.types['tf2_msgs/msg/TFMessage']
    with Writer(path, version=8, storage_plugin=storage) as writer:
        static = writer.add_connection('/tf_static', 'tf2_msgs/msg/TFMessage', typestore=store)
        chatter = writer.add_connection(f'{ns}/chatter', 'std_msgs/msg/String', typestore=store)
        enc = writer.add_connection(f'{ns}/encoders', 'robmovil_msgs/msg/MultiEncoderTicks',
                                    typestore=store)
        writer.write(static, T0, bags.serialize(store, TF(transforms=[]), 'tf2_msgs/msg/TFMessage'))
        events = [(t, chatter, bags.serialize(store, String_(data=f'msg {i}'),
                                              'std_msgs/msg/String'))
                  for i, t in enumerate(CHATTER_AT)]
        events += [(t, enc, bags.serialize(
            store, Ticks(header=Header(stamp=Time(sec=i, nanosec=0), frame_id='base_link'),
                         ticks=np.array([i] * 4, dtype=np.int32)),
            'robmovil_msgs/msg/MultiEncoderTicks')) for i, t in enumerate(ENCODERS_AT)]
        for t, conn, raw in sorted(events, key=lambda e: e[0]):
            writer.write(conn, T0 + int(round(t * 1e9)), raw)


@pytest.mark.parametrize('storage,rate,as_file', [(StoragePlugin.SQLITE3, 1.0, False),
                                                  (StoragePlugin.MCAP, 2.0, True)],
                         ids=['sqlite3-dir-rate1', 'mcap-file-rate2'])
def test_play_keeps_timing_and_content(ros, omni_cli, tmp_path, storage, rate, as_file):
    ns = f'/play_{storage.name.lower()}'
    bag_dir = tmp_path / 'bag'
    write_bag(bag_dir, storage, ns)
    target = next(bag_dir.glob('*.mcap')) if as_file else bag_dir

    received = []   # (topic, receive stamp [ns], message)
    node = ros.node

    def keep(topic):
        return lambda msg, info: received.append((topic, info['received_timestamp'], msg))
    node.create_subscription(String, f'{ns}/chatter', keep('chatter'), qos.DEFAULT)
    node.create_subscription(MultiEncoderTicks, f'{ns}/encoders', keep('enc'), qos.DEFAULT)
    # Transient-local request: matches only a latched publisher.
    node.create_subscription(TFMessage, '/tf_static', keep('static'), qos.TF_STATIC)

    proc = omni_cli('bag', 'play', str(target), '--rate', str(rate),
                    '--wait-for-subscribers', '10', '--delay', '0.3')
    expected = 1 + len(CHATTER_AT) + len(ENCODERS_AT)
    assert ros.spin_until(lambda: len(received) >= expected, 20.0), \
        (received, proc.poll() is not None and proc.communicate())
    stdout, stderr = proc.communicate(timeout=10)
    assert proc.returncode == 0, stderr
    assert f'{expected} messages on 3 topics' in stdout

    chatter = [(stamp, msg) for topic, stamp, msg in received if topic == 'chatter']
    enc = [(stamp, msg) for topic, stamp, msg in received if topic == 'enc']
    assert [m.data for _, m in chatter] == [f'msg {i}' for i in range(len(CHATTER_AT))]
    assert [list(m.ticks) for _, m in enc] == [[i] * 4 for i in range(len(ENCODERS_AT))]
    assert [m.header.stamp.sec for _, m in enc] == list(range(len(ENCODERS_AT)))
    assert sum(topic == 'static' for topic, _, _ in received) == 1

    # Timing: each message's delay against the schedule (bag time / rate), taking the least
    # delayed message as the origin. The test VM's scheduler sometimes wakes a sleeping process
    # up to ~60 ms late (measured: 200 sleeps of 10 ms, p99 12 ms, max 62 ms), so one message of
    # the eight may miss the +-50 ms window; a player that ignored the schedule or the rate would
    # be off by 175-700 ms on most of them.
    delays = [stamp * 1e-9 - at / rate for (stamp, _), at in
              list(zip(chatter, CHATTER_AT)) + list(zip(enc, ENCODERS_AT))]
    delays = sorted(d - min(delays) for d in delays)
    assert delays[-2] < 0.05 and delays[-1] < 0.15, [round(d, 3) for d in delays]


def test_play_refuses_unknown_topics_and_missing_bags(omni_cli, tmp_path):
    write_bag(tmp_path / 'bag', StoragePlugin.MCAP, '/refuse')
    proc = omni_cli('bag', 'play', str(tmp_path / 'bag'), '--topics', '/nope')
    _, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 1 and '/nope' in stderr and len(stderr.splitlines()) == 1
    proc = omni_cli('bag', 'play', str(tmp_path / 'missing'))
    _, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 1 and 'no such bag' in stderr
