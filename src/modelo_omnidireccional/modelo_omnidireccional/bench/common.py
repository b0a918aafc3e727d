"""What every benchmark shares: the seed, the repeat settings, the output checks."""
from __future__ import annotations

import dataclasses
import statistics
from typing import Callable, Optional


# key -> (comparison, goal): the project's speed goals.
GOALS = {'pipeline_rtf': ('>=', 100.0), 'filterpy_speed_ratio': ('<=', 1.0),
         'graph_rtf_lockstep': ('>=', 8.0),
         'filterpy_max_abs_diff': ('<=', 1e-9),
         'ekf_update_us': ('<=', 50.0), 'ekf_update_default_us': ('<=', 50.0)}   # per landmark
SEED = 8                      # of every random draw here (noise, extra posts)


@dataclasses.dataclass(frozen=True)
class Settings:
    """How much to repeat. quick(): one timed pipeline lap and two repeats of the rest."""

    pipeline_repeats: int = 3
    pipeline_warmup: int = 1
    repeats: int = 5
    warmup: int = 1
    graph_seconds: float = 20.0   # [s] wall time of DDS collection
    graph_settle_seconds: float = 2.0   # [s] after the first EKF output, not collected
    profile_when_short: bool = True   # cProfile a lap when pipeline_rtf misses its goal

    @classmethod
    def quick(cls) -> 'Settings':
        return cls(pipeline_repeats=1, pipeline_warmup=0, repeats=2, warmup=1,
                   graph_seconds=8.0, profile_when_short=False)


class Checks:
    """Named pass/fail results of the output checks, with a short detail each."""

    def __init__(self):
        self.results: dict[str, dict] = {}

    def add(self, name: str, passed: bool, detail: str = '') -> bool:
        self.results[name] = {'passed': bool(passed), 'detail': detail}
        return bool(passed)

    @property
    def passed(self) -> bool:
        return all(r['passed'] for r in self.results.values())


def median_of_repeats(run_once: Callable[[], float], repeats: int, warmup: int) -> float:
    """run_once returns a time; warm-up calls are discarded, the median of the rest returned."""
    for _ in range(warmup):
        run_once()
    return statistics.median(run_once() for _ in range(max(1, repeats)))


def goal_met(key: str, value) -> Optional[bool]:
    """True/False against the goal for key, None when it has none (or no value)."""
    if key not in GOALS or value is None:
        return None
    comparison, goal = GOALS[key]
    return value >= goal if comparison == '>=' else value <= goal
