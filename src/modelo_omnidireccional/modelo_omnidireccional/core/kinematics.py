"""Mecanum kinematics of Taheri et al. (2015), eqs. 19-26, both directions in one place.

Wheel order everywhere in this package: 0 front-left, 1 front-right, 2 rear-left,
3 rear-right (FL, FR, RL, RR), the order of MultiEncoderTicks.ticks in the course scene.
Body twist v = (vx [m/s], vy [m/s], wz [rad/s]) in base_link (REP 103: x forward, y left,
z up); wheel speeds w [rad/s], positive when the wheel rolls the robot forward.

    inverse:  w = T v,   T = 1/r [[1, -1, -(lx+ly)],
                                  [1,  1,  (lx+ly)],
                                  [1,  1, -(lx+ly)],
                                  [1, -1,  (lx+ly)]]
    forward:  v = T+ w,  T+ = (T^T T)^-1 T^T = r/4 [[ 1,  1,  1,  1],
                                                    [-1,  1,  1, -1],
                                                    [-1/L, 1/L, -1/L, 1/L]],  L = lx + ly
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

WHEEL_NAMES = ('front_left', 'front_right', 'rear_left', 'rear_right')


@dataclass(frozen=True)
class MecanumGeometry:
    """Platform geometry; defaults are the course platform's."""

    wheel_radius: float = 0.05        # r [m]
    half_length: float = 0.175        # lx [m], centre to axle along x
    half_width: float = 0.175         # ly [m], centre to wheel along y
    ticks_per_revolution: int = 500   # encoder counts per wheel turn

    def __post_init__(self):
        for name in ('wheel_radius', 'half_length', 'half_width', 'ticks_per_revolution'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f'{name} must be a positive finite number, got {value!r}')
        if int(self.ticks_per_revolution) != self.ticks_per_revolution:
            raise ConfigError(
                f'ticks_per_revolution must be a whole number, got {self.ticks_per_revolution!r}')

    @property
    def lever(self) -> float:
        """lx + ly [m]."""
        return self.half_length + self.half_width

    @property
    def radians_per_tick(self) -> float:
        return 2.0 * math.pi / self.ticks_per_revolution

    @property
    def inverse_matrix(self) -> np.ndarray:
        """T (4x3): body twist -> wheel angular velocities."""
        L = self.lever
        return np.array([[1.0, -1.0, -L],
                         [1.0, 1.0, L],
                         [1.0, 1.0, -L],
                         [1.0, -1.0, L]]) / self.wheel_radius

    @property
    def forward_matrix(self) -> np.ndarray:
        """T+ (3x4): wheel angular velocities -> body twist (Moore-Penrose pseudo-inverse)."""
        L = self.lever
        return (self.wheel_radius / 4.0) * np.array([[1.0, 1.0, 1.0, 1.0],
                                                     [-1.0, 1.0, 1.0, -1.0],
                                                     [-1.0 / L, 1.0 / L, -1.0 / L, 1.0 / L]])


def inverse_kinematics(geometry: MecanumGeometry, twist) -> np.ndarray:
    """Wheel angular velocities [rad/s] (FL, FR, RL, RR) for a body twist (vx, vy, wz)."""
    return geometry.inverse_matrix @ np.asarray(twist, dtype=float)


def forward_kinematics(geometry: MecanumGeometry, wheel_speeds) -> np.ndarray:
    """Body twist (vx, vy, wz) for wheel angular velocities; also maps wheel angle
    increments [rad] to body-frame displacements (dx, dy, dtheta), since T+ is linear."""
    return geometry.forward_matrix @ np.asarray(wheel_speeds, dtype=float)


def slip_residual(wheel_angles) -> float:
    """FL + FR - RL - RR [rad]: zero for any rigid, non-slipping motion.

    Four wheels for three degrees of freedom: the part of the wheel motion outside the
    range of T is this residual, so it measures slip (or a faulty encoder)."""
    fl, fr, rl, rr = np.asarray(wheel_angles, dtype=float)
    return float(fl + fr - rl - rr)


@dataclass(frozen=True)
class FeasibleCommand:
    wheel_speeds: np.ndarray   # [rad/s] FL, FR, RL, RR, within the limit
    scale: float               # factor applied to the whole command (1.0 when feasible)

    @property
    def saturated(self) -> bool:
        return self.scale < 1.0


def feasible_wheel_speeds(geometry: MecanumGeometry, twist, max_wheel_speed: float) -> FeasibleCommand:
    """Inverse kinematics with the motor limit applied so the direction of motion is kept.

    Clipping one wheel alone bends the path; scaling all four by the same factor moves the
    robot along the commanded direction at the largest feasible speed."""
    if not (math.isfinite(max_wheel_speed) and max_wheel_speed > 0):
        raise ConfigError(f'max_wheel_speed must be positive, got {max_wheel_speed!r}')
    values = twist.tolist() if isinstance(twist, np.ndarray) else twist
    if len(values) == 3 and all(isinstance(v, float) and math.isfinite(v) for v in values):
        # Finite twists (every control tick) in scalars: T v written out, cheaper than
        # building T and a 4x3 product; anything else takes the general path below.
        vx, vy, wz = values
        inv_r = 1.0 / geometry.wheel_radius
        turn = geometry.lever * wz
        wheels = [(vx - vy - turn) * inv_r, (vx + vy + turn) * inv_r,
                  (vx + vy - turn) * inv_r, (vx - vy + turn) * inv_r]
        peak = max(abs(w) for w in wheels)
        scale = 1.0 if peak <= max_wheel_speed else max_wheel_speed / peak
        return FeasibleCommand(wheel_speeds=np.array(wheels) * scale, scale=scale)
    wheels = inverse_kinematics(geometry, twist)
    peak = float(np.max(np.abs(wheels)))
    scale = 1.0 if peak <= max_wheel_speed else max_wheel_speed / peak
    return FeasibleCommand(wheel_speeds=wheels * scale, scale=scale)
