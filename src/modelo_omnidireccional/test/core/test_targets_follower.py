"""The follower's targets, measured on the in-process pipeline: one lap of the seed's square
(80 waypoints, half side 2 m, default follower gains and limits) on the simulator with its
default slip, the follower fed the EKF pose or the odometry pose in map.

Path RMSE is the ground-truth position's distance to the square path (the continuous
boundary, trajectory.distance_to_square); the heading error is the true yaw against the
seed's waypoint heading atan2(y, x) at the true position; both over the whole lap (every
published odometry row, 20 Hz, start to last waypoint).
"""
import pytest

from modelo_omnidireccional.core import metrics
from modelo_omnidireccional.offline.pipeline import PipelineConfig, run_pipeline

SEED = 0
MAX_DURATION = 200.0   # [s]; a lap takes ~90 s


@pytest.fixture(scope='module')
def laps():
    return {source: run_pipeline(PipelineConfig(seed=SEED, pose_source=source,
                                                duration=MAX_DURATION))
            for source in ('ekf', 'odom')}


def test_ekf_fed_lap_meets_its_targets(laps):
    """Measured (seed 0): 80/80 waypoints, path RMSE 0.016 m, heading RMS 0.061 rad, lap
    93.75 s."""
    lap = laps['ekf']
    assert lap.done and lap.reached_at and len(lap.reached_at) == lap.total_waypoints == 80
    assert metrics.path_rmse(lap.truth) <= 0.08
    assert metrics.heading_rmse(lap.truth) <= 0.1
    # At most 0.5 m/s (max_linear_speed) along the 16 m perimeter: no lap under 32 s.
    assert lap.lap_time is not None and 16.0 / 0.5 < lap.lap_time < MAX_DURATION


def test_odom_fed_lap_reaches_every_waypoint_in_its_belief_but_drifts(laps):
    """The odometry-fed robot believes it did the lap (all 80 reached on ITS pose, which
    stays on the square), while its true path drifts off it (measured 0.44 m path RMSE,
    0.15 rad heading RMS, lap 85.2 s): the drift the EKF removes."""
    lap = laps['odom']
    assert lap.done and len(lap.reached_at) == lap.total_waypoints == 80
    assert metrics.path_rmse(lap.odom_map) <= 0.08      # its belief follows the square
    assert metrics.path_rmse(laps['ekf'].truth) < metrics.path_rmse(lap.truth)
