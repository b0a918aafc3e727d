"""./omni up: the simulator and the four nodes, each its own process over DDS, as
`ros2 launch modelo_omnidireccional omni_ekf.launch.py` starts them on a full ROS 2 install.

Each child gets `--ros-args --params-file <its config/*.yaml> [--params-file FILE]
[-p use_sim_time:=true|false] [-p pose_source:=...] [-p real_time_factor:=X]
[-p frame_prefix:=PREFIX/] [-r __ns:=/NS]`, the simulator also `-p sync:=true
-p sync_participants:=N` (lock-step with the N nodes started here, whatever their names;
--no-sync: wall time); its output is prefixed with its name. --namespace NS puts every node in
NS (topics relative to it; /tf, /tf_static, /clock stay global) and, unless --frame-prefix
says otherwise, prefixes the robot's frames with NS/. --robots 2 runs two robots in the one
simulator, robot k's nodes in NS/rk with frames PREFIX + rk/. Ctrl-C or SIGTERM stops every child (SIGINT, then SIGTERM, then SIGKILL after
bounded waits; a second Ctrl-C skips the waits). When a child exits on its own the others are
stopped too. Exit status 0 when every node ran until asked to stop and stopped cleanly, 1
otherwise (a node crashed, died early or had to be killed). Arguments that cannot run are
refused in one line before anything starts, by the checks the launch file uses too
(launching.CHECKS).
"""
from __future__ import annotations

import argparse
import sys

POSE_SOURCES = ('odom', 'ekf')   # as launching.POSE_SOURCES; kept here so --help stays light
MAP_TO_ODOM = ('static', 'ekf')  # as launching.MAP_TO_ODOM


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--pose-source', choices=POSE_SOURCES, default=None,
                        help='pose the trajectory follower closes its loop on (default: the '
                             "parameters files', odom)")
    parser.add_argument('--map-to-odom', choices=MAP_TO_ODOM, default='static',
                        help='who publishes map -> odom: static (default), the start pose from '
                             'the simulator, as the course scene does (base_link is the '
                             'drifting odometry); ekf, the EKF (REP 105: base_link and the laser '
                             'where the filter says, in any viewer)')
    from .experiment import real_time_factor
    parser.add_argument('--rtf', type=real_time_factor, default=None, metavar='X|max',
                        help="simulator's real-time factor: at most X simulated seconds per "
                             "wall second, or 'max', as fast as the nodes answer (lock-step "
                             'only; default: its parameters, 1.0)')
    parser.add_argument('--no-sync', dest='sync', action='store_false',
                        help='simulator on wall time instead of lock-step (it then does not '
                             'wait for the nodes)')
    parser.add_argument('--params', metavar='FILE', default=None,
                        help='extra ROS 2 parameters file applied to every node after its '
                             'defaults (node_name: ros__parameters: ..., or /**: for all)')
    parser.add_argument('--no-sim', action='store_true',
                        help='do not start the simulator (the course scene or a robot provides '
                             'its topics); nodes then run on wall time unless --sim-time')
    parser.add_argument('--sim-time', dest='use_sim_time', action=argparse.BooleanOptionalAction,
                        default=None,
                        help='nodes on /clock (use_sim_time); default: with the simulator yes, '
                             'without it no. The course scene publishes /clock: --no-sim '
                             '--sim-time')
    parser.add_argument('--namespace', default='/', metavar='NS',
                        help='namespace of every node and of its topics, e.g. r2 (default: the '
                             'root: the course names)')
    parser.add_argument('--frame-prefix', default=None, metavar='PREFIX/',
                        help="prefix of every robot frame but map, e.g. r2/ (default: the "
                             "namespace's, none at the root; '' for none)")
    parser.add_argument('--robots', type=int, default=1, metavar='N',
                        help='robots in one simulated world: 1 (default), or 2: r1 laps the '
                             '4 m square and r2 the 2 m square inside it, each robot\'s nodes in '
                             'its namespace (NS/r1, NS/r2) with its frames prefixed (r1/, r2/), '
                             "each one's LiDAR seeing the other's body")
    from .view import add_view_arguments
    add_view_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from ..launching import NodeSet, supervise, system_specs
    from ..ros.node_main import StopSignals

    specs = system_specs(use_sim=not args.no_sim, pose_source=args.pose_source,
                         real_time_factor=args.rtf, params_file=args.params, sync=args.sync,
                         use_sim_time=args.use_sim_time, map_to_odom=args.map_to_odom,
                         namespace=args.namespace, frame_prefix=args.frame_prefix,
                         robots=args.robots)
    from .view import viewing
    nodes = NodeSet(specs)
    with StopSignals(lambda _name, count: nodes.hurry() if count > 1 else None) as stop, \
            viewing(args):
        supervise(nodes, stop, lambda text: print(f'omni up: {text}', file=sys.stderr,
                                                  flush=True))
    failures = nodes.failures()
    for line in failures:
        print(f'omni up: {line}', file=sys.stderr)
    if not failures:
        print('omni up: every node stopped cleanly', file=sys.stderr)
    return 1 if failures else 0
