"""./omni report BAG -o DIR: metrics.json, report.md and plots from any bag.

Bags with our topics, and bags that hold only /tf (course-scene recordings: odom -> base_link,
map -> base_link_ekf, map -> odom, odom -> base_link_gt). Where the frames exist,
odom_position_rmse_m and ekf_position_rmse_m are the position errors against ground truth in
map."""
from __future__ import annotations

import argparse

KEY_FIGURES = ('odom_position_rmse_m', 'ekf_position_rmse_m', 'ekf_yaw_rmse_rad', 'nees_mean',
               'duration_s')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', metavar='BAG', help='rosbag2 directory, .db3 or .mcap file')
    parser.add_argument('-o', '--output', required=True, metavar='DIR',
                        help='directory for metrics.json, report.md and the PNG plots')


def main(args: argparse.Namespace) -> int:
    from ..experiments.report import report_from_bag
    metrics = report_from_bag(args.bag, args.output)
    frames = metrics.get('frames', {})
    print('omni report: frames: ' + ', '.join(f'{name} {"yes" if present else "no"}'
                                              for name, present in frames.items()))
    figures = [f'{key} {metrics[key]:.4g}' for key in KEY_FIGURES if key in metrics]
    if figures:
        print('omni report: ' + ', '.join(figures))
    elif not frames.get('ground_truth'):
        print('omni report: no ground truth (odom -> base_link_gt or /robot/ground_truth): '
              'no error figures')
    print(f'omni report: wrote {args.output}/metrics.json and report.md')
    return 0
