"""Declared, described and validated ROS parameters, shared by every node.

A node lists its parameters once as `Param` specs and gives a function that builds its core
configuration (a validated dataclass) from their values. The same function then guards every
change: `ros2 param set` of a value the core would refuse is rejected with the core's reason,
and a bad value at start-up stops the node with that reason (see `ParameterError`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core.errors import ConfigError, OmniError


class ParameterError(OmniError):
    """A parameter given at start-up is invalid; the node cannot run."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    range: tuple[float, float] | None = None   # inclusive bounds, enforced by rclpy too
    read_only: bool = False                     # geometry: fixed for the node's lifetime
    choices: Sequence[str] = ()                 # for string parameters
    # Words that stand for a value ('max' for a real-time factor of 0): the parameter then
    # also takes a string (dynamic typing), and the word is read as its value.
    aliases: Mapping[str, Any] | None = None

    def descriptor(self) -> ParameterDescriptor:
        text = self.description
        if self.choices:
            text += f" (one of: {', '.join(self.choices)})"
        if self.aliases:
            text += ' (or ' + ', '.join(f"'{word}' for {value!r}"
                                         for word, value in self.aliases.items()) + ')'
        d = ParameterDescriptor(description=text, read_only=self.read_only,
                                dynamic_typing=bool(self.aliases))
        if self.range is not None:
            lo, hi = self.range
            if isinstance(self.default, bool):
                pass
            elif isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            elif isinstance(self.default, float):
                d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                             to_value=float(hi), step=0.0)]
        return d


def _value_of(spec: Param, value: Any) -> Any:
    """The value a given parameter value stands for: aliases resolved, ints widened to float
    where the default is a float."""
    if spec.aliases and isinstance(value, str):
        if value not in spec.aliases:
            raise ConfigError(f"{spec.name} must be a {type(spec.default).__name__} or one of "
                              f"{', '.join(spec.aliases)}, got {value!r}")
        return spec.aliases[value]
    if isinstance(spec.default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _check_choice(spec: Param, value: Any) -> None:
    if spec.choices and value not in spec.choices:
        raise ConfigError(f"{spec.name} must be one of {', '.join(spec.choices)}, got {value!r}")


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
                param = node.declare_parameter(spec.name, spec.default, spec.descriptor())
            except Exception as exc:  # rclpy raises several types for out-of-range / wrong type
                raise ParameterError(f'parameter {spec.name}: {_one_line(exc)}') from None
            try:
                value = _value_of(spec, param.value)
            except ConfigError as exc:
                raise ParameterError(str(exc)) from None
            if spec.aliases and type(value) is not type(spec.default):   # dynamic typing
                raise ParameterError(f'{spec.name} must be a {type(spec.default).__name__}, '
                                     f'got {type(value).__name__}')
            self.values[spec.name] = value
        try:
            for spec in specs:
                _check_choice(spec, self.values[spec.name])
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
            spec = self._specs[p.name]
            try:
                value = _value_of(spec, p.value)
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            if type(value) is not type(spec.default):
                return SetParametersResult(
                    successful=False,
                    reason=f'{p.name} must be a {type(spec.default).__name__}, '
                           f'got {type(value).__name__}')
            try:
                _check_choice(spec, value)
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            proposed[p.name] = value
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
