"""A bag streamed to the viewer's WebSocket server reaches a real client (websockets,
foxglove.sdk.v1) as it is stored: the bag's schemas, its bytes, its timestamps (no DDS)."""
import asyncio
import threading

import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from modelo_omnidireccional.offline import bags
from modelo_omnidireccional.viewer import bagstream
from modelo_omnidireccional.viewer.client import collect
from modelo_omnidireccional.viewer.server import ViewerError, start

T0 = 1_700_000_000 * 10**9
CHATTER_AT = [0.0, 0.05, 0.10, 0.15, 0.20]   # [s] after T0


class Flag:
    def __init__(self):
        self.value = False

    def __bool__(self):
        return self.value


def write_bag(path, storage):
    store = bags.typestore()
    String_ = store.types['std_msgs/msg/String']
    TF = store.types['tf2_msgs/msg/TFMessage']
    with Writer(path, version=8, storage_plugin=storage) as writer:
        static = writer.add_connection('/tf_static', 'tf2_msgs/msg/TFMessage', typestore=store)
        chatter = writer.add_connection('/chatter', 'std_msgs/msg/String', typestore=store)
        writer.write(static, T0, bags.serialize(store, TF(transforms=[]),
                                                'tf2_msgs/msg/TFMessage'))
        for i, t in enumerate(CHATTER_AT):
            writer.write(chatter, T0 + int(t * 1e9),
                         bags.serialize(store, String_(data=f'msg {i}'), 'std_msgs/msg/String'))


def stored(path):
    reader = Reader(path)
    reader.open()
    try:
        definitions = {c.topic: c.msgdef.data for c in reader.connections}
        messages = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    finally:
        reader.close()
    return definitions, messages


@pytest.mark.parametrize('storage', [StoragePlugin.MCAP, StoragePlugin.SQLITE3],
                         ids=['mcap', 'sqlite3'])
def test_a_bag_reaches_the_client_as_stored(tmp_path, storage):
    path = tmp_path / 'bag'
    write_bag(path, storage)
    definitions, messages = stored(path)
    stop, ports, lines = Flag(), [], []
    ready = threading.Event()
    thread = threading.Thread(target=bagstream.run, args=(path, '127.0.0.1', 0, stop),
                              kwargs=dict(rate=4.0, say=lines.append,
                                          on_ready=lambda p: (ports.append(p), ready.set())))
    thread.start()
    try:
        assert ready.wait(20), lines
        session = asyncio.run(collect(
            f'ws://127.0.0.1:{ports[0]}', {'/chatter'}, timeout=20,
            done=lambda s: s.count('/chatter') >= len(CHATTER_AT)))
    finally:
        stop.value = True
        thread.join(10)
    assert not thread.is_alive()
    assert set(session.channels) == {'/chatter', '/tf_static'}
    assert {'time', 'playbackControl'} <= set(session.info['capabilities'])
    assert session.info['dataStartTime'] == {'sec': T0 // 10**9, 'nsec': 0}
    for topic, channel in session.channels.items():
        assert channel['encoding'] == 'cdr' and channel['schemaEncoding'] == 'ros2msg'
        assert channel['schema'] == definitions[topic]
    assert session.channels['/chatter']['schemaName'] == 'std_msgs/msg/String'
    sent = [(t, raw) for topic, t, raw in messages if topic == '/chatter']
    got = [(log_time, payload) for log_time, payload, _ in session.messages['/chatter']]
    assert got == sent


def test_a_missing_bag_is_one_clear_error(tmp_path):
    with pytest.raises(bags.BagError, match='no such bag'):
        bagstream.run(tmp_path / 'nothing', '127.0.0.1', 0, Flag())


def test_a_port_in_use_is_one_clear_error():
    server, _ = start('first', '127.0.0.1', 0)
    try:
        with pytest.raises(ViewerError, match=f'port {server.port} is already in use'):
            start('second', '127.0.0.1', server.port)
    finally:
        server.stop()


def test_a_looping_bag_sends_its_latched_messages_again_after_the_clock_went_back(tmp_path):
    """At every loop the client's clock goes back to the start first (a Foxglove-family client
    then resets its panels, as on a seek), and /tf_static, sent once by its publisher, comes
    again after that: the 3D panel keeps its transforms from one loop to the next."""
    path = tmp_path / 'bag'
    write_bag(path, StoragePlugin.MCAP)
    stop, ports, lines = Flag(), [], []
    ready = threading.Event()
    thread = threading.Thread(target=bagstream.run, args=(path, '127.0.0.1', 0, stop),
                              kwargs=dict(rate=4.0, loop=True, say=lines.append,
                                          on_ready=lambda p: (ports.append(p), ready.set())))
    thread.start()
    loops = 3
    try:
        assert ready.wait(20), lines
        session = asyncio.run(collect(
            f'ws://127.0.0.1:{ports[0]}', {'/chatter', '/tf_static'}, timeout=30,
            done=lambda s: s.count('/chatter') >= loops * len(CHATTER_AT)))
    finally:
        stop.value = True
        thread.join(10)
    assert not thread.is_alive()
    assert session.count('/chatter') >= loops * len(CHATTER_AT)
    # Every loop brings /tf_static after a time back at T0 and before that loop's first
    # /chatter (the stream then sends the latched state once more, later in the loop).
    timeline = session.timeline
    statics = [i for i, (topic, _) in enumerate(timeline) if topic == '/tf_static']
    assert len(statics) >= loops, timeline
    assert all(timeline[i][1] == T0 for i in statics)
    resets = [i for i, entry in enumerate(timeline) if entry == ('time', T0)]
    assert len(resets) >= loops, timeline
    started = 0
    for r in resets:
        after = timeline[r + 1:]
        # The loop's first /chatter (the previous loop's last one may still be on its way);
        # a reset at the end of the session may have none yet.
        first_chatter = next((k for k, e in enumerate(after) if e == ('/chatter', T0)), None)
        if first_chatter is None:
            continue
        started += 1
        assert any(e[0] == '/tf_static' for e in after[:first_chatter]), timeline
    assert started >= loops
    chatter_starts = [i for i, entry in enumerate(timeline) if entry == ('/chatter', T0)]
    assert len(chatter_starts) >= loops
    for start in chatter_starts:
        assert any(s < start for s in statics)
        last_static = max(s for s in statics if s < start)
        assert all(entry[0] != '/chatter' for entry in timeline[last_static:start])
