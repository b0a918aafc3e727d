"""python -m modelo_omnidireccional.nodelogic [--check] [DIR]: write each node's
config/<node>.yaml from its parameter table (DIR default: the source tree's config/, found
from OMNI_ROOT as ./omni sets it); --check only says which files differ (exit status 1)."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from . import detector, ekf, follower, odometry, sim
from .params import render_yaml

TITLES = {
    sim: "omni_sim_node: the built-in stand-in for the course's CoppeliaSim scene; the world "
         "(posts, walls, motors, slip, LiDAR, faults) is in the world file, worlds/*.yaml.",
    odometry: 'omni_odometry_node: Twist -> wheel commands, encoder ticks -> odometry (the '
              "seed's platform).",
    detector: "laser_detector_node: LiDAR scans -> posts as range/bearing (the seed's values).",
    ekf: 'ekf_node: the landmark EKF (core.ekf.EkfConfig\'s defaults, the improved filter; '
         "preset: seed gives the seed's filter).",
    follower: 'trajectory_follower_node: the square of waypoints, per-axis P control.',
}


def rendered() -> dict:
    """config file name -> its text, for every node."""
    return {module.CONFIG_FILE: render_yaml(module.NODE_NAME, module.PARAMS, title)
            for module, title in TITLES.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='python -m modelo_omnidireccional.nodelogic',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--check', action='store_true')
    parser.add_argument('dir', nargs='?', default=None)
    args = parser.parse_args(argv)
    root = os.environ.get('OMNI_ROOT')
    if args.dir is None and not root:
        parser.error('give DIR (OMNI_ROOT is not set: run through ./omni exec)')
    folder = Path(args.dir) if args.dir else Path(root) / 'src' / 'modelo_omnidireccional' / \
        'config'
    stale = []
    for name, text in rendered().items():
        path = folder / name
        if path.is_file() and path.read_text(encoding='utf-8') == text:
            continue
        stale.append(name)
        if not args.check:
            path.write_text(text, encoding='utf-8')
    verb = 'differ from their tables' if args.check else 'written'
    print(f'{len(stale)} of {len(TITLES)} files {verb}' + (f': {", ".join(stale)}' if stale
                                                            else ''), file=sys.stderr)
    return 1 if (args.check and stale) else 0


if __name__ == '__main__':
    sys.exit(main())
