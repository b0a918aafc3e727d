"""`odometry`: pure x, pure y, pure rotation and a combined motion, each from the start pose
with the simulator's default slip; odometry (encoders only) against the ground truth.

Per motion (`motions.<name>`):
    final_position_error_m   |odometry - truth| in map at the end of the motion
    final_yaw_error_rad      wrap(odometry yaw - true yaw) at the end
    path_length_m            length of the true path, sampled every 0.5 s (rotation: ~0 m;
                             see path_angle_rad)
The error grows with the distance rolled: the body slips (x 0.98, y 0.90, yaw 1.10 of what
the wheels say, plus random slip), which encoders cannot see. That drift is what the EKF
removes (`ekf`, `square`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.geometry import wrap_angle
from ..launching import SIMULATOR
from . import plots
from .report import position_errors, write_report, yaw_errors
from .runner import BASE_TOPICS, LiveRun, RunSpec, read_bag

# name -> (vx [m/s], vy [m/s], wz [rad/s], duration [s])
MOTIONS = {
    'pure_x': (0.2, 0.0, 0.0, 10.0),
    'pure_y': (0.0, 0.2, 0.0, 10.0),
    'rotation': (0.0, 0.0, 0.5, 4.0 * np.pi),      # one turn, as the wheels count it
    'combined': (0.15, 0.10, 0.2, 15.0),
}


PATH_SAMPLE = 0.5                           # [s]
PATH_STRIDE = int(round(PATH_SAMPLE * 50))  # ground truth is published at 50 Hz


def main(out: Path, args) -> dict:
    return run(out, seed=args.seed, rtf=args.rtf, sync=args.sync, time_scale=0.4 if args.quick else 1.0)


def run(out: Path, *, seed: int = 0, rtf: float = 0.0, sync: bool = True, time_scale: float = 1.0) -> dict:
    motions = {}
    for name, (vx, vy, wz, duration) in MOTIONS.items():
        duration *= time_scale
        spec = RunSpec(out_dir=out / name, executables=(SIMULATOR, 'omni_odometry_node'),
                       record_topics=BASE_TOPICS, duration=duration, real_time_factor=rtf, sync=sync,
                       params={'omni_sim': {'seed': seed}},
                       twist_schedule=[(0.0, vx, vy, wz)], label=f'odometry {name}')
        record = LiveRun(spec).execute()
        motions[name] = analyse_motion(out / name, record.t0, record.t_end, (vx, vy, wz),
                                       duration)
    result = {'motions': {n: m['figures'] for n, m in motions.items()}}
    written = [_plane(out, motions), _errors(out, motions)]
    lines = ['| motion | Twist | duration [s] | path [m] | final position error [m] | '
             'final yaw error [rad] |', '|---|---|---|---|---|---|']
    for name, m in motions.items():
        f = m['figures']
        lines.append(f'| {name} | {m["twist"]} | {f["duration_s"]:.1f} | '
                     f'{f["path_length_m"]:.3f} | {f["final_position_error_m"]:.4f} | '
                     f'{f["final_yaw_error_rad"]:.4f} |')
    write_report(out, 'Odometry against ground truth', result, written, notes=(
        'Each motion starts from the start pose (-2, 2, 90 deg) with a fresh simulator and '
        'odometry node; the Twist is held for the duration.\n\n' + '\n'.join(lines)))
    return result


def analyse_motion(out: Path, t0: float, t_end: float, twist, duration: float) -> dict:
    data = read_bag(out / 'bag')
    timeline = data.timeline()
    truth, odom = timeline.ground_truth(), timeline.odometry()
    # The last odometry sample the ground truth covers (truth is interpolated at its stamp).
    keep = (odom.t >= t0) & (odom.t <= min(t_end, truth.t[-1]))
    last = np.flatnonzero(keep)[-1]
    truth_end = truth.at([odom.t[last]])[0]
    gt = truth.pose[(truth.t >= t0) & (truth.t <= t_end)]
    figures = {
        'final_position_error_m': float(np.hypot(*(odom.pose[last, :2] - truth_end[:2]))),
        'final_yaw_error_rad': float(wrap_angle(odom.pose[last, 2] - truth_end[2])),
        # Sampled every PATH_SAMPLE s: the random slip's 50 Hz jitter is not distance travelled.
        'path_length_m': _length(gt[np.r_[0:len(gt):PATH_STRIDE, len(gt) - 1]]),
        'path_angle_rad': float(np.sum(np.abs(np.diff(np.unwrap(gt[:, 2]))))),
        # What the encoders say, over the same span: the ratio to the truth is the slip.
        'odometry_path_length_m': _length(odom.pose[keep]),
        'odometry_path_angle_rad': float(np.sum(np.abs(np.diff(np.unwrap(odom.pose[keep, 2]))))),
        'duration_s': float(duration),
    }
    return {'figures': figures, 'truth': truth, 'odom': odom, 't0': t0, 't_end': t_end,
            'twist': tuple(float(v) for v in twist)}


def _length(poses) -> float:
    return float(np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T)))


def _plane(out: Path, motions: dict) -> str:
    plt = plots._plt()
    fig, axes = plt.subplots(2, 2, figsize=(10, 10))
    for ax, (name, m) in zip(axes.flat, motions.items()):
        for series, label, style in ((m['truth'], 'ground truth', 'k-'),
                                     (m['odom'], 'odometry', 'C1--')):
            keep = (series.t >= m['t0']) & (series.t <= m['t_end'])
            ax.plot(series.pose[keep, 0], series.pose[keep, 1], style, label=label)
            end = np.flatnonzero(keep)[-1]
            x, y, yaw = series.pose[end]
            ax.arrow(x, y, 0.15 * np.cos(yaw), 0.15 * np.sin(yaw), color=style[:-2] or 'k',
                     width=0.005, head_width=0.04)
        ax.set_aspect('equal', adjustable='datalim')
        ax.set_title(f'{name}: Twist {m["twist"]}')
        ax.set_xlabel('x in map [m]')
        ax.set_ylabel('y in map [m]')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle('Odometry vs ground truth in the plane (arrows: final heading)')
    return plots.save(fig, out, 'path.png')


def _errors(out: Path, motions: dict) -> str:
    plt = plots._plt()
    fig, (ax_p, ax_y) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for n, (name, m) in enumerate(motions.items()):
        t, err = position_errors(m['odom'], m['truth'])
        keep = (t >= m['t0']) & (t <= m['t_end'])
        ax_p.plot(t[keep] - m['t0'], err[keep], color=f'C{n}', label=name)
        yaw = yaw_errors(m['odom'], m['truth'])
        ax_y.plot(t[keep] - m['t0'], yaw[keep], color=f'C{n}', label=name)
    ax_p.set_ylabel('position error [m]')
    ax_y.set_ylabel('yaw error [rad]')
    ax_y.set_xlabel('time since start [s]')
    ax_p.set_title('Odometry error against ground truth')
    for ax in (ax_p, ax_y):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return plots.save(fig, out, 'errors.png')
