"""The experiments' figures (matplotlib, Agg): titles, units and legends on every one."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .report import position_errors

ELLIPSE_SIGMA = 3.0   # covariance ellipses are drawn at 3 sigma (99 % in 2-D: 98.9 %)


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def save(fig, out: Path, name: str) -> str:
    fig.savefig(Path(out) / name, dpi=110, bbox_inches='tight')
    _plt().close(fig)
    return name


def covariance_ellipse(mean_xy, cov_xy, sigma: float = ELLIPSE_SIGMA, points: int = 64):
    """(points, 2) outline of the sigma-ellipse of a 2x2 covariance."""
    values, vectors = np.linalg.eigh(np.asarray(cov_xy, dtype=float))
    angles = np.linspace(0.0, 2.0 * np.pi, points)
    circle = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.asarray(mean_xy) + sigma * circle * np.sqrt(np.maximum(values, 0.0)) @ vectors.T


def square_path(half_side: float) -> np.ndarray:
    h = half_side
    return np.array([[h, -h], [h, h], [-h, h], [-h, -h], [h, -h]])


def square_plane(out: Path, truth, odom, ekf, *, title: str, half_side: float | None,
                 t0: float, t_end: float, ellipses: int = 8, posts=None) -> str:
    """Paths in the plane, the desired square (unless half_side is None), `ellipses` EKF
    covariance ellipses evenly spread over [t0, t_end], the posts."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    if half_side is not None:
        path = square_path(half_side)
        ax.plot(path[:, 0], path[:, 1], color='0.6', lw=4, alpha=0.5, label='desired path')
    for series, label, style in ((truth, 'ground truth', 'k-'), (odom, 'odometry', 'C1--'),
                                 (ekf, 'EKF', 'C0-')):
        if series is not None and len(series):
            keep = (series.t >= t0) & (series.t <= t_end)
            ax.plot(series.pose[keep, 0], series.pose[keep, 1], style, lw=1.2, label=label)
    if ekf is not None and ekf.cov is not None and len(ekf):
        keep = np.flatnonzero((ekf.t >= t0) & (ekf.t <= t_end))
        picks = keep[np.linspace(0, len(keep) - 1, ellipses).astype(int)] if len(keep) else []
        for n, k in enumerate(picks):
            outline = covariance_ellipse(ekf.pose[k, :2], ekf.cov[k][:2, :2])
            ax.plot(outline[:, 0], outline[:, 1], 'C3-', lw=1.0,
                    label=f'EKF {ELLIPSE_SIGMA:g}-sigma ellipse' if n == 0 else None)
            ax.plot(*ekf.pose[k, :2], 'C3.', ms=4)
    if posts is not None and len(posts):
        ax.plot(posts[:, 0], posts[:, 1], 'ks', ms=4, mfc='none', label='posts')
    ax.set_aspect('equal')
    ax.set_xlabel('x in map [m]')
    ax.set_ylabel('y in map [m]')
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='center', fontsize=8)
    return save(fig, out, 'path.png')


def errors_over_time(out: Path, truth, estimates: dict, *, t0: float, title: str,
                     name: str = 'position_error.png') -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4))
    for n, (label, series) in enumerate(estimates.items()):
        if series is not None and len(series):
            t, err = position_errors(series, truth)
            keep = t >= t0
            ax.plot(t[keep] - t0, err[keep], color=f'C{n}', label=label)
    ax.set_xlabel('time since start [s]')
    ax.set_ylabel('position error [m]')
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    return save(fig, out, name)
