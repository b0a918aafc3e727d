"""The EKF node's memory over a long run (``./omni bench --memory``): what the localization
keeps alive, tracking and LOST alike, sampled over an hour of simulated time.

Each mode is one in-process run (offline.pipeline: the simulator, the odometry's and the
detector's logic, and ekf_node's processor, the very objects the nodes run) of the robustness
experiment's wander (the course LiDAR, default world, vy = 0 up to 0.3 m/s, with blind
stretches), ``sim_seconds`` long:

    tracking   the known start and the true map: the estimate is tracked the whole run
    lost       the known start and a map of random posts the world does not have: the scans
               refute the pose at once and the localizer stays LOST (or INITIALIZING,
               AMBIGUOUS), with a global search on every scan with two detections or more

Measured as the size of everything ekf_node's processor holds (``retained_size``: every
object reachable from it, numpy arrays with their data; modules, classes and functions left
out), so what the pipeline records of the run (which grows by design) does not count, and
the run is not slowed down. ``growth_mib``: the last sample minus the sample at 1/6 of the
run (after the buffers filled); the goal is <= 5 MiB. An hour LOST takes about 25 minutes
(a global search on every scan, about 40 ms each at the 40 us reference), so these runs are
not part of the default bench.
"""
from __future__ import annotations

import dataclasses
import gc
import math
import sys
import time
import types
from typing import Callable, Optional

import numpy as np

from ..offline.pipeline import Pipeline

MODES = ('tracking', 'lost')
GROWTH_GOAL_MIB = 5.0
# Shared by everything, not held by the processor: not counted.
_SHARED = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType,
           types.MethodType, types.CodeType, types.FrameType)


def random_map(posts: np.ndarray, seed: int, spacing: float = 0.5) -> np.ndarray:
    """As many posts as the world's, uniformly in their bounding box, at least `spacing` [m]
    apart, and none within `spacing` of a world post: a map the world does not have."""
    rng = np.random.default_rng(seed)
    low, high = posts.min(axis=0), posts.max(axis=0)
    out: list = []
    while len(out) < len(posts):
        p = rng.uniform(low, high)
        if all(math.dist(p, q) >= spacing for q in out) \
                and np.min(np.hypot(*(posts - p).T)) >= spacing:
            out.append(p)
    return np.array(out)


def retained_size(root) -> int:
    """Bytes of every object reachable from root (sys.getsizeof, which counts a numpy array's
    own data), each once; modules, classes, functions and frames left out."""
    seen, stack, total = set(), [root], 0
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, _SHARED):
            continue
        seen.add(id(obj))
        total += sys.getsizeof(obj)
        stack.extend(gc.get_referents(obj))
    return total


def pipeline_for(mode: str, sim_seconds: float, seed: int) -> Pipeline:
    from ..experiments import robustness    # the experiment's wander and sensor parameters
    config, _ = robustness.pipeline_config('lidar', 'default', 'wander', seed, quick=False)
    changes = dict(duration=float(sim_seconds))
    if mode == 'lost':
        posts = np.array(config.map_posts if config.map_posts is not None
                         else config.sim.world.post_array, dtype=float)
        changes['map_posts'] = tuple(map(tuple, random_map(posts, seed)))
    elif mode != 'tracking':
        raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    return Pipeline(dataclasses.replace(config, **changes))


def bench_memory(sim_seconds: float = 3600.0, samples: int = 7, seed: int = 0,
                 modes=MODES, progress: Optional[Callable[[str], None]] = None) -> dict:
    """{mode: {t_s, retained_mib (per sample), growth_mib, states (fraction of the run in
    each localization state at the samples), wall_s}} and 'goal_mib'."""
    say = progress or (lambda _text: None)
    out: dict = {'goal_mib': GROWTH_GOAL_MIB, 'sim_seconds': float(sim_seconds)}
    for mode in modes:
        pipeline = pipeline_for(mode, sim_seconds, seed)
        times = np.linspace(0.0, sim_seconds, samples + 1)[1:]
        started = time.perf_counter()
        retained, states = [], {}
        for t in times.tolist():
            pipeline.run_until(t)
            retained.append(retained_size(pipeline.ekf_processor) / 2 ** 20)
            state = pipeline.ekf_processor.state
            states[state] = states.get(state, 0) + 1
            say(f'memory {mode}: {pipeline.time:.0f} s, {retained[-1]:.2f} MiB, {state}')
        reference = retained[max(0, int(round(samples / 6)) - 1)]
        out[mode] = dict(t_s=times.tolist(), retained_mib=retained,
                         growth_mib=retained[-1] - reference,
                         states={k: v / samples for k, v in states.items()},
                         searches=pipeline.ekf_processor.status_values()['searches'],
                         wall_s=time.perf_counter() - started)
    return out
