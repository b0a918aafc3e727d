"""Node-level fixtures: a private rclpy context per test, an executor, bounded waits."""
from __future__ import annotations

import time
from typing import Callable

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

DEFAULT_TIMEOUT = 10.0  # [s] upper bound of every wait; a passing test returns far sooner


class Harness:
    """Spins an executor until a condition holds or a deadline passes (never a bare sleep)."""

    def __init__(self, context: Context):
        self.context = context
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes = []

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, condition: Callable[[], bool], timeout: float = DEFAULT_TIMEOUT) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def spin_for_messages(self, received: list, count: int, timeout: float = DEFAULT_TIMEOUT):
        assert self.spin_until(lambda: len(received) >= count, timeout), \
            f'expected {count} messages, got {len(received)} within {timeout} s'

    def close(self):
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()


@pytest.fixture
def ros(ros_domain_id):
    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    harness = Harness(context)
    try:
        yield harness
    finally:
        harness.close()
        rclpy.shutdown(context=context)
