"""Several robots in one world: each one a Simulator of its own (motors, slip, encoders,
sensors, random streams, faults), stepped together, each robot's LiDAR seeing the other
robots' bodies.

A body is the platform's footprint, a rectangle of half-extents (half_length + wheel_radius,
half_width + wheel_half_width) about base_link (the wheels stand out of the chassis by their
radius along x and by half their width along y), drawn as four segments at the robot's true
pose. A robot does not see its own body (the LiDAR sits on it), nor do the landmark sensors
see bodies (a body is not a landmark-like object). Per physics step, robot by robot in their
order: the others' bodies at their poses at the start of the step, then its step; so a
robot's scan sees where the others were at most one physics step (5 ms) before it, and the
result does not depend on anything but the configurations, the seeds and the commands.

One robot alone is exactly a Simulator (the tests compare them step by step).
"""
from __future__ import annotations

import math

import numpy as np

from ..core.errors import ConfigError
from .config import SimConfig
from .simulator import Simulator, StepOutput

WHEEL_HALF_WIDTH = 0.02    # [m] half the width of a Mecanum wheel, outside the half-width


def body_half_extents(config: SimConfig) -> tuple:
    """(along x, along y) [m] of the robot's footprint about base_link."""
    g = config.geometry
    return g.half_length + g.wheel_radius, g.half_width + WHEEL_HALF_WIDTH


def body_segments(pose, half_x: float, half_y: float) -> np.ndarray:
    """(4, 4) segments (x1, y1, x2, y2) [m] in map of a rectangle of half-extents (half_x,
    half_y) centred on pose (x, y, yaw), its sides along the body's axes."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(x + c * px - s * py, y + s * px + c * py)
               for px, py in ((half_x, half_y), (-half_x, half_y), (-half_x, -half_y),
                              (half_x, -half_y))]
    return np.array([(*corners[k], *corners[(k + 1) % 4]) for k in range(4)])


def check_one_world(configs) -> None:
    """ConfigError unless the SimConfigs share one world and one physics rate."""
    configs = list(configs)
    if not configs or not all(isinstance(c, SimConfig) for c in configs):
        raise ConfigError('a fleet needs one or more SimConfig')
    world, rate = configs[0].world, configs[0].physics_rate
    for i, c in enumerate(configs[1:], start=1):
        if c.world != world:
            raise ConfigError(f'robot {i} is in another world: a fleet shares one')
        if c.physics_rate != rate:
            raise ConfigError(f'robot {i} has physics_rate {c.physics_rate}, robot 0 '
                              f'{rate}: a fleet steps together')


class Fleet:
    """Robots sharing one world (the first configuration's); robots[i] is the i-th one's
    Simulator, to command and read as a lone robot's."""

    def __init__(self, configs, seeds=None):
        configs = list(configs)
        check_one_world(configs)
        seeds = [None] * len(configs) if seeds is None else list(seeds)
        if len(seeds) != len(configs):
            raise ConfigError(f'{len(seeds)} seeds for {len(configs)} robots')
        self.robots = [Simulator(c, seed) for c, seed in zip(configs, seeds)]
        self._extents = [body_half_extents(c) for c in configs]

    def __len__(self) -> int:
        return len(self.robots)

    @property
    def time(self) -> float:
        return self.robots[0].time

    def step(self) -> list:
        """One physics step of every robot: a StepOutput each, in the robots' order."""
        if len(self.robots) == 1:
            return [self.robots[0].step()]
        show_each_other(self.robots, self._extents)
        return [robot.step() for robot in self.robots]


def show_each_other(simulators, extents=None) -> None:
    """Before a physics step of each of these simulators (one world): every one's LiDAR is
    given the others' bodies at their poses now (Simulator.set_obstacles). What Fleet.step
    does, for whoever steps the simulators itself (offline.fleet)."""
    simulators = list(simulators)
    if len(simulators) < 2:
        return
    extents = [body_half_extents(s.config) for s in simulators] if extents is None \
        else extents
    bodies = [body_segments(s.pose, *e) for s, e in zip(simulators, extents)]
    for k, robot in enumerate(simulators):
        robot.set_obstacles(np.vstack([b for j, b in enumerate(bodies) if j != k]))
