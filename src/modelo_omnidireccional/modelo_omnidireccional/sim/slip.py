"""Wheel-ground slip: what the body really does, given what the wheels did.

Encoders see the wheels; the body moves by

    d_true = s * FK(dphi) + g * sigma * sqrt(dt) * n,     n ~ N(0, I3)

per physics step, in base_link at the start of the step (dx [m], dy [m], dtheta [rad]),
where FK(dphi) is the forward kinematics of the wheel angle increments, s the systematic
body-frame scale factors (ground truth / odometry, measured on the course scene: x 0.98,
y 0.90, yaw 1.10) and sigma the densities of a per-axis Wiener process (0.009 m/sqrt(s),
0.005 m/sqrt(s), 0.017 rad/sqrt(s), measured on the scene while moving).

g is 1 while the robot moves (any wheel turning faster than ``moving_threshold``) and 0
otherwise: the densities were measured while moving, and a parked robot must not wander.
The gate is binary rather than proportional to speed so that, while moving, the random
part has exactly the configured density whatever the speed (the statistic that was
measured); it is a modelling choice, not a measured fact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import validation as chk


@dataclass(frozen=True)
class SlipConfig:
    """Systematic and random body-frame slip; ``enabled=False`` gives ideal rolling."""

    enabled: bool = True
    scale_x: float = 0.98          # ground truth / odometry along base_link x [-]
    scale_y: float = 0.90          # along base_link y [-]
    scale_yaw: float = 1.10        # in yaw [-]
    sigma_x: float = 0.009         # Wiener density along x [m/sqrt(s)]
    sigma_y: float = 0.005         # along y [m/sqrt(s)]
    sigma_yaw: float = 0.017       # in yaw [rad/sqrt(s)]
    moving_threshold: float = 0.01  # [rad/s]: random slip only while some |wheel speed| exceeds it

    def __post_init__(self):
        chk.set_field(self, 'enabled', chk.boolean('enabled', self.enabled))
        for name in ('scale_x', 'scale_y', 'scale_yaw'):
            chk.set_field(self, name, chk.number(name, getattr(self, name), minimum=0.0,
                                                 strict=True))
        for name in ('sigma_x', 'sigma_y', 'sigma_yaw', 'moving_threshold'):
            chk.set_field(self, name, chk.number(name, getattr(self, name), minimum=0.0))

    @property
    def scales(self) -> np.ndarray:
        """(x, y, yaw) scale factors in effect (ones when disabled)."""
        if not self.enabled:
            return np.ones(3)
        return np.array([self.scale_x, self.scale_y, self.scale_yaw])

    @property
    def sigmas(self) -> np.ndarray:
        """(x, y, yaw) Wiener densities in effect [m/sqrt(s), m/sqrt(s), rad/sqrt(s)]."""
        if not self.enabled:
            return np.zeros(3)
        return np.array([self.sigma_x, self.sigma_y, self.sigma_yaw])


def slipped_increments(config: SlipConfig, ideal, moving, dt: float, normals) -> np.ndarray:
    """True body-frame increments for ideal (wheel-kinematic) ones.

    ideal: (..., 3) FK of the wheel angle increments [m, m, rad]; moving: (...,) bool gate;
    dt: step length [s]; normals: (..., 3) standard normal draws (the caller owns the RNG,
    so it can draw them every step and keep its stream aligned whatever the gate does).
    Vectorised over leading dimensions."""
    return SlipModel(config, dt).increments(ideal, moving, normals)


class SlipModel:
    """slipped_increments with the per-step constants computed once (the hot path)."""

    def __init__(self, config: SlipConfig, dt: float):
        self.config = config
        self.scales = config.scales
        self.step_std = config.sigmas * np.sqrt(dt)   # [m, m, rad] per step while moving
        self._scale_values = tuple(self.scales.tolist())
        self._std_values = tuple(self.step_std.tolist())

    def increments(self, ideal, moving, normals) -> np.ndarray:
        ideal = np.asarray(ideal, dtype=float)
        gate = np.asarray(moving, dtype=float)[..., None]
        return self.scales * ideal + gate * (self.step_std * np.asarray(normals, dtype=float))

    def increment_values(self, ideal, moving: bool, normals) -> tuple:
        """increments() for one step in Python floats (the simulator's hot path: numpy's
        overhead on 3-vectors dwarfs the arithmetic); same operations, same bits."""
        gate = 1.0 if moving else 0.0
        (sx, sy, sw), (nx, ny, nw) = self._scale_values, self._std_values
        ix, iy, iw = ideal
        rx, ry, rw = normals
        return (sx * ix + gate * (nx * rx), sy * iy + gate * (ny * ry),
                sw * iw + gate * (nw * rw))
