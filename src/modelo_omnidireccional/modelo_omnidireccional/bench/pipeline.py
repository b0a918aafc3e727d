"""The in-process pipeline over one lap of the square: its real-time factor and where the
time goes."""
from __future__ import annotations

import statistics
import time

import numpy as np

from ..core.detector import PostDetector
from ..offline.pipeline import PipelineConfig, Trace, run_pipeline
from ..sim import Simulator
from .common import Checks, Settings


def pipeline_config() -> PipelineConfig:
    """One lap of the square, the follower closing its loop on the EKF (the defaults)."""
    return PipelineConfig(pose_source='ekf', control='follower')


def _same_trace(a: Trace, b: Trace) -> bool:
    return (np.array_equal(a.t, b.t) and np.array_equal(a.truth, b.truth)
            and np.array_equal(a.ekf.pose, b.ekf.pose)
            and np.array_equal(a.ekf.covariance, b.ekf.covariance))


def bench_pipeline(settings: Settings, checks: Checks) -> tuple[dict, Trace]:
    """pipeline_rtf; also returns the lap's Trace, the recorded data of the EKF benchmarks."""
    config = pipeline_config()
    walls, traces = [], []
    for run in range(settings.pipeline_warmup + max(1, settings.pipeline_repeats)):
        start = time.perf_counter()
        trace = run_pipeline(config)
        wall = time.perf_counter() - start
        traces.append(trace)
        if run >= settings.pipeline_warmup:
            walls.append(wall)
    trace = traces[0]
    checks.add('pipeline_lap_done', trace.done,
               f'lap of {trace.total_waypoints} waypoints in {trace.lap_time} s sim')
    checks.add('pipeline_deterministic', all(_same_trace(trace, t) for t in traces[1:]),
               f'{len(traces)} runs, EKF poses and covariances bit-identical')
    wall = statistics.median(walls)
    return {'pipeline_rtf': trace.duration / wall, 'pipeline_sim_s': trace.duration,
            'pipeline_wall_s': wall, 'pipeline_runs_timed': len(walls)}, trace


# Where a lap's time goes: (label, function) of the pipeline's stages, named by the function
# object so that a move or rename shows up here; cumulative times, so each includes the numpy
# calls it makes.
def profile_stages() -> tuple:
    from ..core.control import WaypointFollower
    from ..core.ekf.localization import Localization
    from ..core.kinematics import feasible_wheel_speeds
    from ..core.odometry import WheelOdometry
    return (
        ('simulator step (physics, motors, slip, encoders, LiDAR)', Simulator.advance),
        ('  of which the LiDAR scan (ray cast + noise)', Simulator._measure_scan),
        ('detector (PostDetector.detect)', PostDetector.detect),
        ('EKF on odometry (Localization.on_odometry)', Localization.on_odometry),
        ('EKF on landmarks (Localization.on_landmarks)', Localization.on_landmarks),
        ('wheel odometry (WheelOdometry.update)', WheelOdometry.update),
        ('follower (WaypointFollower.compute)', WaypointFollower.compute),
        ('wheel limits (feasible_wheel_speeds)', feasible_wheel_speeds),
    )


def profile_pipeline(config: PipelineConfig | None = None) -> dict:
    """cProfile of one lap (or of config's run): {'total_s', 'stages': [(label, cumulative s,
    share)]}. The profiler slows everything down by a similar factor, so read the shares, not
    the seconds."""
    import cProfile
    import pstats

    profiler = cProfile.Profile()
    config = pipeline_config() if config is None else config
    profiler.enable()
    run_pipeline(config)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    total = sum(tt for (_, _, _), (_, _, tt, _, _) in stats.items())
    stages = []
    for label, function in profile_stages():
        code = function.__code__
        seconds = sum(ct for (file, line, name), (_, _, _, ct, _) in stats.items()
                      if (file, line, name) == (code.co_filename, code.co_firstlineno,
                                                code.co_name))
        stages.append((label, seconds, seconds / total if total else 0.0))
    return {'total_s': total, 'stages': stages}
