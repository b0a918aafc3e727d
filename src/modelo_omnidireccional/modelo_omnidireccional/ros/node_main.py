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


# rclpy raises this from the executor when a received message cannot be turned into its
# Python type (seen once under heavy load; cf. ros2/rclpy#848, ros/joint_state_publisher#117).
# The message is lost either way; the node must not be.
_UNTAKEABLE = 'to Python object'


def _spin(executor, node) -> None:
    dropped = 0
    while True:
        try:
            executor.spin()
            return
        except RuntimeError as exc:
            if _UNTAKEABLE not in str(exc):
                raise
            dropped += 1
            node.get_logger().warning(f'a received message could not be read and was dropped '
                                      f'({dropped} so far): {exc}', throttle_duration_sec=5.0)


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
        _spin(executor, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
