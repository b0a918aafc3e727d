"""A node's parameters, declared once, without rclpy: name, default (read from the core's
dataclasses where the core has one), description with units, range, choices.

The same `checked_value` judges a value wherever it comes from: `ros2 param set` and the
command line through ros.params.DeclaredParameters (which also hands the ranges to rclpy as
descriptors), a parameters file read by `./omni replay`. Each node module's `build_config`
then builds the validated configuration from the values, so a value the core would refuse is
refused with the core's reason. `render_yaml` writes config/<node>.yaml from the table: the
files are the table's defaults, and a test checks they still are.
"""
from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from ..core.errors import ConfigError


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

    @property
    def text(self) -> str:
        """The description with the choices and aliases, as `ros2 param describe` shows it."""
        text = self.description
        if self.choices:
            text += f" (one of: {', '.join(self.choices)})"
        if self.aliases:
            text += ' (or ' + ', '.join(f"'{word}' for {value!r}"
                                         for word, value in self.aliases.items()) + ')'
        return text


def type_name(default) -> str:
    for kind, name in ((bool, 'bool'), (int, 'integer'), (float, 'float'), (str, 'string')):
        if isinstance(default, kind):
            return name
    if isinstance(default, list):
        inner = 'strings' if default and isinstance(default[0], str) else 'numbers'
        return f'list of {inner}'
    return type(default).__name__


def checked_value(spec: Param, value: Any) -> Any:
    """The value as the node holds it (aliases resolved, an integer taken for a float, a list
    of numbers as floats), or ConfigError saying why it is refused: its type, its range
    (inclusive), its choices."""
    default = spec.default
    if spec.aliases and isinstance(value, str):
        if value not in spec.aliases:
            raise ConfigError(f"{spec.name} must be a {type_name(default)} or one of "
                              f"{', '.join(spec.aliases)}, got {value!r}")
        return spec.aliases[value]
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = number
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, list):
        items = list(value) if isinstance(value, (list, tuple)) or hasattr(value, 'tolist') \
            else None
        if items is not None and hasattr(value, 'tolist'):
            items = value.tolist()
        if default and isinstance(default[0], str):
            ok = items is not None and all(isinstance(v, str) for v in items)
        else:
            ok = items is not None and all(isinstance(v, (int, float))
                                           and not isinstance(v, bool) for v in items)
            items = [float(v) for v in items] if ok else items
        value = items if ok else value
    else:
        ok = type(value) is type(default)
    if not ok:
        raise ConfigError(f'{spec.name} must be a {type_name(default)}, got {value!r}')
    if spec.range is not None and number and not isinstance(default, bool):
        low, high = spec.range
        if not (math.isfinite(value) or math.isinf(high)) or not low <= value <= high:
            raise ConfigError(f'{spec.name} = {value!r} is outside its range '
                              f'[{low:g}, {high:g}]')
    if spec.choices and value not in spec.choices:
        raise ConfigError(f"{spec.name} must be one of {', '.join(spec.choices)}, got {value!r}")
    return value


def defaults(specs: Sequence[Param]) -> dict:
    return {spec.name: spec.default for spec in specs}


def yaml_float(value: float) -> str:
    """A float as YAML 1.1 reads it back as one (PyYAML, and rcl): Python writes 1e-06, which
    YAML 1.1 reads as text; 1.0e-06 it reads as the number."""
    text = repr(float(value))
    mantissa, e, exponent = text.partition('e')
    if e and '.' not in mantissa:
        text = f'{mantissa}.0e{exponent}'
    return text


def _yaml_value(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return yaml_float(value)
    if isinstance(value, str):
        return "''" if value == '' else value
    if isinstance(value, list):
        return '[' + ', '.join(_yaml_value(v) for v in value) + ']'
    return str(value)


def render_yaml(node_name: str, specs: Sequence[Param], title: str) -> str:
    """config/<node>.yaml: the table's defaults, each with its description, keyed
    `/**/node_name` (rcl matches it to the node of that name in any namespace)."""
    lines = textwrap.wrap(title, 98, initial_indent='# ', subsequent_indent='# ') + [
             '# Generated from the node\'s parameter table (nodelogic): edit the '
             'table, then run', '#   ./omni exec python -m modelo_omnidireccional.nodelogic',
             '# `ros2 param describe` gives each parameter\'s range. Keyed /**/<node name>: '
             'the node in', '# any namespace (a bare name would match it at the root only).',
             f'/**/{node_name}:', '  ros__parameters:']
    for spec in specs:
        lines += textwrap.wrap(spec.text, 96, initial_indent='    # ', subsequent_indent='    #   ')
        lines.append(f'    {spec.name}: {_yaml_value(spec.default)}')
    return '\n'.join(lines) + '\n'
