"""Global localization over DDS: the simulator and the nodes as their own processes, the EKF
node with initialization 'global' (map -> odom, which the simulator still publishes, is not
used), lock-step. The robot starts at a pose the EKF is not told, then is kidnapped."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.experiments.report import position_errors
from modelo_omnidireccional.experiments.runner import (BASE_TOPICS, LiveRun, RunSpec,
                                                       default_world, read_bag)

pytestmark = [pytest.mark.ros, pytest.mark.system]

START = (1.2, -0.9, 2.4)          # not the world's start pose, and nobody tells the EKF
KICK_AT = 6.0                     # [s] of sim time
KICK = (-1.4, 1.4, 2.0)           # a 2 m push with a 2 rad turn
TOPICS = BASE_TOPICS + ('/robot/odometry_ekf', '/ekf/diagnostics', '/ekf/hypotheses')


def states(data):
    """(receive time, state) of every /ekf/diagnostics message."""
    rows = []
    for t, msg in data.get('/ekf/diagnostics'):
        values = {kv.key: kv.value for kv in msg.status[0].values}
        level = msg.status[0].level
        level = int.from_bytes(level, 'little') if isinstance(level, bytes) else int(level)
        rows.append((t, values['state'], level))
    return rows


def test_the_ekf_node_finds_an_untold_start_and_recovers_from_a_kidnapping(tmp_path):
    world = default_world()
    world['initial_pose'] = {'x': START[0], 'y': START[1], 'yaw_deg': math.degrees(START[2])}
    world.setdefault('faults', {})['kicks'] = [
        {'time': KICK_AT, 'dx': KICK[0], 'dy': KICK[1], 'dyaw_deg': math.degrees(KICK[2])}]
    spec = RunSpec(out_dir=tmp_path, record_topics=TOPICS, duration=12.0,
                   executables=('omni_sim_node', 'omni_odometry_node', 'laser_detector_node',
                                'ekf_node'),
                   params={'ekf_localizer': {'initialization': 'global'},
                           'omni_sim': {'seed': 3}, 'omni_odometry': {}},
                   world=world, label='global localization',
                   twist_schedule=[(0.0, 0.0, 0.0, 0.0), (0.5, 0.05, 0.0, 0.3)])
    record = LiveRun(spec).execute()
    data = read_bag(record.bag)
    timeline = data.timeline()
    truth, ekf = timeline.ground_truth(), timeline.ekf()
    t, err = position_errors(ekf, truth)
    t = t - record.t0
    # Localized from the scans alone within a second, and nothing published before that is
    # off by more than 5 cm (nothing at all is published while INITIALIZING).
    assert t.size and t[0] <= 1.0
    before = t < KICK_AT
    assert before.any() and err[before].max() <= 0.05
    # After the kick: the stale pose may go out until the first scan refutes it (0.1 s);
    # then either nothing, or a pose within 5 cm, from 1 s after the kick on.
    late = t > KICK_AT + 1.0
    assert late.any() and err[late].max() <= 0.05
    assert err[t > KICK_AT + 0.2].max() <= 0.05
    # Every diagnostics message carries the state with at least its level (the 1 Hz
    # diagnostics need not catch the 0.2 s of LOST after the kick: the errors above do).
    rows = states(data)
    assert rows and all(s in ('INITIALIZING', 'LOCALIZED', 'DEGRADED', 'AMBIGUOUS', 'LOST')
                        for _, s, _ in rows)
    levels = {'INITIALIZING': 1, 'LOCALIZED': 0, 'DEGRADED': 1, 'AMBIGUOUS': 1, 'LOST': 2}
    assert all(level >= levels[s] for _, s, level in rows)
    assert rows[-1][1] == 'LOCALIZED'
    hypotheses = data.get('/ekf/hypotheses')
    assert hypotheses and len(hypotheses[-1][1].poses) == 1
    final = hypotheses[-1][1].poses[0].position
    true_end = truth.pose[-1]
    assert math.hypot(final.x - true_end[0], final.y - true_end[1]) <= 0.05
    assert np.isfinite(err).all()
