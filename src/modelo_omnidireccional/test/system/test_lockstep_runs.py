"""Lock-step runs of the whole system (the simulator, the four nodes and the recorder, each a
process over DDS) do not depend on the machine: one seed gives the same bag, whether the
machine is idle or two busy processes share its cores; and that bag is what the in-process
pipeline, which runs the nodes' own processors, computes for the same seed."""
import subprocess
import sys

import numpy as np
import pytest

from modelo_omnidireccional.core.trajectory import SquareConfig
from modelo_omnidireccional.experiments import square
from modelo_omnidireccional.experiments.runner import read_bag, stamp_of
from modelo_omnidireccional.nodelogic.messages import pose2d_of
from modelo_omnidireccional.offline.pipeline import PipelineConfig, run_pipeline

pytestmark = [pytest.mark.ros, pytest.mark.system]

SECONDS = 20.0     # [s] of sim time: two sides of the small square, the EKF in the loop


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


def test_one_seed_gives_the_same_run_idle_and_under_load(tmp_path):
    idle = square.run(tmp_path / 'idle', seed=4, duration=SECONDS, waypoints_per_side=5)
    hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(2)]
    try:
        loaded = square.run(tmp_path / 'loaded', seed=4, duration=SECONDS,
                            waypoints_per_side=5)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    a, b = ekf_poses(tmp_path / 'idle' / 'bag'), ekf_poses(tmp_path / 'loaded' / 'bag')
    assert len(a) > 10 * SECONDS                     # the EKF published throughout
    assert a.shape == b.shape
    assert np.max(np.abs(a - b)) <= 1e-9
    ca, cb = commands(tmp_path / 'idle' / 'bag'), commands(tmp_path / 'loaded' / 'bag')
    assert ca.shape == cb.shape and np.array_equal(ca, cb)
    for key in ('waypoints_reached', 'path_rmse_m', 'ate_rmse_m', 'heading_rmse_rad'):
        assert idle[key] == loaded[key], key


def test_the_graph_in_lock_step_publishes_what_the_pipeline_computes(tmp_path):
    """Every odometry and EKF pose of a DDS run, at each odometry stamp, equals the in-process
    pipeline's row for that stamp: the two run the same processors in the same order."""
    square.run(tmp_path / 'dds', seed=4, duration=SECONDS, waypoints_per_side=5)
    data = read_bag(tmp_path / 'dds' / 'bag', ['/robot/odometry', '/robot/odometry_ekf'])
    odometry = {round(stamp_of(m), 6): pose2d_of(m.pose.pose)
                for _, m in data.get('/robot/odometry')}
    ekf = {round(stamp_of(m), 6): pose2d_of(m.pose.pose)
           for _, m in data.get('/robot/odometry_ekf')}   # the last one at each stamp
    trace = run_pipeline(PipelineConfig(seed=4, square=SquareConfig(per_side=5),
                                        duration=SECONDS - 1.0))
    compared = 0
    for t, odom_pose, ekf_pose in zip(trace.t, trace.odom_pose, trace.ekf.pose):
        key = round(float(t), 6)
        np.testing.assert_allclose(odometry[key], odom_pose, rtol=0, atol=1e-9, err_msg=key)
        if key in ekf and np.all(np.isfinite(ekf_pose)):
            np.testing.assert_allclose(ekf[key], ekf_pose, rtol=0, atol=1e-9, err_msg=key)
            compared += 1
    assert len(trace.t) > 15 * SECONDS and compared > 0.9 * len(trace.t)
