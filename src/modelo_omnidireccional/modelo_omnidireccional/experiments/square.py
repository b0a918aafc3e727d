"""`square`: the whole system on the seed's square, the follower closing its loop on the EKF
(or on odometry).

Figures, all in map over the lap (from the start of the run to the 80th waypoint, or to the
end of the run if the lap is not completed):
    path_rmse_m       RMS distance of the TRUE position to the square path (what an observer
                      sees the robot do)
    ate_rmse_m        RMS distance between the true position and the estimate the follower
                      used (map -> base_link_ekf, or map -> odom -> base_link)
    heading_rmse_rad  RMS of true yaw - atan2(y, x) (the waypoints face away from the centre)
    lap_time_s        sim time from the start to the 80th waypoint (None: not completed)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core import metrics as core_metrics
from ..launching import NODES, SIMULATOR
from . import plots
from .report import position_errors, rms, write_report
from .runner import BASE_TOPICS, LiveRun, RunSpec, posts_of, read_bag

TITLE = 'Square trajectory'
TOPICS = BASE_TOPICS + ('/robot/odometry_ekf', '/landmarks', '/trajectory/goal',
                        '/trajectory/waypoints_reached', '/trajectory_waypoints',
                        '/ekf/diagnostics', '/robot/front_laser/scan')
SIDE_WAYPOINTS = 20
HALF_SIDE = 2.0


def run(out: Path, *, seed: int = 0, rtf: float = 0.0, sync: bool = True, pose_source: str = 'ekf',
        duration: float = 150.0, half_side: float = HALF_SIDE,
        waypoints_per_side: int = SIDE_WAYPOINTS, label: str = 'square') -> dict:
    from std_msgs.msg import Int32
    total = 4 * waypoints_per_side

    def lap_done(_elapsed, latest) -> bool:
        msg = latest.get('/trajectory/waypoints_reached')
        return msg is not None and msg.data >= total

    spec = RunSpec(out_dir=out, executables=(SIMULATOR,) + tuple(NODES), record_topics=TOPICS,
                   duration=duration, real_time_factor=rtf, sync=sync, pose_source=pose_source,
                   params={'omni_sim': {'seed': seed},
                           'trajectory_follower': {'half_side': half_side,
                                                   'waypoints_per_side': waypoints_per_side}},
                   stop_when=lap_done, watch_topics={'/trajectory/waypoints_reached': Int32},
                   label=f'{label} ({pose_source})')
    record = LiveRun(spec).execute()
    return analyse(out, record.t0, pose_source, total, half_side)


def main(out: Path, args) -> dict:
    if args.quick:   # the same square with 5 waypoints a side (0.8 m apart): half the time
        return run(out, seed=args.seed, rtf=args.rtf, sync=args.sync, pose_source=args.pose_source,
                   duration=90.0, waypoints_per_side=5)
    return run(out, seed=args.seed, rtf=args.rtf, sync=args.sync, pose_source=args.pose_source)


def analyse(out: Path, t0: float, pose_source: str, total: int, half_side: float) -> dict:
    data = read_bag(out / 'bag')
    timeline = data.timeline()
    truth = timeline.ground_truth()
    feedback = timeline.edge('map', 'base_link_ekf') if pose_source == 'ekf' \
        else timeline.odometry()
    ekf = timeline.ekf()
    if truth is None or feedback is None:
        raise RuntimeError('the bag lacks the ground truth or the feedback pose')
    reached = [(t, m.data) for t, m in data.get('/trajectory/waypoints_reached')]
    times = np.array([t for t, _ in reached]) if reached else np.array([])
    counts = np.array([c for _, c in reached]) if reached else np.array([])
    lap = core_metrics.lap_time(times, counts, total, start_time=t0)
    t_end = t0 + lap if lap is not None else truth.t[-1]
    in_lap = (truth.t >= t0) & (truth.t <= t_end)
    gt = truth.pose[in_lap]
    est_t, est_err = position_errors(feedback, truth)
    ate = est_err[(est_t >= t0) & (est_t <= t_end)]
    result = {
        'pose_source': pose_source,
        'waypoints_reached': int(counts.max()) if counts.size else 0,
        'waypoints_total': total,
        'path_rmse_m': core_metrics.path_rmse(gt, half_side),
        'path_max_m': float(np.max(core_metrics.path_errors(gt, half_side))),
        'ate_rmse_m': rms(ate),
        'ate_max_m': float(np.max(ate)) if ate.size else float('nan'),
        'heading_rmse_rad': core_metrics.heading_rmse(gt),
        'lap_time_s': lap,
    }
    odom = timeline.odometry()
    if odom is not None:
        t, err = position_errors(odom, truth)
        result['odom_position_rmse_m'] = rms(err[(t >= t0) & (t <= t_end)])
    if ekf is not None:
        t, err = position_errors(ekf, truth)
        result['ekf_position_rmse_m'] = rms(err[(t >= t0) & (t <= t_end)])

    written = [plots.square_plane(out, truth, odom, ekf,
                                  title=f'Square, feedback on {pose_source}: path in the plane',
                                  half_side=half_side, t0=t0, t_end=t_end,
                                  posts=posts_of(data)),
               plots.errors_over_time(out, truth, {'odometry': odom, 'EKF': ekf}, t0=t0,
                                      title=f'{TITLE}: position error vs ground truth')]
    lap_text = f'{lap:.1f} s' if lap is not None else 'not completed'
    write_report(out, f'{TITLE} (pose_source: {pose_source})', result, written, notes=(
        f'The follower closed its loop on **{pose_source}**. {result["waypoints_reached"]} of '
        f'{total} waypoints reached; lap {lap_text}. `path_rmse_m` is the true position\'s '
        'distance to the square; `ate_rmse_m` the error of the pose the follower used; '
        '`heading_rmse_rad` the true yaw against atan2(y, x).'))
    return result
