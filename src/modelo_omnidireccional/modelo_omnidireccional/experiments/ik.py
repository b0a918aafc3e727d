"""`ik`: a constant Twist through the odometry node's inverse kinematics (the seed's first
experiment, default (-0.5, -0.5, 0)).

The odometry node turns the Twist into four wheel speeds; when one would exceed the motor
limit the whole command is scaled (`scale`, measured here from the recorded wheel commands
against T+ of the Twist), so the robot moves in the commanded direction at the largest
feasible speed. Figures:
    rmse_vx, rmse_vy, rmse_wz            achieved body velocity (ground truth) against the
                                         feasible command scale * Twist, after the transient
                                         (TRANSIENT s); the *_all variants over the whole run
    odom_rmse_vx, ...                    odometry's velocity against the achieved one (slip
                                         that encoders cannot see), after the transient
    saturated, scale                     whether the command had to be scaled, and by what
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.kinematics import WHEEL_NAMES, MecanumGeometry, inverse_kinematics
from ..launching import SIMULATOR
from . import plots
from .report import rms, write_report
from .runner import BASE_TOPICS, LiveRun, RunSpec, read_bag, twists_of

SEED_TWIST = (-0.5, -0.5, 0.0)
TRANSIENT = 1.0      # [s] motors (50 ms lag, acceleration limit) and odometry settle well within
WHEEL_TOPICS = tuple(f'/robot/{n}_wheel/cmd_vel' for n in WHEEL_NAMES)
AXES = ('vx', 'vy', 'wz')
UNITS = ('m/s', 'm/s', 'rad/s')


def main(out: Path, args) -> dict:
    return run(out, twist=args.twist or SEED_TWIST, seed=args.seed, rtf=args.rtf, sync=args.sync,
               duration=4.0 if args.quick else 8.0)


def run(out: Path, *, twist=SEED_TWIST, seed: int = 0, rtf: float = 0.0, sync: bool = True,
        duration: float = 8.0) -> dict:
    spec = RunSpec(out_dir=out, executables=(SIMULATOR, 'omni_odometry_node'),
                   record_topics=BASE_TOPICS + WHEEL_TOPICS, duration=duration,
                   real_time_factor=rtf, sync=sync, params={'omni_sim': {'seed': seed}},
                   twist_schedule=[(0.0,) + tuple(twist)], label='ik')
    record = LiveRun(spec).execute()
    return analyse(out, record.t0, np.asarray(twist, dtype=float), duration)


def analyse(out: Path, t0: float, twist: np.ndarray, duration: float) -> dict:
    data = read_bag(out / 'bag')
    requested = inverse_kinematics(MecanumGeometry(), twist)
    wheel_t, wheels = [], []
    for topic in WHEEL_TOPICS:
        msgs = data.get(topic)
        wheel_t.append(np.array([t for t, _ in msgs]))
        wheels.append(np.array([m.data for _, m in msgs]))
    # The run starts when the first non-zero wheel command was sent (DDS decides when the
    # first Twist lands, under load up to a second after t0), the transient TRANSIENT later.
    moving = [t[np.abs(w) > 0.0] for t, w in zip(wheel_t, wheels)]
    started = [m[0] for m in moving if m.size]
    t0 = min(started) if started else t0
    # The steady command of each wheel: the median of what was sent after the transient.
    sent = np.array([np.median(w[(t - t0) >= TRANSIENT]) for t, w in zip(wheel_t, wheels)])
    scale = float(sent @ requested / (requested @ requested)) if requested.any() else 1.0
    feasible = scale * twist

    truth_t, truth_v = twists_of(data, '/robot/ground_truth')
    odom_t, odom_v = twists_of(data, '/robot/odometry')
    end = t0 + duration
    run_truth = (truth_t >= t0) & (truth_t <= end)
    steady_truth = run_truth & (truth_t - t0 >= TRANSIENT)
    steady_odom = (odom_t - t0 >= TRANSIENT) & (odom_t <= end)
    odom_on_truth = np.stack([np.interp(odom_t[steady_odom], truth_t, truth_v[:, k])
                              for k in range(3)], axis=1)
    result = {'twist': [float(v) for v in twist], 'scale': scale,
              'saturated': bool(scale < 1.0 - 1e-6),
              'wheel_speeds_requested': [float(v) for v in requested],
              'wheel_speeds_sent': [float(v) for v in sent],
              'transient_s': TRANSIENT}
    for k, axis in enumerate(AXES):
        result[f'rmse_{axis}'] = rms(truth_v[steady_truth, k] - feasible[k])
        result[f'rmse_{axis}_all'] = rms(truth_v[run_truth, k] - feasible[k])
        result[f'achieved_{axis}'] = float(np.mean(truth_v[steady_truth, k]))
        result[f'odom_rmse_{axis}'] = rms(odom_v[steady_odom, k] - odom_on_truth[:, k])

    plt = plots._plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for k, ax in enumerate(axes):
        ax.axhline(twist[k], color='0.5', ls=':', label='commanded')
        ax.axhline(feasible[k], color='C2', ls='--', label=f'feasible (scale {scale:.3f})')
        ax.plot(truth_t[run_truth] - t0, truth_v[run_truth, k], 'k-', lw=1, label='achieved')
        keep = (odom_t >= t0) & (odom_t <= end)
        ax.plot(odom_t[keep] - t0, odom_v[keep, k], 'C1.', ms=3, label='odometry')
        ax.axvspan(0, TRANSIENT, color='0.9', label='transient')
        ax.set_ylabel(f'{AXES[k]} [{UNITS[k]}]')
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[0].set_title(f'IK: body velocity for Twist {tuple(float(v) for v in twist)}')
    axes[-1].set_xlabel('time since start [s]')
    written = [plots.save(fig, out, 'velocities.png')]

    fig, ax = plt.subplots(figsize=(9, 4))
    for n, (t, w) in enumerate(zip(wheel_t, wheels)):
        keep = (t >= t0) & (t <= end)
        ax.plot(t[keep] - t0, w[keep], color=f'C{n}', label=f'{WHEEL_NAMES[n]} sent')
        ax.axhline(requested[n], color=f'C{n}', ls=':', lw=1)
    ax.set_xlabel('time since start [s]')
    ax.set_ylabel('wheel speed command [rad/s]')
    ax.set_title('IK: wheel commands (dotted: T+ of the Twist before scaling)')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    written.append(plots.save(fig, out, 'wheel_speeds.png'))

    write_report(out, 'Inverse kinematics', result, written, notes=(
        f'Twist {tuple(float(v) for v in twist)} held for {duration:g} s. '
        f'{"Saturated: the command was scaled by " + format(scale, ".3f") if result["saturated"] else "Feasible: no scaling"}. '
        '`rmse_*` compare the true body velocity with the feasible command after the '
        f'{TRANSIENT:g} s transient (`*_all`: whole run); the remainder is the body slip '
        '(x 0.98, y 0.90, yaw 1.10 and random). `odom_rmse_*` compare odometry with the truth.'))
    return result
