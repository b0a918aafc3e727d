"""How the EKF association and the scan cast scale with the number of posts."""
from __future__ import annotations

import math
import time

import numpy as np

from ..core.ekf import ACCEPTED, REJECTED, EkfConfig, LandmarkEkf, measurement_model
from ..core.geometry import compose
from ..offline.pipeline import Trace
from ..sim import SimConfig, cast_rays
from .common import Checks, SEED, Settings, median_of_repeats
from .detector import spread_rows
from .references import reference_cast, reference_association


SCALING_POSTS = (16, 64, 256)
CAST_POSES = 10               # poses for the scan-cast scaling
SCALING_POSES = 20            # poses for the EKF association scaling


def extra_posts(count: int, keep_clear, rng, base=np.zeros((0, 2)), separation: float = 0.5,
                inner: float = 0.8, outer: float = 6.0) -> np.ndarray:
    """base plus `count` posts drawn uniformly in the annulus [inner, outer] about the map
    origin, at least `separation` from each other, from base and from the points keep_clear
    (the robot's path: no laser inside a post)."""
    posts = [tuple(p) for p in base]
    clear = np.asarray(keep_clear, dtype=float).reshape(-1, 2)
    while len(posts) < len(base) + count:
        radius = math.sqrt(rng.uniform(inner ** 2, outer ** 2))
        angle = rng.uniform(-math.pi, math.pi)
        p = np.array([radius * math.cos(angle), radius * math.sin(angle)])
        others = np.array(posts).reshape(-1, 2)
        if (others.size and np.hypot(*(others - p).T).min() < separation) \
                or np.hypot(*(clear - p).T).min() < separation:
            continue
        posts.append(tuple(p))
    return np.array(posts)


def _fit_exponent(sizes, seconds) -> float:
    """Slope of log(time) against log(n): ~0 constant, ~1 linear."""
    return float(np.polyfit(np.log(sizes), np.log(seconds), 1)[0])


def _landmarks_of(pose, posts, fov: float = math.radians(120.0), max_range: float = 5.0):
    """Noise-free (range, bearing) in base_link of the posts in front of pose."""
    out = []
    for post in posts:
        rng_bearing = measurement_model(pose, post)
        if rng_bearing[0] < max_range and abs(rng_bearing[1]) < fov:
            out.append(rng_bearing)
    return out


def bench_scaling(trace: Trace, settings: Settings, checks: Checks) -> dict:
    rng = np.random.default_rng(SEED)
    base = trace.posts
    path = trace.truth[:, :2]
    mount = SimConfig().lidar.mount
    laser = np.array([compose(pose, mount)[:2] for pose in trace.truth[::5]])
    keep_clear = np.vstack([path[::5], laser])
    maps = {}
    for n in SCALING_POSTS:
        maps[n] = extra_posts(n - len(base), keep_clear, rng, base=base) \
            if n > len(base) else base[:n]

    # EKF association + update: the default filter (gated Mahalanobis NN, as the node runs),
    # at poses of the lap with the EKF's covariance there, on the real posts' noise-free
    # landmarks; the state is reset before every call so each n does the same updates.
    rows = np.linspace(0, len(trace.t) - 1, SCALING_POSES).round().astype(int)
    config = EkfConfig()
    ekf_us, mismatches, accepted_share = {}, 0, {}
    for n in SCALING_POSTS:
        ekf = LandmarkEkf(config, trace.truth[0], posts=maps[n])
        cases = [(trace.truth[r], trace.ekf.covariance[r], z)
                 for r in rows for z in _landmarks_of(trace.truth[r], base)]
        statuses = []

        def once() -> float:
            statuses.clear()
            total = 0.0
            for x, P, z in cases:
                ekf.reset(x, P)   # pads any odometry-scale states with their prior
                start = time.perf_counter()
                result = ekf.update_landmark(z)
                total += time.perf_counter() - start
                statuses.append((result.status, result.post))
            return total / len(cases)

        ekf_us[n] = median_of_repeats(once, settings.repeats, settings.warmup) * 1e6
        for (x, P, z), (status, post) in zip(cases, statuses):
            ekf.reset(x, P)
            want_status, want_post = reference_association(ekf, z)
            if status != want_status or (status != REJECTED and post != want_post):
                mismatches += 1
        accepted_share[n] = sum(s == ACCEPTED for s, _ in statuses) / len(statuses)
    checks.add('scaling_association_matches_brute_force', mismatches == 0,
               f'{mismatches} mismatches; accepted share per n: '
               + ', '.join(f'{n}: {share:.2f}' for n, share in accepted_share.items()))

    # Scan cast: the simulator's ray casting of 683 beams against n posts (no walls).
    lidar = SimConfig().lidar
    angles = lidar.beam_angles()
    origins = [compose(p, lidar.mount) for p in spread_rows(trace.truth, CAST_POSES)]
    cast_us, worst = {}, 0.0
    for n in SCALING_POSTS:
        circles = np.column_stack([maps[n], np.full(n, 0.05)])
        ranges = []

        def once() -> float:
            ranges.clear()
            start = time.perf_counter()
            for x, y, yaw in origins:
                ranges.append(cast_rays((x, y), yaw + angles, circles, None, lidar.range_max))
            return (time.perf_counter() - start) / len(origins)

        cast_us[n] = median_of_repeats(once, settings.repeats, settings.warmup) * 1e6
        for (x, y, yaw), got in zip(origins, ranges):
            want = reference_cast(x, y, yaw + angles[::17], circles, lidar.range_max)
            same_inf = np.array_equal(np.isinf(want), np.isinf(got[::17]))
            finite = np.isfinite(want)
            error = float(np.abs(want[finite] - got[::17][finite]).max()) if finite.any() else 0.0
            worst = max(worst, error if same_inf else math.inf)
    checks.add('scaling_cast_matches_scalar_reference', worst <= 1e-9,
               f'max |range - scalar quadratic| {worst:.3g} m on every 17th beam')
    sizes = np.array(SCALING_POSTS, dtype=float)
    return {'scaling': {
        'ekf_update_association': {
            'us': {str(n): ekf_us[n] for n in SCALING_POSTS},
            'exponent': _fit_exponent(sizes, [ekf_us[n] for n in SCALING_POSTS])},
        'scan_cast': {
            'us': {str(n): cast_us[n] for n in SCALING_POSTS},
            'exponent': _fit_exponent(sizes, [cast_us[n] for n in SCALING_POSTS]),
            'beams': int(angles.size)}}}
