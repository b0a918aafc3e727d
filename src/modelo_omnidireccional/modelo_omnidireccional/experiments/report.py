"""metrics.json, plots and report.md from a run's Timeline (any bag with our frames).

`./omni report BAG -o DIR` calls `report_from_bag`; every experiment ends with it, adding the
figures of its own kind. Ground truth is optional: where its frames exist, the estimates are
compared with it in map.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..core import metrics as core_metrics
from .timeline import PoseSeries, Timeline

REPORT_TOPICS = ('/tf', '/tf_static', '/robot/ground_truth', '/robot/odometry_ekf')


def _truth_at(estimate: PoseSeries, truth: PoseSeries) -> tuple[np.ndarray, np.ndarray]:
    """(rows of estimate where the truth is known, the truth interpolated at those rows)."""
    truth_at = truth.at(estimate.t)
    ok = np.all(np.isfinite(truth_at), axis=1)
    return ok, truth_at[ok]


def position_errors(estimate: PoseSeries, truth: PoseSeries) -> tuple[np.ndarray, np.ndarray]:
    """(times, |position error| [m]) of `estimate` at its own stamps against interpolated truth."""
    ok, truth_at = _truth_at(estimate, truth)
    return estimate.t[ok], core_metrics.position_errors(estimate.pose[ok], truth_at)


def yaw_errors(estimate: PoseSeries, truth: PoseSeries) -> np.ndarray:
    ok, truth_at = _truth_at(estimate, truth)
    return core_metrics.yaw_errors(estimate.pose[ok], truth_at)


def rms(values) -> float:
    """core.metrics.rmse as a float, NaN for no values."""
    values = np.asarray(values, dtype=float)
    return float(core_metrics.rmse(values)) if values.size else float('nan')


def nees(estimate: PoseSeries, truth: PoseSeries) -> np.ndarray:
    """Normalised estimation error squared per sample of an estimate that carries covariance
    (samples whose covariance is not finite and invertible are left out)."""
    if estimate.cov is None:
        return np.array([])
    ok, truth_at = _truth_at(estimate, truth)
    values = core_metrics.nees(estimate.pose[ok], truth_at, estimate.cov[ok])
    return values[np.isfinite(values)]


def timeline_metrics(timeline: Timeline) -> dict:
    """The estimate-vs-truth figures every report gives, where the frames exist."""
    metrics: dict = {}
    truth, odom, ekf = timeline.ground_truth(), timeline.odometry(), timeline.ekf()
    metrics['frames'] = {'ground_truth': truth is not None, 'odometry': odom is not None,
                         'ekf': ekf is not None}
    if truth is None:
        return metrics
    for name, est in (('odom', odom), ('ekf', ekf)):
        if est is None or len(est) == 0:
            continue
        t, err = position_errors(est, truth)
        if not len(err):
            continue
        metrics[f'{name}_position_rmse_m'] = rms(err)
        metrics[f'{name}_position_max_m'] = float(np.max(err))
        metrics[f'{name}_final_position_error_m'] = float(err[-1])
        metrics[f'{name}_yaw_rmse_rad'] = rms(yaw_errors(est, truth))
    if ekf is not None and ekf.cov is not None:
        values = nees(ekf, truth)
        if values.size:
            metrics['nees_mean'] = float(np.mean(values))
    metrics['duration_s'] = float(truth.t[-1] - truth.t[0]) if len(truth) > 1 else 0.0
    return metrics


def plot_timeline(timeline: Timeline, out_dir: Path, title: str = '') -> list[str]:
    """Plane view and position error over time; returns the PNG file names written."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    truth, odom, ekf = timeline.ground_truth(), timeline.odometry(), timeline.ekf()
    written = []
    fig, ax = plt.subplots(figsize=(7, 7))
    for series, label, style in ((truth, 'ground truth', 'k-'), (odom, 'odometry', 'C1--'),
                                 (ekf, 'EKF', 'C0-')):
        if series is not None and len(series):
            ax.plot(series.pose[:, 0], series.pose[:, 1], style, label=label, lw=1.2)
    ax.set_aspect('equal')
    ax.set_xlabel('x in map [m]')
    ax.set_ylabel('y in map [m]')
    ax.set_title(f'{title} path in the plane'.strip())
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.savefig(out_dir / 'path.png', dpi=110, bbox_inches='tight')
    plt.close(fig)
    written.append('path.png')

    if truth is not None:
        fig, ax = plt.subplots(figsize=(9, 4))
        for series, label, color in ((odom, 'odometry', 'C1'), (ekf, 'EKF', 'C0')):
            if series is not None and len(series):
                t, err = position_errors(series, truth)
                ax.plot(t - truth.t[0], err, color=color, label=label)
        ax.set_xlabel('time [s]')
        ax.set_ylabel('position error vs ground truth [m]')
        ax.set_title(f'{title} position error'.strip())
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.savefig(out_dir / 'position_error.png', dpi=110, bbox_inches='tight')
        plt.close(fig)
        written.append('position_error.png')
    return written


def write_report(out_dir: Path, title: str, metrics: dict, plots: list[str],
                 notes: str = '') -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / 'metrics.json').write_text(json.dumps(metrics, indent=2, sort_keys=True) + '\n')
    lines = [f'# {title}', '']
    if notes:
        lines += [notes, '']
    lines += ['| metric | value |', '|---|---|']
    for key, value in sorted(metrics.items()):
        if isinstance(value, float):
            value = f'{value:.4g}'
        if not isinstance(value, (dict, list)):
            lines.append(f'| `{key}` | {value} |')
    lines.append('')
    lines += [f'![{p}]({p})' for p in plots]
    (out_dir / 'report.md').write_text('\n'.join(lines) + '\n')


def timeline_from_bag(bag) -> Timeline:
    """The Timeline of a bag's REPORT_TOPICS that it holds (a course-scene bag: /tf only).
    Messages that cannot be deserialized are skipped; the count is in `skipped`."""
    from ..offline import bags
    store = bags.typestore()
    reader = bags.open_bag(bag)
    timeline = Timeline()
    timeline.skipped = 0
    try:
        connections = [c for c in reader.connections if c.topic in REPORT_TOPICS]
        for connection, _, raw in reader.messages(connections=connections):
            try:
                msg = bags.deserialize(store, bytes(raw), connection.msgtype)
            except Exception:   # a truncated or alien message must not cost the whole report
                timeline.skipped += 1
                continue
            timeline.add(connection.topic, msg)
    finally:
        reader.close()
    return timeline


def report_from_bag(bag, out_dir) -> dict:
    """metrics.json, report.md and the plots of any bag into out_dir; returns the metrics.

    Ground truth is odom -> base_link_gt (or /robot/ground_truth), odometry odom -> base_link,
    the EKF map -> base_link_ekf (or /robot/odometry_ekf), all in map through map -> odom."""
    out_dir = Path(out_dir)
    timeline = timeline_from_bag(bag)
    metrics = timeline_metrics(timeline)
    if timeline.skipped:
        metrics['messages_skipped'] = timeline.skipped
    out_dir.mkdir(parents=True, exist_ok=True)
    plots = plot_timeline(timeline, out_dir, title=Path(bag).name)
    found = [name for name, present in metrics['frames'].items() if present]
    notes = (f'Rebuilt from the bag `{bag}`. Pose sources found: '
             f'{", ".join(found) if found else "none"}. Positions compared in map.')
    write_report(out_dir, f'Report of {Path(bag).name}', metrics, plots, notes)
    return metrics
