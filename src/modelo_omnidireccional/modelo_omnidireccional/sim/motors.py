"""Wheel motors: each wheel's speed loop is a first-order lag with acceleration and speed
limits, plus a command watchdog, like a real motor driver.

Wheel order FL, FR, RL, RR; speeds [rad/s], positive when the wheel rolls the robot forward.

Per physics step of length dt, for each wheel, with target u (the command, or 0 when it
is older than ``command_timeout``, clipped to ±``max_speed``):

    change = (u - w) * (1 - exp(-dt / tau))       exact discretisation of tau*dw/dt = u - w
    change = clip(change, ±max_acceleration * dt)
    w     <- w + change
    angle <- angle + (w_old + w_new) / 2 * dt     trapezoid: exact for a linear speed ramp

The exact discretisation keeps the lag stable and rate-independent for any dt (a forward
Euler step would overshoot for dt > tau). Since |u| <= max_speed and each step moves w
towards u without passing it, |w| never exceeds max_speed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import validation as chk


@dataclass(frozen=True)
class MotorConfig:
    """Speed-loop model shared by the four wheels."""

    time_constant: float = 0.05       # tau [s] of the first-order lag; 0 = ideal tracking
    max_speed: float = 10.4           # [rad/s], the scene's measured saturation
    max_acceleration: float = 50.0    # [rad/s^2] (assumed: the scene's is not known); inf = none
    command_timeout: float = 0.5      # [s] of sim time after which a command counts as zero

    def __post_init__(self):
        chk.set_field(self, 'time_constant', chk.number('time_constant', self.time_constant,
                                                        minimum=0.0))
        chk.set_field(self, 'max_speed', chk.number('max_speed', self.max_speed,
                                                    minimum=0.0, strict=True))
        chk.set_field(self, 'max_acceleration', chk.number(
            'max_acceleration', self.max_acceleration, minimum=0.0, strict=True, allow_inf=True))
        chk.set_field(self, 'command_timeout', chk.number(
            'command_timeout', self.command_timeout, minimum=0.0, strict=True, allow_inf=True))


class WheelMotors:
    """State (speeds, angles, latest commands) of the four wheel motors.

    Not thread-safe; the Simulator owns one and advances it once per physics step.
    The state is kept in Python floats: this runs at the physics rate on four numbers,
    where numpy's per-call overhead costs several times the arithmetic. The arithmetic is
    the same, operation for operation, as the array form it replaced (bit-identical)."""

    def __init__(self, config: MotorConfig, dt: float):
        self.config = config
        self.dt = float(dt)
        tau = config.time_constant
        self._lag_gain = 1.0 if tau == 0.0 else -math.expm1(-self.dt / tau)
        self._max_change = config.max_acceleration * self.dt   # [rad/s] per step (may be inf)
        self._speeds = (0.0, 0.0, 0.0, 0.0)       # actual wheel speeds [rad/s]
        self._angles = (0.0, 0.0, 0.0, 0.0)       # true wheel angles [rad], 0 at start
        self._commands = [0.0, 0.0, 0.0, 0.0]     # latest accepted commands [rad/s]
        self._stamps = [-math.inf] * 4            # sim time [s] of each command

    @property
    def speeds(self) -> np.ndarray:
        """(4,) actual wheel speeds [rad/s] (a copy)."""
        return np.array(self._speeds)

    @property
    def angles(self) -> np.ndarray:
        """(4,) true wheel angles [rad], 0 at start (a copy)."""
        return np.array(self._angles)

    @property
    def commands(self) -> np.ndarray:
        """(4,) latest accepted commands [rad/s] (a copy)."""
        return np.array(self._commands)

    @property
    def command_stamps(self) -> np.ndarray:
        """(4,) sim time [s] of each wheel's latest command (a copy)."""
        return np.array(self._stamps)

    @property
    def speed_values(self) -> tuple:
        """The speeds as a tuple of floats (no array: for the per-step hot path)."""
        return self._speeds

    @property
    def angle_values(self) -> tuple:
        """The angles as a tuple of floats."""
        return self._angles

    def set_command(self, wheel: int | slice, speed, stamp: float) -> None:
        """Store a (validated) command; wheel is an index 0..3 or slice(None) for all."""
        stamp = float(stamp)
        if isinstance(wheel, slice):
            wheels = range(4)[wheel]
            values = np.broadcast_to(np.asarray(speed, dtype=float), (len(wheels),)).tolist()
            for index, value in zip(wheels, values):
                self._commands[index] = value
                self._stamps[index] = stamp
        else:
            self._commands[wheel] = float(speed)
            self._stamps[wheel] = stamp

    def targets(self, now: float) -> np.ndarray:
        """Speeds [rad/s] the loops aim at at sim time now: stale commands count as zero."""
        return np.array(self._target_values(now))

    def _target_values(self, now: float) -> tuple:
        timeout, limit = self.config.command_timeout, self.config.max_speed
        # Clamp as min then max (the order np.maximum(np.minimum(...)) used).
        return tuple(max(min(command if now - stamp <= timeout else 0.0, limit), -limit)
                     for command, stamp in zip(self._commands, self._stamps))

    def step(self, now: float) -> np.ndarray:
        """Advance one physics step that starts at sim time now [s].

        Returns the wheel angle increments [rad] over the step (FL, FR, RL, RR)."""
        return np.array(self.advance(now))

    def advance(self, now: float) -> tuple:
        """step() returning the increments as a tuple of floats (the simulator's hot path).

        Same operations as targets() and the array form; the clamps are written as
        conditional expressions (cheaper than min/max calls, equal for the finite values
        here, whose limits are > 0)."""
        gain, most, dt = self._lag_gain, self._max_change, self.dt
        timeout, limit = self.config.command_timeout, self.config.max_speed
        speeds, increments = [], []
        for previous, command, stamp in zip(self._speeds, self._commands, self._stamps):
            target = command if now - stamp <= timeout else 0.0
            target = limit if limit < target else target
            target = -limit if -limit > target else target
            change = (target - previous) * gain
            change = most if most < change else change
            change = -most if -most > change else change
            speed = previous + change
            speeds.append(speed)
            increments.append(0.5 * (previous + speed) * dt)
        self._speeds = tuple(speeds)
        a0, a1, a2, a3 = self._angles
        i0, i1, i2, i3 = increments
        self._angles = (a0 + i0, a1 + i1, a2 + i2, a3 + i3)
        return i0, i1, i2, i3
