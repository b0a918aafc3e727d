"""./omni experiment NAME [--out DIR] [--seed N] [--rtf X] [...]: one of the course's
experiments with the real nodes and the simulator; writes DIR/bag (MCAP), DIR/metrics.json,
DIR/report.md and PNG plots. Names: see EXPERIMENTS."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

# name -> (module under experiments/, one line)
EXPERIMENTS = {
    'ik': ('ik', 'constant Twist: commanded vs achieved vs odometry velocities, wheel speeds'),
    'odometry': ('odometry', 'pure x, pure y, pure rotation, combined: odometry vs truth'),
    'kp-sweep': ('kp_sweep', 'linear and angular gains low/medium/high: step responses'),
    'ekf': ('ekf', 'constant twists, no controller: odometry vs EKF vs truth, covariance'),
    'square': ('square', 'the whole system on the square, --pose-source odom|ekf'),
    'faults': ('faults', 'the square with the EKF under injected faults, one per scenario'),
    'relocalization': ('relocalization', 'in process: global localization from random poses, '
                       'kidnaps, the symmetric world (many seeded trials)'),
    'robustness': ('robustness', 'in process: the localizer per sensor (LiDAR, 360 LiDAR, '
                   'camera-like landmarks), layout, motion and map error, over seeds, against '
                   'a known-correspondence oracle; global starts'),
}


def real_time_factor(text: str) -> float:
    """--rtf X: simulated seconds per wall second, or 'max' (0.0): as fast as the nodes go.
    Only the form is checked here; the value where it is used, with the reason."""
    if text.strip().lower() == 'max':
        return 0.0
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'max', got {text!r}") from None


def add_run_arguments(parser: argparse.ArgumentParser, default_rtf: str) -> None:
    """--rtf and --no-sync, shared by the commands that start the simulator."""
    parser.add_argument('--rtf', type=real_time_factor, default=real_time_factor(default_rtf),
                        metavar='X|max',
                        help='real-time factor of the simulator: at most X simulated seconds '
                             "per wall second, or 'max', as fast as the nodes answer (lock-step "
                             f'only; default {default_rtf})')
    parser.add_argument('--no-sync', dest='sync', action='store_false',
                        help='run the simulator on wall time instead of lock-step: it then '
                             'does not wait for the nodes, and a busy machine changes the run')


def check_run_arguments(args) -> None:
    from ..core.errors import OmniError
    if not (math.isfinite(args.rtf) and args.rtf >= 0) or (args.rtf == 0 and not args.sync):
        raise OmniError(f'--rtf must be positive, or max in lock-step; got {args.rtf:g}'
                        + (' with --no-sync' if not args.sync else ''))


def _twist(text: str) -> tuple:
    try:
        values = tuple(float(v) for v in text.split(','))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f'expected vx,vy,wz (three numbers), got {text!r}')
    return values


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f'expected a whole number >= 1, got {text!r}')
    return value


def _seed_range(text: str) -> tuple:
    """A-B (or one seed A): the seeds A..B inclusive."""
    first, _, last = text.partition('-')
    try:
        low, high = int(first), int(last or first)
    except ValueError:
        low, high = -1, -1
    if low < 0 or high < low:
        raise argparse.ArgumentTypeError(f'expected seeds A-B with 0 <= A <= B, got {text!r}')
    return tuple(range(low, high + 1))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('name', choices=sorted(EXPERIMENTS), metavar='NAME',
                        help='; '.join(f'{k}: {v[1]}' for k, v in EXPERIMENTS.items()))
    parser.add_argument('--out', '-o', metavar='DIR', default=None,
                        help='output directory (default: results/NAME)')
    parser.add_argument('--seed', type=int, default=0, help="simulator's random seed (0)")
    add_run_arguments(parser, 'max')
    parser.add_argument('--pose-source', choices=('odom', 'ekf'), default='ekf',
                        help='square: the pose the follower closes its loop on (ekf)')
    parser.add_argument('--twist', type=_twist, default=None, metavar='VX,VY,WZ',
                        help='ik: the constant command [m/s, m/s, rad/s] (the seed\'s '
                             '-0.5,-0.5,0)')
    parser.add_argument('--trials', type=_positive_int, default=None, metavar='N',
                        help='relocalization: global trials (200; kidnap trials scale with it); '
                             'robustness: global-start trials per layout and sensor (10)')
    parser.add_argument('--seeds', type=_seed_range, default=None, metavar='A-B',
                        help='faults, robustness: run every scenario or cell for each seed A..B '
                             '(instead of --seed)')
    parser.add_argument('--quick', action='store_true',
                        help='a shorter form of the experiment (what the tests run)')
    parser.add_argument('--robots', type=int, default=1, metavar='N',
                        help='square: 2 runs two robots in one world, r1 on the 4 m square and '
                             'r2 on the 2 m square inside it, each with its nodes in its '
                             'namespace; DIR/r1 and DIR/r2 hold each one\'s metrics.json (1)')
    parser.add_argument('--resume', action='store_true',
                        help='robustness: keep the runs an earlier, stopped run of the same '
                             'code wrote to DIR/runs.jsonl and make only the others (without '
                             'it the file is started afresh)')
    from .view import add_view_arguments
    add_view_arguments(parser)


def main(args: argparse.Namespace) -> int:
    import importlib

    from ..core.errors import OmniError

    check_run_arguments(args)
    if args.robots != 1 and args.name != 'square':
        raise OmniError(f'--robots is for the square experiment, not {args.name}')
    if args.robots not in (1, 2):
        raise OmniError(f'--robots must be 1 or 2, got {args.robots}')
    module = importlib.import_module(f'..experiments.{EXPERIMENTS[args.name][0]}', __package__)
    out = Path(args.out or Path('results') / args.name)
    out.mkdir(parents=True, exist_ok=True)
    from .view import viewing
    with viewing(args):
        metrics = module.main(out, args)
    print(json.dumps(summary(metrics), indent=2))
    print(f'omni experiment {args.name}: report {out / "report.md"}', file=sys.stderr)
    return 0


def summary(metrics: dict) -> dict:
    """The top-level figures (lists and nested tables stay in metrics.json)."""
    return {k: v for k, v in metrics.items() if not isinstance(v, (list, dict))} or metrics
