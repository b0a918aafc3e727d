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

from . import _checks as chk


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
    """

    def __init__(self, config: MotorConfig, dt: float):
        self.config = config
        self.dt = float(dt)
        tau = config.time_constant
        self._lag_gain = 1.0 if tau == 0.0 else -math.expm1(-self.dt / tau)
        self._max_change = config.max_acceleration * self.dt   # [rad/s] per step (may be inf)
        self.speeds = np.zeros(4)                 # actual wheel speeds [rad/s]
        self.angles = np.zeros(4)                 # true wheel angles [rad], 0 at start
        self.commands = np.zeros(4)               # latest accepted commands [rad/s]
        self.command_stamps = np.full(4, -math.inf)   # sim time [s] of each command

    def set_command(self, wheel: int | slice, speed, stamp: float) -> None:
        """Store a (validated) command; wheel is an index 0..3 or slice(None) for all."""
        self.commands[wheel] = speed
        self.command_stamps[wheel] = stamp

    def targets(self, now: float) -> np.ndarray:
        """Speeds [rad/s] the loops aim at at sim time now: stale commands count as zero."""
        fresh = (now - self.command_stamps) <= self.config.command_timeout
        limit = self.config.max_speed
        # minimum/maximum rather than np.clip: several times faster on 4 elements.
        return np.maximum(np.minimum(np.where(fresh, self.commands, 0.0), limit), -limit)

    def step(self, now: float) -> np.ndarray:
        """Advance one physics step that starts at sim time now [s].

        Returns the wheel angle increments [rad] over the step (FL, FR, RL, RR)."""
        previous = self.speeds
        change = (self.targets(now) - previous) * self._lag_gain
        change = np.maximum(np.minimum(change, self._max_change), -self._max_change)
        self.speeds = previous + change
        increments = 0.5 * (previous + self.speeds) * self.dt
        self.angles = self.angles + increments
        return increments
