"""Lock-step runs of the whole system (the simulator, the four nodes and the recorder, each a
process over DDS) do not depend on the machine: one seed gives the same bag, message for
message and to its last instant, whether the machine is idle or four busy processes share its
cores; and that bag is what the in-process pipeline, which runs the nodes' own processors,
computes for the same seed."""
import subprocess
import sys
from collections import defaultdict

import numpy as np
import pytest

from modelo_omnidireccional.core.trajectory import SquareConfig
from modelo_omnidireccional.experiments import square
from modelo_omnidireccional.experiments.runner import read_bag, stamp_of
from modelo_omnidireccional.nodelogic.messages import pose2d_of
from modelo_omnidireccional.offline.bags import bag_messages, deserialize, serialize, typestore
from modelo_omnidireccional.offline.pipeline import PipelineConfig, run_pipeline

pytestmark = [pytest.mark.ros, pytest.mark.system]

# A small square (1 m a side, 2 waypoints a side), the EKF in the loop: the run ends when the
# lap is complete (about 22 s of sim time; the duration is only a bound), so the end of the
# run is decided by the run itself, on sim time.
RUN = dict(seed=4, half_side=0.5, waypoints_per_side=2, duration=60.0)
BUSY = 4


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """The same seed run idle, then beside BUSY processes that each keep a core busy."""
    out = tmp_path_factory.mktemp('lockstep')
    idle = square.run(out / 'idle', **RUN)
    hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(BUSY)]
    try:
        loaded = square.run(out / 'loaded', **RUN)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    return out, idle, loaded


def by_topic(bag):
    """topic -> [(bag timestamp [ns], CDR bytes)], sorted. The bag timestamp is the instant
    the recorder took the message at; within an instant, messages of different publishers on
    one topic (/tf) arrive in any order, so each instant's messages are compared as a set.
    The bytes are the message serialized again (rosbags): the middleware's serializer leaves
    its alignment padding unset (the bytes after a string differ from one run to the next),
    which is not a difference in any field."""
    store = typestore()
    topics = defaultdict(list)
    for m in bag_messages(bag):
        message = deserialize(store, m.raw, m.msgtype)
        topics[m.topic].append((m.timestamp, serialize(store, message, m.msgtype)))
    return {topic: sorted(messages) for topic, messages in topics.items()}


def ekf_poses(bag):
    """(stamp, x, y, qz, qw, 36 covariance entries) per /robot/odometry_ekf message."""
    rows = []
    for _, m in read_bag(bag, ['/robot/odometry_ekf']).get('/robot/odometry_ekf'):
        p = m.pose.pose
        rows.append([stamp_of(m), p.position.x, p.position.y, p.orientation.z,
                     p.orientation.w, *m.pose.covariance])
    return np.array(rows)


def commands(bag):
    return np.array([[m.linear.x, m.linear.y, m.angular.z] for _, m in
                     read_bag(bag, ['/robot/cmd_vel']).get('/robot/cmd_vel')])


def test_one_seed_gives_the_same_bag_idle_and_under_load(runs):
    out, idle, loaded = runs
    a, b = by_topic(out / 'idle' / 'bag'), by_topic(out / 'loaded' / 'bag')
    assert idle['waypoints_reached'] == 4 * RUN['waypoints_per_side']   # the lap ended it
    assert set(a) == set(b)
    for topic in sorted(a):
        assert len(a[topic]) == len(b[topic]), topic
        assert a[topic] == b[topic], topic                   # every message, at its instant
    last = max(t for messages in a.values() for t, _ in messages)
    assert max(t for t, _ in a['/robot/odometry']) == last   # the last instant, whole
    assert idle == loaded
    poses = ekf_poses(out / 'idle' / 'bag')
    assert len(poses) > 10 * idle['lap_time_s']              # the EKF published throughout
    assert len(commands(out / 'idle' / 'bag')) > 15 * idle['lap_time_s']


def test_the_graph_in_lock_step_publishes_what_the_pipeline_computes(runs):
    """Every odometry and EKF pose of a DDS run equals the in-process pipeline's at that stamp
    (the odometry row, the EKF message the processor published): the two run the same
    processors in the same order. The EKF publishes one estimate per stamp, in order."""
    out, idle, _ = runs
    data = read_bag(out / 'idle' / 'bag', ['/robot/odometry', '/robot/odometry_ekf'])
    odometry = {round(stamp_of(m), 6): pose2d_of(m.pose.pose)
                for _, m in data.get('/robot/odometry')}
    stamps = [round(stamp_of(m), 6) for _, m in data.get('/robot/odometry_ekf')]
    assert len(stamps) == len(set(stamps)) and stamps == sorted(stamps)
    ekf = {round(stamp_of(m), 6): pose2d_of(m.pose.pose)
           for _, m in data.get('/robot/odometry_ekf')}
    trace = run_pipeline(PipelineConfig(
        seed=RUN['seed'], duration=RUN['duration'],
        square=SquareConfig(half_side=RUN['half_side'], per_side=RUN['waypoints_per_side'])))
    assert trace.done                                        # the lap, as in the graph
    for t, odom_pose in zip(trace.t, trace.odom_pose):
        key = round(float(t), 6)
        np.testing.assert_allclose(odometry[key], odom_pose, rtol=0, atol=1e-9, err_msg=key)
    outputs = trace.ekf
    assert len(outputs.output_t) == len(set(outputs.output_t.tolist()))
    for t, ekf_pose in zip(outputs.output_t, outputs.output_pose):
        key = round(float(t), 6)
        np.testing.assert_allclose(ekf[key], ekf_pose, rtol=0, atol=1e-9, err_msg=key)
    assert len(trace.t) > 15 * idle['lap_time_s'] and len(outputs.output_t) > 0.9 * len(trace.t)
    # The graph's run ends with its last instant whole, after the pipeline's end tick: any
    # estimate the pipeline has not is later than all of the pipeline's.
    extra = set(ekf) - {round(float(t), 6) for t in outputs.output_t}
    assert len(extra) <= 5 and all(t > outputs.output_t.max() for t in extra)
