"""./omni view [BAG] [--rate R] [--loop] [--host H] [--port P] [--rerun]: watch a run.

Without BAG: a Foxglove WebSocket server (subprotocol foxglove.sdk.v1) relaying the live DDS
topics of the ROS domain, each a channel with its ros2msg schema and the CDR bytes rclpy
received; open it in Foxglove (Open connection, Foxglove WebSocket, ws://HOST:PORT) with the
layout config/omni_view.foxglove.json. With BAG: the same server streams a rosbag2 bag (MCAP or
sqlite3) at its own timing, with a playback bar. --rerun: the same scene in rerun's web viewer,
served locally (an optional extra: make setup-viewer). Ctrl-C stops it.
"""
from __future__ import annotations

import argparse
import math
import sys


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f'expected a port number 0..65535, got {text!r}')
    return port


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..viewer.server import DEFAULT_HOST, DEFAULT_PORT
    parser.add_argument('bag', nargs='?', metavar='BAG', default=None,
                        help='stream this rosbag2 bag (directory, .mcap or .db3) instead of '
                             'the live topics')
    parser.add_argument('-r', '--rate', type=float, default=1.0,
                        help='BAG: playback speed factor (default 1.0)')
    parser.add_argument('--loop', action='store_true', help='BAG: start again at the end')
    parser.add_argument('--host', default=DEFAULT_HOST,
                        help=f'address to listen on (default {DEFAULT_HOST}: this machine only)')
    parser.add_argument('--port', type=_port, default=None,
                        help=f'port to listen on (default {DEFAULT_PORT}; 0: any free port; '
                             '--rerun: the web page, default 9090)')
    parser.add_argument('--rerun', action='store_true',
                        help="log the scene to rerun's web viewer served on this machine "
                             'instead (optional extra: make setup-viewer)')


def main(args: argparse.Namespace) -> int:
    from ..ros.node_main import StopSignals
    from ..viewer.server import DEFAULT_PORT, ViewerError

    def say(text: str) -> None:
        print(f'omni view: {text}', file=sys.stderr, flush=True)

    if not (math.isfinite(args.rate) and args.rate > 0):
        raise ViewerError(f'--rate must be positive, got {args.rate!r}')
    if args.rerun:
        from ..viewer import rerun_view
        rerun_view.require()
        with StopSignals() as stop:
            rerun_view.run(args.host, args.port, stop, bag=args.bag, rate=args.rate, say=say)
        return 0
    port = DEFAULT_PORT if args.port is None else args.port
    with StopSignals() as stop:
        if args.bag is not None:
            from ..viewer import bagstream
            played = bagstream.run(args.bag, args.host, port, stop, rate=args.rate,
                                   loop=args.loop, say=say)
            say(f'stopped ({played} messages streamed)')
        else:
            from ..viewer import relay
            relay.run(args.host, port, stop, say=say)
            say('stopped')
    return 0


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    """--view and --view-port, for the commands that run the system."""
    from ..viewer.server import DEFAULT_PORT
    parser.add_argument('--view', action='store_true',
                        help='also run the live viewer (./omni view: a Foxglove WebSocket '
                             'server on 127.0.0.1) while the system runs')
    parser.add_argument('--view-port', type=_port, default=DEFAULT_PORT, metavar='PORT',
                        help=f'--view: its port (default {DEFAULT_PORT})')


def viewing(args: argparse.Namespace):
    """The viewer process around a run when --view was given (a no-op otherwise)."""
    from ..viewer.launch import attached
    if args.view:
        print(f'omni: live viewer on ws://127.0.0.1:{args.view_port} (Foxglove: Open '
              'connection, Foxglove WebSocket)', file=sys.stderr, flush=True)
    return attached(args.view, port=args.view_port)
