"""Several robots in one world, in process: one Pipeline per robot (its own simulator, nodes'
processors, EKF, follower), stepped physics step by physics step together, each robot's LiDAR
seeing the others' bodies (sim/fleet.py's rule: their poses at the start of the step). A
robot whose run is over stays where it stopped, an obstacle to the others.

``two_robot_square``: two robots, each lapping its own square: the seed's 4 m square and,
inside it, the course statement's 2 m square, started on opposite corners; they never come
closer than about 1.5 m, and the inner one's LiDAR has the outer one in view for much of the
lap (the outer one's, facing out, never has the inner one); each with its own seed.
"""
from __future__ import annotations

import dataclasses
from ..core.errors import ConfigError
from ..nodelogic.sim import INNER_HALF_SIDE, INNER_START   # the two-robot layout, one home
from ..sim.fleet import check_one_world, show_each_other
from .pipeline import Pipeline, PipelineConfig, Trace


class FleetPipeline:
    """pipelines[i]: robot i's Pipeline (its trace, processors and simulator)."""

    def __init__(self, configs):
        configs = list(configs)
        if not configs or not all(isinstance(c, PipelineConfig) for c in configs):
            raise ConfigError('a fleet pipeline needs one or more PipelineConfig')
        check_one_world([c.sim for c in configs])
        self.pipelines = [Pipeline(c) for c in configs]

    @property
    def finished(self) -> bool:
        return all(p.finished for p in self.pipelines)

    def step(self) -> None:
        """One physics step of every robot whose run is not over (and the instants at its
        end), each LiDAR given the others' bodies first."""
        show_each_other([p.sim for p in self.pipelines])
        for pipeline in self.pipelines:
            if not pipeline.finished:
                pipeline.step()

    def run(self) -> list[Trace]:
        """Every robot to the end of its run; their Traces, in order."""
        while not self.finished:
            self.step()
        return [p.trace() for p in self.pipelines]


def inner_square(config: PipelineConfig, seed: int) -> PipelineConfig:
    """The run for a second robot on the course statement's 2 m square (half side 1 m), inside
    the seed's 4 m one, starting on the corner opposite the first robot's: 1 m of clearance
    between the paths less the bodies, and the inner robot's LiDAR, facing out as the
    waypoints do, has the outer robot in view for much of the lap; its seed its own."""
    sim = dataclasses.replace(config.sim, initial_pose=INNER_START)
    square = dataclasses.replace(config.square, half_side=INNER_HALF_SIDE)
    return dataclasses.replace(config, sim=sim, square=square, seed=seed)


def two_robot_square(seed: int = 0, **changes) -> list[Trace]:
    """The square with the EKF in the loop for two robots in one world: the seed's 4 m
    square (seed `seed`) and the 2 m square inside it (seed + 1). Their Traces."""
    first = PipelineConfig(seed=seed, **changes)
    return FleetPipeline([first, inner_square(first, seed + 1)]).run()
