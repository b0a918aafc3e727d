"""./omni SUBCOMMAND: the project's tools in this environment (`run` and `exec` are in ./omni)."""
from __future__ import annotations

import argparse
import sys

from ..core.errors import OmniError

# name -> (module under cli/, one-line help); each module offers add_arguments(parser), main(args).
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    'up': ('up', 'start the simulator and the four nodes, each its own process (as the launch file)'),
    'demo': ('demo', 'the main job: the square with the EKF in the loop, figures and report'),
    'experiment': ('experiment', 'run one of the course experiments (real nodes, bag, report)'),
    'bag': ('bag', 'record topics to a rosbag2 MCAP bag, or play a rosbag2 bag (sqlite3 or MCAP)'),
    'replay': ('replay', 're-process a recorded bag offline through the odometry, detector and/or EKF logic'),
    'report': ('report', 'metrics.json, report.md and plots from any bag (course-scene /tf-only bags too)'),
    'view': ('view', 'watch the live topics or a bag in Foxglove (WebSocket) or in rerun'),
    'bench': ('bench', 'measure the speed of the core and of the node graph against their goals'),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='./omni',
        description='modelo_omnidireccional tools. Also: ./omni run EXECUTABLE [--ros-args ...] '
                    'starts a node; ./omni exec CMD runs CMD inside the environment.')
    sub = parser.add_subparsers(dest='command', metavar='SUBCOMMAND')
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        module = __import__(f'{__package__}.{module_name}', fromlist=['main'])
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(handler=module.main)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, 'handler', None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except OmniError as exc:
        print(f'omni {args.command}: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
