"""`ekf`: the robot moved by a constant Twist (no controller) on a circle among the posts,
with the posts east of x = FEW_POSTS_EAST_OF removed, so that part of every lap sees only a
few; odometry vs EKF vs ground truth, and the EKF's covariance over time.

Figures (in map, over the run):
    odom_position_rmse_m, ekf_position_rmse_m   position error RMS against the ground truth
    ekf_yaw_rmse_rad                            yaw error RMS of the EKF
    nees_mean                                   mean of e' P^-1 e (3 DoF) of the EKF's
                                                published pose and covariance: 3 if the
                                                covariance is honest, below if pessimistic
    landmarks_per_scan_min/mean                 posts the detector reported per scan
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..launching import SIMULATOR
from . import plots
from .report import nees, position_errors, timeline_metrics, write_report
from .runner import BASE_TOPICS, LiveRun, RunSpec, default_world, posts_of, read_bag, stamp_of

# Commanded (vx, vy, wz): with the default slip the true path is a circle of ~2.5 m radius
# through the start pose (-2, 2), moving 45 degrees right of the heading at ~0.25 m/s.
CIRCLE_TWIST = (0.180, -0.196, -0.0947)
FEW_POSTS_EAST_OF = 0.5     # [m] posts with x above this are removed from the world
TOPICS = BASE_TOPICS + ('/robot/odometry_ekf', '/landmarks', '/ekf/diagnostics')


def main(out: Path, args) -> dict:
    return run(out, seed=args.seed, rtf=args.rtf, sync=args.sync, duration=25.0 if args.quick else 90.0)


def world_with_few_posts() -> dict:
    world = default_world()
    posts = world['posts']['positions']
    world['posts']['positions'] = [p for p in posts if p[0] <= FEW_POSTS_EAST_OF]
    world['description'] = (f'Default world without the posts east of x = '
                            f'{FEW_POSTS_EAST_OF} m (ekf experiment)')
    return world


def run(out: Path, *, seed: int = 0, rtf: float = 0.0, sync: bool = True, duration: float = 90.0) -> dict:
    spec = RunSpec(out_dir=out, executables=(SIMULATOR, 'omni_odometry_node',
                                             'laser_detector_node', 'ekf_node'),
                   record_topics=TOPICS, duration=duration, real_time_factor=rtf, sync=sync,
                   params={'omni_sim': {'seed': seed}}, world=world_with_few_posts(),
                   twist_schedule=[(0.0,) + CIRCLE_TWIST], label='ekf')
    record = LiveRun(spec).execute()
    return analyse(out, record.t0, record.t_end)


def analyse(out: Path, t0: float, t_end: float) -> dict:
    data = read_bag(out / 'bag')
    timeline = data.timeline()
    truth, odom, ekf = timeline.ground_truth(), timeline.odometry(), timeline.ekf()
    result = {k: v for k, v in timeline_metrics(timeline).items()
              if k in ('odom_position_rmse_m', 'ekf_position_rmse_m', 'ekf_yaw_rmse_rad',
                       'nees_mean', 'odom_final_position_error_m',
                       'ekf_final_position_error_m', 'ekf_position_max_m')}
    scans = [(stamp_of(m), len(m.landmarks)) for _, m in data.get('/landmarks')]
    scan_t = np.array([s[0] for s in scans])
    scan_n = np.array([s[1] for s in scans])
    result['landmarks_per_scan_min'] = int(scan_n.min()) if scan_n.size else 0
    result['landmarks_per_scan_mean'] = float(scan_n.mean()) if scan_n.size else 0.0
    result['posts_in_world'] = int(len(posts_of(data))) if posts_of(data) is not None else 0
    result['duration_s'] = float(t_end - t0)

    written = [plots.square_plane(out, truth, odom, ekf,
                                  title='EKF experiment (open loop): path in the plane',
                                  half_side=None, t0=t0, t_end=t_end, posts=posts_of(data)),
               plots.errors_over_time(out, truth, {'odometry': odom, 'EKF': ekf}, t0=t0,
                                      title='EKF experiment: position error vs ground truth')]
    plt = plots._plt()
    fig, (ax_s, ax_n) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    if ekf is not None and ekf.cov is not None:
        sd = np.sqrt(np.maximum(np.einsum('nii->ni', ekf.cov), 0.0))
        _, err = position_errors(ekf, truth)
        ax_s.plot(ekf.t - t0, sd[:, 0], 'C0-', label='sigma x [m]')
        ax_s.plot(ekf.t - t0, sd[:, 1], 'C1-', label='sigma y [m]')
        ax_s.plot(ekf.t - t0, sd[:, 2], 'C2-', label='sigma yaw [rad]')
        t_err, err = position_errors(ekf, truth)
        ax_s.plot(t_err - t0, err, 'k:', lw=1, label='|position error| [m]')
        values = nees(ekf, truth)
        ax_n.plot(t_err[:len(values)] - t0, values, 'C3-', lw=0.8, label='NEES (3 DoF)')
        ax_n.axhline(3.0, color='C3', ls='--', lw=1, label='expected 3')
    ax_n2 = ax_n.twinx()
    ax_n2.step(scan_t - t0, scan_n, 'C7-', where='post', lw=0.8, label='landmarks per scan')
    ax_n2.set_ylabel('landmarks per scan')
    ax_s.set_ylabel('standard deviation / error')
    ax_s.set_title('EKF covariance over time (posts east of x = '
                   f'{FEW_POSTS_EAST_OF} m removed: few in view on part of each lap)')
    ax_n.set_ylabel('NEES')
    ax_n.set_xlabel('time since start [s]')
    for ax in (ax_s, ax_n):
        ax.grid(True, alpha=0.3)
        ax.legend(loc='upper left', fontsize=8)
    ax_n2.legend(loc='upper right', fontsize=8)
    written.append(plots.save(fig, out, 'covariance.png'))
    write_report(out, 'EKF localization, open loop', result, written, notes=(
        f'Twist {CIRCLE_TWIST} held for {t_end - t0:.0f} s: a circle among the posts; the '
        f'posts east of x = {FEW_POSTS_EAST_OF} m are removed. Odometry (encoders only) '
        'drifts with the body slip; the EKF (default parameters) fuses the detected posts. '
        '`nees_mean` near 3 means an honest covariance; below 3, a pessimistic one.'))
    return result
