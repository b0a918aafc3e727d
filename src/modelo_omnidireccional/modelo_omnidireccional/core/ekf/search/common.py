"""What the search's modules share: angle wrapping and the checks of their configurations."""
from __future__ import annotations

import math

import numpy as np

from ...errors import ConfigError

TWO_PI = 2.0 * math.pi
LOG_TWO_PI = math.log(TWO_PI)


def _wrap(angle):
    """Angles (array or scalar) to [-pi, pi)."""
    return np.mod(np.asarray(angle) + math.pi, TWO_PI) - math.pi


def _check_positive(owner, name: str, allow_zero: bool = False) -> None:
    value = getattr(owner, name)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0.0 or (value == 0.0 and not allow_zero):
        kind = 'finite and >= 0' if allow_zero else 'finite and > 0'
        raise ConfigError(f'{name} must be {kind}, got {value!r}')
    object.__setattr__(owner, name, float(value))


def _check_probability(owner, name: str) -> None:
    value = getattr(owner, name)
    if not (isinstance(value, (int, float)) and 0.0 < value < 1.0):
        raise ConfigError(f'{name} must be in (0, 1), got {value!r}')
    object.__setattr__(owner, name, float(value))


def _check_count(owner, name: str, lowest: int) -> None:
    value = getattr(owner, name)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lowest:
        raise ConfigError(f'{name} must be a whole number >= {lowest}, got {value!r}')
    object.__setattr__(owner, name, int(value))
