"""Two robots in one world over DDS (`./omni experiment square --robots 2`): one simulator
stepping both, each robot's four nodes in its namespace (r1, r2) with its frames prefixed, in
lock-step with all eight nodes and the recorder. Both lap their squares, each EKF as good as a
lone robot's, the inner robot's LiDAR has the outer robot's body in view, and every odometry
and EKF pose of each robot is what the in-process fleet (offline.fleet: the same processors,
the same physics, each LiDAR given the other's body) computes; there, where the simulator
knows which detection came from what, nothing that is not a post was taken for one."""
import json

import numpy as np
import pytest

from modelo_omnidireccional.core.trajectory import SquareConfig
from modelo_omnidireccional.experiments import square
from modelo_omnidireccional.experiments.runner import read_bag, stamp_of
from modelo_omnidireccional.nodelogic.messages import pose2d_of
from modelo_omnidireccional.nodelogic.sim import TWO_ROBOTS
from modelo_omnidireccional.offline.fleet import FleetPipeline, inner_square
from modelo_omnidireccional.offline.pipeline import PipelineConfig

pytestmark = [pytest.mark.ros, pytest.mark.system]

SEED, PER_SIDE, DURATION = 2, 2, 120.0     # 8 waypoints each: both laps well inside the duration


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp('two_robots')
    metrics = square.run_robots(out, seed=SEED, waypoints_per_side=PER_SIDE, duration=DURATION)
    first = PipelineConfig(seed=SEED, duration=DURATION,
                           square=SquareConfig(half_side=2.0, per_side=PER_SIDE))
    traces = FleetPipeline([first, inner_square(first, SEED + 1)]).run()
    return out, metrics, traces


def test_both_robots_lap_their_squares_each_ekf_within_a_centimetre(run):
    out, metrics, _ = run
    for robot in TWO_ROBOTS:
        figures = json.loads((out / robot.namespace / 'metrics.json').read_text())
        assert figures == metrics['robots'][robot.namespace]
        assert figures['waypoints_reached'] == figures['waypoints_total'] == 4 * PER_SIDE
        assert figures['ate_rmse_m'] <= 0.01, (robot, figures['ate_rmse_m'])
        assert figures['other_robot_detections'] == 0
    # The inner robot faces out as its waypoints do: the outer robot is often in its view.
    assert metrics['robots']['r2']['scans_seeing_other_robot'] >= 50, metrics


def test_each_robot_publishes_what_the_in_process_fleet_computes(run):
    """Pose for pose, up to the end of the in-process run of the robot that finished first
    (there a finished robot stops; over DDS it holds still under its follower)."""
    out, _, traces = run
    assert all(t.done for t in traces)
    end = min(float(t.t[-1]) for t in traces)
    data = read_bag(out / 'bag')
    for robot, trace in zip(TWO_ROBOTS, traces):
        ns = robot.namespace
        odometry = {round(stamp_of(m), 6): pose2d_of(m.pose.pose)
                    for _, m in data.get(f'/{ns}/robot/odometry')}
        ekf = {round(stamp_of(m), 6): pose2d_of(m.pose.pose)
               for _, m in data.get(f'/{ns}/robot/odometry_ekf')}
        compared = 0
        for t, pose in zip(trace.t, trace.odom_pose):
            if t <= end:
                np.testing.assert_allclose(odometry[round(float(t), 6)], pose, rtol=0,
                                           atol=1e-9, err_msg=f'{ns} {t}')
        for t, pose in zip(trace.ekf.output_t, trace.ekf.output_pose):
            if t <= end:
                np.testing.assert_allclose(ekf[round(float(t), 6)], pose, rtol=0, atol=1e-9,
                                           err_msg=f'{ns} {t}')
                compared += 1
        assert compared >= 0.9 * 20 * end, (ns, compared, end)   # one at each 20 Hz stamp
        # The simulator's labels: no detection of anything but a post taken for a post.
        taken = sum(int(np.sum((status == 'accepted') & (truth < 0)))
                    for truth, status in zip(trace.landmark_truth, trace.landmark_status))
        assert taken == 0, ns
