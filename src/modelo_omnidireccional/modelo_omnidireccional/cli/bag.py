"""./omni bag record|play: rosbag2 bags without rosbag2 (offline.recorder: rclpy moves CDR,
rosbags stores it).

record -o DIR [TOPIC ...] [--all] [--use-sim-time]
    Writes a rosbag2 (version 8) MCAP bag, which `ros2 bag info|play` and Foxglove read. Each
    topic is subscribed as soon as a publisher of it appears in the graph (polled every
    0.25 s), with the type the graph reports and a QoS compatible with its publishers
    (best effort if any publisher is, transient local when all are, so /tf_static and /posts
    arrive even when latched before the recorder started); those publishers' offered QoS go
    into the bag's metadata. The QoS is chosen when the topic first appears: a publisher that
    joins later with an incompatible QoS is not heard. Messages are written as they arrive, as received (CDR).
    Timestamp of each message: its receive time, as `ros2 bag record` does. On wall time that
    is the middleware's receive stamp (system clock); with --use-sim-time it is the recorder's
    ROS time (/clock) at the callback, as `ros2 bag record --use-sim-time`, 0 before the first
    /clock. Header stamps are untouched inside the messages.
    SIGINT and SIGTERM stop it: messages already received by the middleware are taken and
    written, then the bag is closed (index, metadata.yaml) and one summary line is printed.

play BAG [--rate R] [--topics T ...] [--clock [HZ]] [--delay S] [--wait-for-subscribers S]
    Plays a rosbag2 directory, .db3 or .mcap file with its original timing scaled by 1/R,
    publishing the stored CDR bytes. Reliable unless every recorded publisher was best effort;
    transient local (latched) when a recorded publisher was, and always for /tf_static and
    /posts. --clock publishes /clock from bag time (replacing any recorded /clock).
"""
from __future__ import annotations

import argparse
import math
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest='bag_command', metavar='record|play', required=True)
    rec = sub.add_parser('record', help='record topics to a rosbag2 MCAP bag',
                         description='Record topics to a rosbag2 (v8) MCAP bag until '
                                     'SIGINT/SIGTERM.')
    rec.add_argument('-o', '--output', required=True, metavar='DIR',
                     help='bag directory to create (must not exist)')
    rec.add_argument('topics', nargs='*', metavar='TOPIC', help='topics to record')
    rec.add_argument('-a', '--all', action='store_true', help='record every topic that appears')
    rec.add_argument('--use-sim-time', action='store_true',
                     help='stamp messages with /clock time instead of wall receive time')
    rec.set_defaults(bag_handler=record_main)

    play = sub.add_parser('play', help='play a rosbag2 bag (sqlite3 or MCAP)',
                          description='Play a rosbag2 bag (directory, .db3 or .mcap) with its '
                                      'original timing.')
    play.add_argument('bag', metavar='BAG')
    play.add_argument('-r', '--rate', type=float, default=1.0,
                      help='playback speed factor (default 1.0)')
    play.add_argument('--topics', nargs='+', metavar='TOPIC', default=None,
                      help='play only these topics')
    play.add_argument('--clock', type=float, nargs='?', const=40.0, default=None, metavar='HZ',
                      help='publish /clock from bag time at HZ (default 40 when given)')
    play.add_argument('-d', '--delay', type=float, default=0.0, metavar='S',
                      help='wall seconds to wait after creating the publishers (default 0)')
    play.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                      help='wait up to S s for every played topic to have a subscriber '
                           '(default 0: do not wait)')
    play.set_defaults(bag_handler=play_main)


def main(args: argparse.Namespace) -> int:
    return args.bag_handler(args)


def record_main(args: argparse.Namespace) -> int:
    from ..offline.bags import BagError, absolute_topic
    from ..offline.recorder import record
    from ..ros.node_main import StopSignals
    if not args.topics and not args.all:
        raise BagError('name the topics to record, or --all')
    topics = None if args.all else sorted({absolute_topic(t) for t in args.topics})
    started = time.monotonic()
    with StopSignals() as stop:
        counts = record(args.output, topics, args.use_sim_time, stop,
                        say=lambda text: print(f'omni bag record: {text}', file=sys.stderr,
                                               flush=True))
    missing = [t for t in (topics or []) if t not in counts]
    summary = ', '.join(f'{t}: {n}' for t, n in sorted(counts.items())) or 'no topic'
    print(f'omni bag record: {sum(counts.values())} messages in {time.monotonic() - started:.1f} s '
          f'to {args.output} ({summary})'
          + (f'; never published: {", ".join(missing)}' if missing else ''), flush=True)
    return 0


def play_main(args: argparse.Namespace) -> int:
    from ..offline.bags import BagError, open_bag, select_connections
    from ..offline.recorder import play
    from ..ros.node_main import StopSignals
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise BagError(f'--rate must be positive, got {args.rate!r}')
    if args.clock is not None and not (math.isfinite(args.clock) and args.clock > 0):
        raise BagError(f'--clock must be a positive rate [Hz], got {args.clock!r}')
    if args.delay < 0 or args.wait_for_subscribers < 0:
        raise BagError('--delay and --wait-for-subscribers must not be negative')
    reader = open_bag(args.bag)
    try:
        connections = select_connections(reader, args.topics)
        if args.clock is not None:
            connections = [c for c in connections if c.topic != '/clock']
        with StopSignals() as stop:
            played, topics = play(reader, connections, stop, rate=args.rate, clock=args.clock,
                                  delay=args.delay,
                                  wait_for_subscribers=args.wait_for_subscribers)
    finally:
        reader.close()
    print(f'omni bag play: {played} messages on {topics} topics'
          + (f' (stopped by {stop.name})' if stop else ''), flush=True)
    return 0
