"""A node's half of a processor (modelo_omnidireccional.nodelogic): publish a Step's outputs
on the node's publishers, then log its lines on the node's logger, throttled per key."""
from __future__ import annotations

import time

from ..nodelogic.messages import Step


class StepPublisher:
    """`publishers` maps each topic a processor may publish to the node's publisher."""

    def __init__(self, logger, publishers: dict):
        self._logger = logger
        self._publishers = publishers
        self._last_logged: dict[str, float] = {}   # throttle key -> monotonic time [s]

    def __call__(self, step: Step) -> None:
        # Outputs first: they are what the graph waits for (a wheel command at cmd_timeout),
        # and a log line can take a while (rclpy inspects the caller's frame).
        for topic, msg in step.outputs:
            self._publishers[topic].publish(msg)
        for line in step.lines:
            if self._throttled(line.key, line.throttle):
                continue
            # One call site per severity: rclpy refuses a severity change at one call site.
            if line.level == 'debug':
                self._logger.debug(line.text)
            elif line.level == 'info':
                self._logger.info(line.text)
            elif line.level == 'warn':
                self._logger.warning(line.text)
            else:
                self._logger.error(line.text)

    def _throttled(self, key: str, seconds: float) -> bool:
        """rclpy's throttle (the first line logged, then none until `seconds` have passed),
        kept here per key: rclpy keys it by call site, and here one site logs every line."""
        if seconds <= 0.0:
            return False
        now = time.monotonic()
        last = self._last_logged.get(key)
        if last is not None and now < last + seconds:
            return True
        self._last_logged[key] = now
        return False
