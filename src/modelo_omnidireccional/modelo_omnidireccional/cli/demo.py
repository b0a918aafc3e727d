"""./omni demo (make demo): the main job. The square with the EKF in the loop, the simulator in
lock-step as fast as the nodes go, then the key figures and where the report is."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--out', '-o', metavar='DIR', default='results/demo',
                        help='output directory (default results/demo)')
    from .experiment import add_run_arguments
    add_run_arguments(parser, 'max')
    parser.add_argument('--seed', type=int, default=0, help="simulator's random seed (0)")
    from .view import add_view_arguments
    add_view_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from ..experiments import square
    out = Path(args.out)
    from .experiment import check_run_arguments
    check_run_arguments(args)
    pace = 'as fast as the nodes go' if args.rtf == 0 else f'at {args.rtf:g}x real time'
    mode = 'in lock-step' if args.sync else 'on wall time'
    print('omni demo: the simulator, odometry, detector, EKF and follower, each a process over '
          f'DDS; the square with the EKF in the loop, {mode}, {pace}',
          file=sys.stderr, flush=True)
    from .view import viewing
    with viewing(args):
        m = square.run(out, seed=args.seed, rtf=args.rtf, sync=args.sync, pose_source='ekf')
    lap = f'{m["lap_time_s"]:.1f} s' if m['lap_time_s'] is not None else 'not completed'
    print(f'waypoints reached      {m["waypoints_reached"]} / {m["waypoints_total"]}\n'
          f'lap time               {lap}\n'
          f'path RMSE (truth)      {m["path_rmse_m"]:.3f} m   (distance to the square)\n'
          f'EKF error (ATE RMSE)   {m["ate_rmse_m"]:.3f} m\n'
          f'odometry error (RMSE)  {m.get("odom_position_rmse_m", float("nan")):.3f} m\n'
          f'heading RMSE           {m["heading_rmse_rad"]:.3f} rad\n'
          f'report                 {out / "report.md"} (bag: {out / "bag"})')
    return 0 if m['waypoints_reached'] == m['waypoints_total'] else 1
