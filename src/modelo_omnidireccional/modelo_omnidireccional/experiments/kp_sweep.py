"""`kp-sweep`: step responses of the trajectory follower for low, medium and high gains, the
linear gains (kp_x = kp_y) and the angular gain varied separately.

The step: the follower runs on a square of half side STEP/2 with one waypoint per side (its
corners), the robot starting exactly on one corner with its heading (yaw 135 deg at
(-0.5, 0.5)), so the first goal is reached at once and the second is a step of STEP = 1 m
(along -y in map) and +90 deg of heading. The tolerances are tight (TOLERANCE_M,
TOLERANCE_RAD) so the follower holds that goal until it has converged; the node's speed
limits (0.5 m/s, 1 rad/s) stay on, as in every other run. Feedback: odometry (pose_source
odom, as in the seed's sweep), which is also what the response is measured on.

Per run (`runs` list): kp_x, kp_y, kp_theta and
    overshoot_m            how far the pose went past the goal along the step direction
    steady_state_error_m   |goal - pose| averaged over the last STEADY_WINDOW s of the step
    convergence_time_s     from the step until |goal - pose| stays within BAND_M
and the same for the heading (overshoot_rad, steady_state_error_rad, convergence_time_yaw_s).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.geometry import wrap_angle
from ..launching import SIMULATOR
from . import plots
from .report import write_report
from .runner import BASE_TOPICS, LiveRun, RunSpec, default_world, read_bag, stamp_of

STEP = 1.0                # [m] side of the square = the step
TOLERANCE_M = 0.002       # [m] position tolerance while sweeping
TOLERANCE_RAD = 0.002     # [rad]
BAND_M = 0.02             # [m] convergence band (2 % of the step)
BAND_RAD = 0.02           # [rad]
STEADY_WINDOW = 0.5       # [s]
LOW, MEDIUM, HIGH = 0.5, 1.0, 3.0   # [1/s]; MEDIUM is the seed's gain
TOPICS = BASE_TOPICS + ('/trajectory/goal', '/trajectory/waypoints_reached')


def gain_sets(quick: bool = False) -> list:
    linear = [(k, k, MEDIUM) for k in ((LOW, HIGH) if quick else (LOW, MEDIUM, HIGH))]
    angular = [] if quick else [(MEDIUM, MEDIUM, k) for k in (LOW, HIGH)]
    return linear + angular


def main(out: Path, args) -> dict:
    return run(out, seed=args.seed, rtf=args.rtf, sync=args.sync, quick=args.quick)


def start_world() -> dict:
    world = default_world()
    h = STEP / 2.0
    world['initial_pose'] = {'x': -h, 'y': h, 'yaw_deg': 135.0}
    world['description'] = 'Default world, the robot on a corner of the 1 m square (kp-sweep)'
    return world


def run(out: Path, *, seed: int = 0, rtf: float = 0.0, sync: bool = True, quick: bool = False) -> dict:
    from std_msgs.msg import Int32
    runs, series = [], []
    duration = 12.0 if quick else 18.0
    for kp_x, kp_y, kp_theta in gain_sets(quick):
        name = f'kp_{kp_x:g}_{kp_y:g}_{kp_theta:g}'
        spec = RunSpec(
            out_dir=out / name, executables=(SIMULATOR, 'omni_odometry_node',
                                             'trajectory_follower_node'),
            record_topics=TOPICS, duration=duration, real_time_factor=rtf, sync=sync, pose_source='odom',
            world=start_world(),
            params={'omni_sim': {'seed': seed},
                    'trajectory_follower': {'half_side': STEP / 2.0, 'waypoints_per_side': 1,
                                            'kp_x': kp_x, 'kp_y': kp_y, 'kp_theta': kp_theta,
                                            'position_tolerance': TOLERANCE_M,
                                            'angle_tolerance': TOLERANCE_RAD}},
            stop_when=lambda _t, latest: (latest.get('/trajectory/waypoints_reached')
                                          is not None and
                                          latest['/trajectory/waypoints_reached'].data >= 2),
            watch_topics={'/trajectory/waypoints_reached': Int32}, label=f'kp-sweep {name}')
        record = LiveRun(spec).execute()
        figures, curves = analyse_run(out / name, record.t_end)
        runs.append({'kp_x': kp_x, 'kp_y': kp_y, 'kp_theta': kp_theta, **figures})
        series.append(((kp_x, kp_y, kp_theta), curves))
    result = {'runs': runs, 'step_m': STEP, 'step_rad': float(np.pi / 2),
              'band_m': BAND_M, 'band_rad': BAND_RAD}
    written = [_plot(out, series)]
    lines = ['| kp_x | kp_y | kp_theta | overshoot [m] | steady-state error [m] | '
             'convergence [s] | yaw overshoot [rad] | yaw convergence [s] |',
             '|---|---|---|---|---|---|---|---|']
    for r in runs:
        conv = '-' if r['convergence_time_s'] is None else f'{r["convergence_time_s"]:.2f}'
        yconv = ('-' if r['convergence_time_yaw_s'] is None
                 else f'{r["convergence_time_yaw_s"]:.2f}')
        lines.append(f'| {r["kp_x"]:g} | {r["kp_y"]:g} | {r["kp_theta"]:g} | '
                     f'{r["overshoot_m"]:.4f} | {r["steady_state_error_m"]:.4f} | {conv} | '
                     f'{r["overshoot_rad"]:.4f} | {yconv} |')
    write_report(out, 'Gain sweep of the trajectory follower', result, written, notes=(
        f'A step of {STEP:g} m and 90 deg, feedback on odometry, speed limits 0.5 m/s and '
        f'1 rad/s; convergence: within {BAND_M} m ({BAND_RAD} rad) to the end of the step.'
        '\n\n' + '\n'.join(lines)))
    return result


def analyse_run(out: Path, t_end: float):
    data = read_bag(out / 'bag')
    timeline = data.timeline()
    pose = timeline.odometry()
    goals = [(stamp_of(m), m.pose) for _, m in data.get('/trajectory/goal')]
    if not goals:
        raise RuntimeError(f'{out}: the follower published no goal')
    # The start corner is reached at once, so the first goal published is the step's: the
    # step starts then, from the start pose, and ends when the next goal is published.
    t_step, g1 = goals[0]
    p0 = pose.pose[np.searchsorted(pose.t, t_step, side='right') - 1]
    later = [t for t, _ in goals[1:]]
    t_stop = min(later) if later else t_end
    keep = (pose.t >= t_step) & (pose.t <= t_stop)
    t, p = pose.t[keep] - t_step, pose.pose[keep]
    start = p0[:2]
    goal = np.array([g1.position.x, g1.position.y])
    direction = (goal - start) / np.linalg.norm(goal - start)
    along = (p[:, :2] - start) @ direction
    distance = np.linalg.norm(p[:, :2] - goal, axis=1)
    goal_yaw = _yaw(g1.orientation)
    yaw_error = wrap_angle(goal_yaw - p[:, 2])
    yaw_step = float(wrap_angle(goal_yaw - p0[2]))
    steady = t >= t[-1] - STEADY_WINDOW
    # Signed heading progress towards the goal, measured from the start heading.
    yaw_progress = yaw_step - yaw_error
    figures = {
        'overshoot_m': float(max(np.max(along) - np.linalg.norm(goal - start), 0.0)),
        'steady_state_error_m': float(np.mean(distance[steady])),
        'convergence_time_s': _settling(t, distance, BAND_M),
        'overshoot_rad': float(max(np.max(yaw_progress * np.sign(yaw_step)) - abs(yaw_step),
                                   0.0)),
        'steady_state_error_rad': float(np.mean(np.abs(yaw_error[steady]))),
        'convergence_time_yaw_s': _settling(t, np.abs(yaw_error), BAND_RAD),
        'step_duration_s': float(t[-1]),
    }
    return figures, {'t': t, 'along': along, 'distance': distance, 'yaw_error': yaw_error,
                     'yaw_progress': yaw_progress}


def _yaw(q) -> float:
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y ** 2 + q.z ** 2)))


def _settling(t, error, band):
    """Time from t[0] after which error stays within band, None if it never does."""
    outside = np.flatnonzero(error > band)
    if outside.size == 0:
        return 0.0
    if outside[-1] == error.size - 1:
        return None
    return float(t[outside[-1] + 1])


def _plot(out: Path, series) -> str:
    plt = plots._plt()
    fig, (ax_p, ax_y) = plt.subplots(2, 1, figsize=(9, 8), sharex=True)
    ax_p.axhline(STEP, color='0.4', ls='--', lw=1, label='setpoint')
    ax_y.axhline(np.pi / 2, color='0.4', ls='--', lw=1, label='setpoint')
    for n, ((kp_x, kp_y, kp_theta), c) in enumerate(series):
        label = f'kp_x=kp_y={kp_x:g}, kp_theta={kp_theta:g}'
        ax_p.plot(c['t'], c['along'], color=f'C{n}', label=label)
        ax_y.plot(c['t'], c['yaw_progress'], color=f'C{n}', label=label)
    ax_p.set_ylabel('position along the step [m]')
    ax_y.set_ylabel('heading turned [rad]')
    ax_y.set_xlabel('time since the step [s]')
    ax_p.set_title(f'Follower step responses ({STEP:g} m, 90 deg; odometry feedback)')
    for ax in (ax_p, ax_y):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return plots.save(fig, out, 'step_responses.png')
