"""The one `main()` every node executable shares: init, spin, and clean exits.

A node whose parameters are invalid at start-up stops with one line naming the parameter and
the reason, and exit status 2; Ctrl-C and SIGTERM end it cleanly with status 0."""
from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from .params import ParameterError


def run(node_factory: Callable[[], Node], name: str, args=None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = node_factory()
        except ParameterError as exc:
            print(f'{name}: invalid parameter: {exc}', file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
