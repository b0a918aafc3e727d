"""Cost of global localization: the search per scan, and tracking with and without the
global layer (GlobalLocalizer around the EKF) on the same inputs.

Times are process CPU time (time.process_time): on a shared machine the wall time of one
search includes whatever preempted it; the CPU time is the work. The figures are also given
scaled to the reference machine of the goals (a 1000-step Python loop in 40 us) by
40 us / this machine's loop, measured around the run.

    search       the first scan of `scans` random poses in the free arena of the default world
                 (simulated scans through the detector, float32 as the message carries them),
                 each searched `repeats` times, the fastest kept: median, p95, max [ms]
    tracking     one lap of the square's recorded EKF inputs replayed through EkfLocalizer and
                 through GlobalLocalizer (initialization 'known': one confirmed hypothesis)
                 side by side, each input timed in both back to back, `repeats` passes: the
                 global layer's ratio to the plain filter per scan and per odometry message
                 (the median over the passes), and the fastest pass's times [us]
"""
from __future__ import annotations

import math
import time
import timeit

import numpy as np

from ..core.detector import PostDetector
from ..core.ekf import EkfConfig
from ..core.ekf.global_localizer import GlobalLocalizer, GlobalLocalizerConfig
from ..core.ekf.search import GlobalSearch
from ..core.ekf.timeline import EkfLocalizer
from ..core.geometry import compose
from ..experiments.relocalization import Arena
from ..offline.pipeline import PipelineConfig, run_pipeline
from ..sim import SimConfig, cast_rays, measured_ranges

REFERENCE_LOOP_US = 40.0          # [us] the goals' machine: a 1000-step Python float loop
SEARCH_GOAL_MS = 20.0             # [ms] per scan on that machine
TRACKING_GOAL_RATIO = 1.10        # tracking cost unchanged within 10 %


def loop_reference_us() -> float:
    """[us] the fastest of 5 x 100 runs of a 1000-step Python float loop."""
    return 1e6 * min(timeit.repeat('x = 0.0\nfor i in range(1000): x += 1.0', number=100,
                                   repeat=5)) / 100


def random_scans(count: int, seed: int = 424_242) -> list:
    """(true pose, detections (M, 2)) of the first scan at `count` random poses."""
    config = SimConfig()
    lidar, circles = config.lidar, config.world.circles()
    arena = Arena(config.world.post_array)
    detector = PostDetector()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        pose = arena.sample_pose(rng)
        lx, ly, lyaw = compose(pose, lidar.mount)
        true = cast_rays((lx, ly), lyaw + lidar.beam_angles(), circles, None, lidar.range_max)
        ranges = measured_ranges(true, lidar, rng.standard_normal(lidar.num_beams))
        result = detector.detect(ranges.astype(np.float32), lidar.angle_min,
                                 lidar.angle_increment, lidar.range_min, lidar.range_max,
                                 tuple(lidar.mount))
        z = np.array([(d.range, d.bearing) for d in result.detections],
                     dtype=np.float32).reshape(-1, 2).astype(float)
        out.append((np.array(pose), z))
    return out


def search_cost(scans: int = 100, repeats: int = 3) -> dict:
    search = GlobalSearch(SimConfig().world.post_array)
    data = random_scans(scans)
    search.search(data[0][1])      # numpy's first calls
    cpu, errors = [], []
    for pose, z in data:
        best = math.inf
        for _ in range(repeats):
            started = time.process_time()
            result = search.search(z)
            best = min(best, time.process_time() - started)
        cpu.append(best)
        if result.candidates:
            errors.append(float(np.hypot(*(result.candidates[0].pose[:2] - pose[:2]))))
    cpu = 1e3 * np.array(cpu)
    return {'search_cpu_ms_median': float(np.median(cpu)),
            'search_cpu_ms_p95': float(np.quantile(cpu, 0.95)),
            'search_cpu_ms_max': float(cpu.max()), 'search_scans': scans,
            'search_found_within_5cm': int(sum(e <= 0.05 for e in errors))}


def tracking_cost(repeats: int = 3) -> dict:
    """The plain filter and the global layer fed the same inputs side by side: each odometry
    message and each scan goes to both, back to back, which one first alternating, each call
    timed. A change of the machine's speed during a lap (other work, the CPU's clock) then
    reaches both alike, which timing one whole lap after the other cannot promise: that
    compared laps run minutes apart and could even put the global layer below the filter it
    wraps. Per pass: the ratio of the summed times; `repeats` passes, the median ratio, and
    the times [us] of the fastest pass."""
    trace = run_pipeline(PipelineConfig())
    config, posts, start = EkfConfig(), trace.posts, trace.odom_map[0]
    scans_at: dict = {}
    for stamp, z in zip(trace.scan_t, trace.landmarks):
        scans_at.setdefault(round(float(stamp), 6), []).append(z)
    clock = time.process_time
    passes = []
    searches = unpublished = scans = 0
    for _ in range(max(1, repeats)):
        both = (EkfLocalizer(config, start, posts=posts),
                GlobalLocalizer(GlobalLocalizerConfig(initialization='known'), config, posts,
                                initial_pose=start))
        t_scan, t_odom = [0.0, 0.0], [0.0, 0.0]
        n_scan = n_unpublished = calls = 0
        for row, stamp in enumerate(trace.t):
            calls += 1
            for i in ((0, 1) if calls % 2 else (1, 0)):
                started = clock()
                both[i].on_odometry(stamp, trace.odom_pose[row], trace.odom_twist[row])
                t_odom[i] += clock() - started
            for z in scans_at.get(round(float(stamp), 6), ()):
                calls += 1
                n_scan += 1
                for i in ((0, 1) if calls % 2 else (1, 0)):
                    started = clock()
                    report = both[i].on_landmarks(stamp, z)
                    t_scan[i] += clock() - started
                    if i == 1 and not report.published:
                        n_unpublished += 1
        searches, unpublished, scans = both[1].searches, n_unpublished, n_scan
        passes.append((t_scan, t_odom, len(trace.t)))
    fastest = min(passes, key=lambda p: p[0][0] + p[1][0])
    t_scan, t_odom, rows = fastest
    return {'tracking_scan_us_ekf': 1e6 * t_scan[0] / max(scans, 1),
            'tracking_scan_us_global': 1e6 * t_scan[1] / max(scans, 1),
            'tracking_odometry_us_ekf': 1e6 * t_odom[0] / max(rows, 1),
            'tracking_odometry_us_global': 1e6 * t_odom[1] / max(rows, 1),
            'tracking_scan_ratio': float(np.median([p[0][1] / p[0][0] for p in passes])),
            'tracking_odometry_ratio': float(np.median([p[1][1] / p[1][0] for p in passes])),
            'tracking_passes': len(passes),
            'tracking_searches': searches, 'tracking_scans': scans,
            'tracking_unpublished_scans': unpublished}


def localization_figures(scans: int = 100, repeats: int = 3) -> dict:
    """The figures above, the machine's loop reference [us] around them, the search cost
    scaled to the goals' machine and each figure against its goal."""
    before = loop_reference_us()
    figures = search_cost(scans, repeats)
    figures.update(tracking_cost(repeats))
    after = loop_reference_us()
    loop = 0.5 * (before + after)
    scale = REFERENCE_LOOP_US / loop
    figures.update(loop_reference_us=loop,
                   search_cpu_ms_p95_at_40us=figures['search_cpu_ms_p95'] * scale,
                   search_cpu_ms_max_at_40us=figures['search_cpu_ms_max'] * scale)
    figures['search_goal_met'] = figures['search_cpu_ms_max_at_40us'] <= SEARCH_GOAL_MS
    figures['tracking_goal_met'] = (figures['tracking_scan_ratio'] <= TRACKING_GOAL_RATIO
                                    and figures['tracking_odometry_ratio']
                                    <= TRACKING_GOAL_RATIO)
    return figures
