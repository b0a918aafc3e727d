"""Pose time series and report figures from recorded TF, against closed forms."""
import math
from types import SimpleNamespace as NS

import numpy as np

from modelo_omnidireccional.core.geometry import compose, yaw_to_quaternion
from modelo_omnidireccional.experiments.report import nees, timeline_metrics
from modelo_omnidireccional.experiments.timeline import PoseSeries, Timeline


def header(t, frame):
    return NS(stamp=NS(sec=int(math.floor(t)), nanosec=int(round((t % 1) * 1e9))), frame_id=frame)


def tf(parent, child, pose, t):
    x, y, z, w = yaw_to_quaternion(pose[2])
    return NS(header=header(t, parent), child_frame_id=child,
              transform=NS(translation=NS(x=pose[0], y=pose[1], z=0.0),
                           rotation=NS(x=x, y=y, z=z, w=w)))


def course_scene_timeline(offset):
    """Only /tf, as the course scene records: truth on a line, odometry off by `offset`."""
    timeline = Timeline()
    origin = (-2.0, 2.0, math.pi / 2)
    timeline.add('/tf_static', NS(transforms=[tf('map', 'odom', origin, 0.0)]))
    for k in range(101):
        t = 0.05 * k
        truth = (0.1 * t, 0.0, 0.0)
        odom = (0.1 * t + offset, 0.0, 0.0)
        ekf = compose(origin, (0.1 * t, 0.01, 0.0))
        timeline.add('/tf', NS(transforms=[tf('odom', 'base_link_gt', truth, t),
                                           tf('odom', 'base_link', odom, t),
                                           tf('map', 'base_link_ekf', ekf, t)]))
    return timeline


def test_errors_against_ground_truth_in_map_from_tf_only():
    metrics = timeline_metrics(course_scene_timeline(offset=0.03))
    assert metrics['frames'] == {'ground_truth': True, 'odometry': True, 'ekf': True}
    assert math.isclose(metrics['odom_position_rmse_m'], 0.03, rel_tol=1e-9)
    assert math.isclose(metrics['ekf_position_rmse_m'], 0.01, rel_tol=1e-9)
    assert math.isclose(metrics['duration_s'], 5.0)


def test_no_ground_truth_gives_no_error_keys():
    timeline = Timeline()
    timeline.add('/tf', NS(transforms=[tf('odom', 'base_link', (0, 0, 0), 1.0)]))
    metrics = timeline_metrics(timeline)
    assert metrics['frames']['ground_truth'] is False
    assert 'odom_position_rmse_m' not in metrics


def test_interpolation_unwraps_yaw_across_pi():
    series = PoseSeries(np.array([0.0, 1.0]), np.array([[0, 0, math.pi - 0.1],
                                                        [1, 0, -math.pi + 0.1]]))
    mid = series.at([0.5])[0]
    assert math.isclose(abs(mid[2]), math.pi, abs_tol=1e-9) and math.isclose(mid[0], 0.5)
    assert np.all(np.isnan(series.at([2.0])))


def test_nees_matches_the_closed_form():
    t = np.array([0.0, 1.0])
    truth = PoseSeries(t, np.zeros((2, 3)))
    cov = np.array([np.diag([0.01, 0.04, 0.0025])] * 2)
    est = PoseSeries(t, np.array([[0.1, 0.2, 0.05]] * 2), cov)
    np.testing.assert_allclose(nees(est, truth), [3.0, 3.0])   # 1 + 1 + 1
