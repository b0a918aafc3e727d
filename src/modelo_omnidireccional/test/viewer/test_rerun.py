"""./omni view --rerun BAG: rerun's web viewer served on 127.0.0.1 only, with a bag's scene
(no DDS). Runs where the optional extra is installed (make setup-viewer)."""
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import urllib.request

import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from modelo_omnidireccional.offline import bags
from modelo_omnidireccional.viewer import rerun_view

pytestmark = pytest.mark.skipif(
    not rerun_view.available(),
    reason='rerun-sdk, the optional extra of ./omni view --rerun, is not installed here '
           '(make setup-viewer installs it)')
T0 = 1_000 * 10**9


def write_bag(path):
    store = bags.typestore()
    PoseArray = store.types['geometry_msgs/msg/PoseArray']
    Pose = store.types['geometry_msgs/msg/Pose']
    Point = store.types['geometry_msgs/msg/Point']
    Quaternion = store.types['geometry_msgs/msg/Quaternion']
    Header = store.types['std_msgs/msg/Header']
    Time = store.types['builtin_interfaces/msg/Time']
    posts = PoseArray(header=Header(stamp=Time(sec=0, nanosec=0), frame_id='map'),
                      poses=[Pose(position=Point(x=float(x), y=float(y), z=0.0),
                                  orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
                             for x, y in ((1, 1), (-1, 1), (1, -1))])
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection('/posts', 'geometry_msgs/msg/PoseArray',
                                           typestore=store)
        writer.write(connection, T0, bags.serialize(store, posts, 'geometry_msgs/msg/PoseArray'))


def free_port_pair() -> int:
    for _ in range(50):
        with socket.socket() as a:
            a.bind(('127.0.0.1', 0))
            port = a.getsockname()[1]
            with socket.socket() as b:
                try:
                    b.bind(('127.0.0.1', port + 1))
                except OSError:
                    continue
        return port
    pytest.fail('no two consecutive free ports')


def listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp writes them) listening on `port`."""
    found = set()
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.rsplit(':', 1)
            if state == '0A' and int(hex_port, 16) == port:
                found.add(address)
    return found


def test_the_web_viewer_is_served_on_localhost_only_and_stops_on_sigint(tmp_path):
    write_bag(tmp_path / 'bag')
    port = free_port_pair()
    proc = subprocess.Popen([sys.executable, '-m', 'modelo_omnidireccional.cli', 'view',
                             '--rerun', str(tmp_path / 'bag'), '--port', str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True).start()
    seen = []
    try:
        url = None
        while url is None:
            line = lines.get(timeout=60)
            seen.append(line)
            match = re.search(r'open (http://\S+)', line)
            url = match.group(1) if match else None
        with urllib.request.urlopen(url, timeout=30) as response:
            assert response.status == 200
            assert b'<html' in response.read().lower()
        for p in (port, port + 1):     # the page and the gRPC stream
            assert listening_addresses(p) == {'0100007F'}, (p, listening_addresses(p))
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0, ''.join(seen)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
