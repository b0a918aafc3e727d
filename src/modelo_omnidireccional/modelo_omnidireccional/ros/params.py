"""A node's parameter table (nodelogic: `Param` specs and `build_config`) declared on its
rclpy node, described and validated.

Each spec becomes a declared parameter with its description and range; every value, at
start-up or from `ros2 param set`, is judged by nodelogic.params.checked_value and then by the
node's `build_config`, so a value the core would refuse is rejected with the core's reason,
and a bad value at start-up stops the node with that reason (see `ParameterError`).
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core.errors import ConfigError, OmniError
from ..nodelogic.params import Param, checked_value


class ParameterError(OmniError):
    """A parameter given at start-up is invalid; the node cannot run."""


def descriptor(spec: Param) -> ParameterDescriptor:
    """The rclpy descriptor of a spec: its text, read-only flag and numeric range."""
    d = ParameterDescriptor(description=spec.text, read_only=spec.read_only,
                            dynamic_typing=bool(spec.aliases))
    if spec.range is not None:
        lo, hi = spec.range
        if isinstance(spec.default, bool):
            pass
        elif isinstance(spec.default, int):
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        elif isinstance(spec.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    return d


class DeclaredParameters:
    """Declares `specs` on `node`, builds the config with `build`, and re-validates on change.

    `on_change(config, changed_names)` is called after an accepted change (post-set), so the node
    applies the new configuration only once it is known to be valid."""

    def __init__(self, node: Node, specs: Sequence[Param],
                 build: Callable[[dict[str, Any]], Any],
                 on_change: Callable[[Any, set[str]], None] | None = None):
        self._node = node
        self._specs = {s.name: s for s in specs}
        self._build = build
        self._on_change = on_change
        self.values: dict[str, Any] = {}
        for spec in specs:
            try:
                param = node.declare_parameter(spec.name, spec.default, descriptor(spec))
            except Exception as exc:  # rclpy raises several types for out-of-range / wrong type
                raise ParameterError(f'parameter {spec.name}: {_one_line(exc)}') from None
            try:
                self.values[spec.name] = checked_value(spec, param.value)
            except ConfigError as exc:
                raise ParameterError(str(exc)) from None
        try:
            self.config = build(dict(self.values))
        except ConfigError as exc:
            raise ParameterError(str(exc)) from None
        self._pending: dict[str, Any] | None = None
        node.add_on_set_parameters_callback(self._validate)
        node.add_post_set_parameters_callback(self._apply)

    def _validate(self, params: list[Parameter]) -> SetParametersResult:
        proposed = dict(self.values)
        for p in params:
            if p.name not in self._specs:
                continue  # use_sim_time and other rclpy-owned parameters
            try:
                proposed[p.name] = checked_value(self._specs[p.name], p.value)
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        try:
            config = self._build(dict(proposed))
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._pending = (proposed, config)
        return SetParametersResult(successful=True)

    def _apply(self, params: list[Parameter]) -> None:
        if self._pending is None:
            return
        proposed, config = self._pending
        self._pending = None
        changed = {name for name in proposed if proposed[name] != self.values.get(name)}
        self.values, self.config = proposed, config
        if changed and self._on_change is not None:
            self._on_change(config, changed)


def _one_line(exc: BaseException) -> str:
    text = ' '.join(str(exc).split())
    return text or type(exc).__name__
