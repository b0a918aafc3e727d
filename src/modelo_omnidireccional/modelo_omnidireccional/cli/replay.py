"""./omni replay BAG --nodes odometry[,detector,ekf] -o OUT [--params FILE]

Re-processes a recorded rosbag2 bag (sqlite3 or MCAP, e.g. a course-scene recording) offline
through the chosen nodes' logic, in log-time order and as fast as the machine allows, and
writes the MCAP bag OUT: the recorded messages, minus what the replayed nodes produce, plus
their new outputs (see modelo_omnidireccional/replay.py)."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', metavar='BAG', help='rosbag2 directory, .db3 or .mcap file')
    parser.add_argument('--nodes', required=True, metavar='odometry[,detector,ekf]',
                        help='comma-separated nodes to replay (odometry, detector, ekf)')
    parser.add_argument('-o', '--output', required=True, metavar='OUT',
                        help='MCAP bag directory to create (must not exist)')
    parser.add_argument('--params', metavar='FILE', default=None,
                        help='ROS 2 parameters file applied after the nodes\' config/*.yaml '
                             '(node_name: ros__parameters: ..., or /**: for all)')


def main(args: argparse.Namespace) -> int:
    from ..offline.replay import replay_bag
    result = replay_bag(args.bag, args.output, args.nodes, args.params)
    for line in result.summary_lines():
        print(f'omni replay: {line}')
    return 0
