"""The checks of every configuration class (the core's and the simulator's), written once.

Every check raises FieldError, a ConfigError that names the offending field (and remembers
it, so the world-file loader can name the YAML key, which may differ, e.g. ``yaw_deg``).
"""
from __future__ import annotations

import math

import numpy as np

from .errors import ConfigError


class FieldError(ConfigError):
    """ConfigError about one field of a configuration class."""

    def __init__(self, field: str, message: str):
        super().__init__(f'{field} {message}')
        self.field = field
        self.detail = message


def is_number(value) -> bool:
    """A real number that is not a bool (YAML's ``yes`` must not pass for 1)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def number(field: str, value, *, minimum: float | None = None, strict: bool = False,
           maximum: float | None = None, allow_inf: bool = False) -> float:
    """Return value as float after checking it is a finite (or +inf if allowed) number in range."""
    if not is_number(value):
        raise FieldError(field, f'must be a number, got {value!r}')
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not (allow_inf and value > 0)):
        raise FieldError(field, f'must be finite, got {value!r}')
    if minimum is not None:
        if strict and not value > minimum:
            raise FieldError(field, f'must be > {minimum:g}, got {value!r}')
        if not strict and value < minimum:
            raise FieldError(field, f'must be >= {minimum:g}, got {value!r}')
    if maximum is not None and value > maximum:
        raise FieldError(field, f'must be <= {maximum:g}, got {value!r}')
    return value


def integer(field: str, value, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """Return value as int; integral floats (20.0) are accepted, 2.5 and True are not."""
    if not is_number(value) or not math.isfinite(value) or int(value) != value:
        raise FieldError(field, f'must be a whole number, got {value!r}')
    value = int(value)
    if minimum is not None and value < minimum:
        raise FieldError(field, f'must be >= {minimum}, got {value!r}')
    if maximum is not None and value > maximum:
        raise FieldError(field, f'must be <= {maximum}, got {value!r}')
    return value


def boolean(field: str, value) -> bool:
    if not isinstance(value, bool):
        raise FieldError(field, f'must be true or false, got {value!r}')
    return value


def set_field(obj, field: str, value) -> None:
    """Store a normalised value on a frozen dataclass during __post_init__."""
    object.__setattr__(obj, field, value)


def choice(field: str, value, choices) -> str:
    if value not in choices:
        raise FieldError(field, f'must be one of {", ".join(map(repr, choices))}, got {value!r}')
    return value


def vector(field: str, value, length: int, *, minimum: float | None = None,
           strict: bool = False) -> tuple:
    """`length` finite numbers (each >= minimum, or > it with strict) as a tuple of floats."""
    try:
        items = tuple(value)
    except TypeError:
        raise FieldError(field, f'must be {length} numbers, got {value!r}') from None
    if len(items) != length:
        raise FieldError(field, f'must have {length} entries, got {len(items)}: {value!r}')
    out = []
    for item in items:
        if not is_number(item) and not isinstance(item, np.floating):
            raise FieldError(field, f'entries must be numbers, got {value!r}')
        item = float(item)
        bad_low = minimum is not None and (item <= minimum if strict else item < minimum)
        if not math.isfinite(item) or bad_low:
            bound = '' if minimum is None else \
                f' and {"positive" if strict and minimum == 0 else f">= {minimum:g}"}'
            raise FieldError(field, f'entries must be finite{bound}, got {value!r}')
        out.append(item)
    return tuple(out)


def pose(field: str, value):
    """(x, y, theta) of three finite numbers, or None."""
    if value is None:
        return None
    return vector(field, value, 3)


def sensor_mount_and_field_of_view(obj) -> None:
    """A sensor configuration's mount (mount_x, mount_y [m], mount_yaw [rad] in base_link)
    and field of view (angle_min >= -pi < angle_max <= pi [rad], sensor frame), checked and
    normalised in place; FieldError naming the field otherwise."""
    for name in ('mount_x', 'mount_y', 'mount_yaw'):
        set_field(obj, name, number(name, getattr(obj, name)))
    set_field(obj, 'angle_min', number('angle_min', obj.angle_min, minimum=-math.pi))
    set_field(obj, 'angle_max', number('angle_max', obj.angle_max, maximum=math.pi))
    if not obj.angle_max > obj.angle_min:
        raise FieldError('angle_max', f'must be > angle_min ({obj.angle_min!r}), '
                                      f'got {obj.angle_max!r}')
