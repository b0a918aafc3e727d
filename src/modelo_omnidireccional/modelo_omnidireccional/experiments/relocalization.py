"""`relocalization`: global localization and kidnapping, in process on the pipeline (the
nodes' own processors and the simulator), over many seeded trials.

Trials (``--trials N``, default 200; trial i uses seed S + i, ``--seed S``): a uniformly
random true pose in the free arena (inside the posts' convex hull, at least 0.5 m from every
post and from the hull's edges) and a uniformly random heading; the EKF with initialization
'global' (no initial pose); 0.5 s standing, then 0.05 m/s forward turning at 0.3 rad/s, 8 s in
all. The kidnap sweep: a robot localized globally is kicked at 3 s (the encoders do not see
it) by a push of 1, 1.5, 2 or 3 m in a random direction that lands in the free arena, or a
turn of 0.6, 1.5 or 3.14 rad (random sign), half of the trials driving and half standing,
then runs 7 s more. The symmetric world (worlds/symmetric.yaml: 16 posts, exactly 4-fold
symmetric) repeats the trials where AMBIGUOUS is the only right answer.

Definitions (fixed before any run):
    error          position error [m] of the published pose at each odometry row
    localized at   the first published row within 5 cm and 0.05 rad after which no published
                   row is worse (the heading condition: a pure turn leaves the position right)
    success        localized within 5 s (of the start, or of the kick) and still published
    false confidence  a published row whose error exceeds 0.2 m and 3 standard deviations of
                   its own covariance (squared Mahalanobis distance > 9); the rows within 1 s
                   after a kick are exempt
    detected at    the first row after the kick that is not LOCALIZED, or is published within
                   5 cm and 0.05 rad (already relocalized)
success_ci95_low is the lower end of the two-sided 95 % Clopper-Pearson interval.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from ..core import metrics
from ..offline.pipeline import Pipeline, PipelineConfig
from ..sim import SimConfig
from ..sim.world import load_world, worlds_directory
from . import plots
from .report import write_report

SUCCESS_ERROR = 0.05            # [m]
SUCCESS_YAW = 0.05              # [rad]
SUCCESS_TIME = 5.0              # [s]
FALSE_CONFIDENCE_ERROR = 0.2    # [m]
GRACE = 1.0                     # [s] after a kick, exempt from the false-confidence count
CLEARANCE = 0.5                 # [m] of the free arena from posts and the hull's edges
GENTLE = ((0.0, 0.0, 0.0, 0.0), (0.5, 0.05, 0.0, 0.3))
STANDING = ((0.0, 0.0, 0.0, 0.0),)
TRIAL_DURATION = 8.0            # [s]
KICK_TIME, AFTER_KICK = 3.0, 7.0
PUSHES = (1.0, 1.5, 2.0, 3.0)   # [m]
TURNS = (0.6, 1.5, 3.14)        # [rad]
# Seed offsets of the three sets of trials (added to --seed), so they never share a seed.
KIDNAP_SEEDS, SYMMETRIC_SEEDS = 100_000, 200_000


class Arena:
    """The free arena of a map of posts and uniform poses in it (rejection sampling)."""

    def __init__(self, posts, clearance: float = CLEARANCE):
        self.posts = np.asarray(posts, dtype=float)
        self.clearance = float(clearance)
        self.hull = _convex_hull(self.posts)
        self.low, self.high = self.hull.min(axis=0), self.hull.max(axis=0)

    def contains(self, xy) -> bool:
        x, y = float(xy[0]), float(xy[1])
        if np.min(np.hypot(self.posts[:, 0] - x, self.posts[:, 1] - y)) < self.clearance:
            return False
        for a, b in zip(self.hull, np.roll(self.hull, -1, axis=0)):
            edge = b - a
            # Signed distance to the left of a counter-clockwise edge: inside is positive.
            if (edge[0] * (y - a[1]) - edge[1] * (x - a[0])) / math.hypot(*edge) \
                    < self.clearance:
                return False
        return True

    def sample_pose(self, rng) -> tuple:
        while True:
            xy = rng.uniform(self.low, self.high)
            if self.contains(xy):
                return float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi))


def _convex_hull(points) -> np.ndarray:
    """Counter-clockwise hull (Andrew's monotone chain)."""
    pts = sorted(map(tuple, np.asarray(points, dtype=float)))

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def symmetric_world() -> SimConfig:
    return load_world(worlds_directory() / 'symmetric.yaml')


def _pipeline(base: SimConfig, pose, seed: int, schedule, duration: float) -> Pipeline:
    sim = dataclasses.replace(base, initial_pose=tuple(pose))
    return Pipeline(PipelineConfig(sim=sim, seed=seed, control='schedule',
                                   twist_schedule=schedule, duration=duration,
                                   ekf_initialization='global'))


def analyse(trace, kick: float | None = None) -> dict:
    """One run's figures (module doc); times from the kick, or from the start."""
    e, t = trace.ekf, trace.t
    origin = 0.0 if kick is None else kick
    error = np.hypot(*(e.pose[:, :2] - trace.truth[:, :2]).T)
    yaw_error = np.abs(metrics.yaw_errors(e.pose, trace.truth))
    error[~np.isfinite(error)] = np.inf
    yaw_error[~np.isfinite(yaw_error)] = np.inf
    published = e.published
    d = e.pose[:, :2] - trace.truth[:, :2]
    d2 = np.full(t.size, np.inf)
    for row in np.flatnonzero(published):
        d2[row] = float(d[row] @ np.linalg.solve(e.covariance[row, :2, :2], d[row]))
    window = t > origin + 1e-9 if kick is not None else np.ones(t.size, bool)
    exempt = (t > origin) & (t <= origin + GRACE) if kick is not None \
        else np.zeros(t.size, bool)
    false = published & ~exempt & (error > FALSE_CONFIDENCE_ERROR) & (d2 > 9.0)
    good = (error <= SUCCESS_ERROR) & (yaw_error <= SUCCESS_YAW)
    bad_rows = np.flatnonzero(window & published & ~good)
    good_rows = np.flatnonzero(window & published & good)
    after = good_rows[good_rows > (bad_rows[-1] if bad_rows.size else -1)]
    t_loc = float(t[after[0]] - origin) if after.size else math.inf
    status = e.status
    out = dict(time_to_localize_s=t_loc,
               success=bool(t_loc <= SUCCESS_TIME and published[-1]),
               false_confidence_outputs=int(false.sum()),
               ambiguous=bool(np.any(status[window] == 'AMBIGUOUS')),
               localized=bool(np.any(published & window)),
               max_hypotheses=int(e.hypotheses.max()) if e.hypotheses.size else 0,
               final_error_m=float(error[-1]),
               search_cpu_s=[float(v) for v in e.search_cpu_seconds])
    if kick is not None:
        rows = np.flatnonzero(window)
        detected = rows[(status[rows] != 'LOCALIZED') | (published[rows] & good[rows])]
        out['detected_in_s'] = float(t[detected[0]] - origin) if detected.size else math.inf
    return out


def global_trial(base: SimConfig, arena: Arena, seed: int, schedule=GENTLE) -> dict:
    pose = arena.sample_pose(np.random.default_rng(seed))
    trace = _pipeline(base, pose, seed, schedule, TRIAL_DURATION).run()
    result = analyse(trace)
    result.update(seed=seed, pose=list(pose))
    return result


def kidnap_trial(base: SimConfig, arena: Arena, seed: int, push: float, turn: float,
                 driving: bool) -> dict:
    """Localize globally, then at KICK_TIME push by `push` [m] in a random direction that
    lands in the free arena and turn by `turn` [rad] with a random sign."""
    rng = np.random.default_rng(seed)
    while True:
        pose = arena.sample_pose(rng)
        pipeline = _pipeline(base, pose, seed, GENTLE if driving else STANDING,
                             KICK_TIME + AFTER_KICK)
        pipeline.run_until(KICK_TIME)
        now = pipeline.sim.pose
        targets = [now[:2] + push * np.array([math.cos(a), math.sin(a)])
                   for a in rng.uniform(-math.pi, math.pi, 400)] if push else [now[:2]]
        target = next((xy for xy in targets if arena.contains(xy)), None)
        if target is not None:
            break
    dyaw = turn * (1.0 if rng.random() < 0.5 else -1.0)
    pipeline.sim.kick(float(target[0] - now[0]), float(target[1] - now[1]), dyaw)
    result = analyse(pipeline.run(), kick=KICK_TIME)
    result.update(seed=seed, push=push, turn=dyaw, driving=driving)
    return result


def _quantile(values, q):
    values = np.asarray(values, dtype=float)
    # An observed value (inverted CDF), so an unlocalized trial's inf stays inf.
    return float(np.quantile(values, q, method='inverted_cdf')) if values.size else None


def summarize(results: list) -> dict:
    n = len(results)
    k = sum(r['success'] for r in results)
    low, high = metrics.clopper_pearson(k, n)
    times = [r['time_to_localize_s'] for r in results]
    return dict(trials=n, successes=k, success_rate=k / n, success_ci95_low=low,
                success_ci95_high=high, time_to_localize_s_median=_quantile(times, 0.5),
                time_to_localize_s_p95=_quantile(times, 0.95),
                false_confidence_outputs=sum(r['false_confidence_outputs'] for r in results),
                ambiguous_trials=sum(r['ambiguous'] for r in results),
                localized_trials=sum(r['localized'] for r in results),
                max_hypotheses=max((r['max_hypotheses'] for r in results), default=0))


def kidnap_cells() -> list:
    """(name, push [m], turn [rad]) of the sweep."""
    return [(f'push_{p:g}m', p, 0.0) for p in PUSHES] + \
        [(f'turn_{r:g}rad', 0.0, r) for r in TURNS]


def main(out: Path, args) -> dict:
    trials = 200 if args.trials is None else args.trials
    if args.quick:
        trials = min(trials, 10)
    return run(out, trials=trials, seed=args.seed)


def run(out: Path, *, trials: int = 200, seed: int = 0) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    reference = machine_reference()
    base = SimConfig()
    arena = Arena(base.world.post_array)
    results = [global_trial(base, arena, seed + i) for i in range(trials)]
    figures = summarize(results)
    # The sweep: trials / 10 per cell and motion (10 at the default 200), at least 1.
    per_cell = max(1, trials // 20)
    kidnaps, cells = {}, {}
    k = seed + KIDNAP_SEEDS
    for name, push, turn in kidnap_cells():
        runs = []
        for driving in (True, False):
            for _ in range(per_cell):
                runs.append(kidnap_trial(base, arena, k, push, turn, driving))
                k += 1
        cells[name] = runs
        summary = summarize(runs)
        times = [r['time_to_localize_s'] for r in runs]
        detected = [r['detected_in_s'] for r in runs]
        kidnaps[name] = dict(
            trials=len(runs), successes=summary['successes'],
            recovered_in_s=_quantile(times, 0.5), recovered_in_s_p95=_quantile(times, 0.95),
            recovered_in_s_max=max(times), detected_in_s_max=max(detected),
            detected_within_1s=sum(d <= GRACE + 1e-9 for d in detected),
            false_confidence_outputs=summary['false_confidence_outputs'])
    all_kidnaps = [r for runs in cells.values() for r in runs]
    kidnap_times = [r['time_to_localize_s'] for r in all_kidnaps]
    symmetric = symmetric_world()
    sym_arena = Arena(symmetric.world.post_array)
    sym_results = [global_trial(symmetric, sym_arena, seed + SYMMETRIC_SEEDS + i)
                   for i in range(trials)]
    sym = summarize(sym_results)
    cpu = np.array([c for r in results + all_kidnaps + sym_results for c in r['search_cpu_s']])
    metrics_out = dict(
        trials=figures['trials'], success_rate=figures['success_rate'],
        success_ci95_low=figures['success_ci95_low'],
        time_to_localize_s_median=figures['time_to_localize_s_median'],
        time_to_localize_s_p95=figures['time_to_localize_s_p95'],
        false_confidence_outputs=figures['false_confidence_outputs']
        + sum(r['false_confidence_outputs'] for r in all_kidnaps),
        ambiguous_trials=figures['ambiguous_trials'],
        kidnap=kidnaps,
        kidnap_recovered_in_s_median=_quantile(kidnap_times, 0.5),
        kidnap_recovered_in_s_p95=_quantile(kidnap_times, 0.95),
        kidnap_detected_within_1s=sum(r['detected_in_s'] <= GRACE + 1e-9 for r in all_kidnaps),
        kidnap_trials=len(all_kidnaps),
        symmetric_world=dict(trials=sym['trials'], localized_trials=sym['localized_trials'],
                             ambiguous_trials=sym['ambiguous_trials'],
                             false_confidence_outputs=sym['false_confidence_outputs'],
                             max_hypotheses=sym['max_hypotheses']),
        search_cpu_ms_median=1e3 * float(np.median(cpu)) if cpu.size else None,
        search_cpu_ms_p95=1e3 * float(np.quantile(cpu, 0.95)) if cpu.size else None,
        search_cpu_ms_max=1e3 * float(cpu.max()) if cpu.size else None,
        searches=int(cpu.size),
        machine_loop_us=reference * 1e6,
        seed=seed, wall_seconds=time.perf_counter() - started)
    written = [_plot_times(out, results, all_kidnaps), _plot_by_distance(out, cells),
               _plot_ambiguous(out, symmetric, sym_arena, seed + SYMMETRIC_SEEDS)]
    write_report(out, 'Global localization and relocalization (in process)', metrics_out,
                 written, notes=(
                     f'{trials} global trials (seeds {seed}..{seed + trials - 1}), a kidnap '
                     f'sweep of {len(all_kidnaps)} trials, the symmetric world. Goals: '
                     'success_rate >= 0.99 with success_ci95_low >= 0.97, '
                     'time_to_localize_s_p95 <= 5, false_confidence_outputs 0; kidnaps '
                     'detected within 1 s and relocalized with median <= 2 s, p95 <= 5 s; '
                     'symmetric_world.localized_trials 0. Search CPU time is the process\'s '
                     f'(machine reference: a 1000-step Python loop took {reference * 1e6:.0f} '
                     'us; the goal assumes 40 us).'))
    return metrics_out


def machine_reference() -> float:
    """[s] of a 1000-step Python float loop (the bench's reference machine takes 40 us)."""
    import timeit
    return min(timeit.repeat('x = 0.0\nfor i in range(1000): x += 1.0', number=100,
                             repeat=5)) / 100


def _plot_times(out: Path, results, kidnaps) -> str:
    plt = plots._plt()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    bins = np.arange(0.0, SUCCESS_TIME + 0.5, 0.1)
    for values, label in (([r['time_to_localize_s'] for r in results], 'global start'),
                          ([r['time_to_localize_s'] for r in kidnaps], 'after a kidnap')):
        finite = [min(v, SUCCESS_TIME + 0.4) for v in values]
        ax.hist(finite, bins=bins, alpha=0.6, label=f'{label} ({len(values)} trials)')
    ax.axvline(SUCCESS_TIME, color='k', ls=':', lw=1, label=f'{SUCCESS_TIME:g} s goal')
    ax.set_xlabel('time to localize (<= 5 cm, 0.05 rad, for good) [s]')
    ax.set_ylabel('trials')
    ax.set_title('Time to localize (beyond 5 s: not localized)')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return plots.save(fig, out, 'time_to_localize.png')


def _plot_by_distance(out: Path, cells) -> str:
    plt = plots._plt()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    names = list(cells)
    rates = [np.mean([r['success'] for r in cells[n]]) for n in names]
    ax.bar(range(len(names)), rates, color='C0')
    ax.set_xticks(range(len(names)), names, rotation=30, fontsize=8)
    ax.set_ylim(0.0, 1.05)
    ax.set_ylabel('success rate [-]')
    ax.set_title('Relocalization within 5 s by kidnap distance / turn')
    ax.grid(True, axis='y', alpha=0.3)
    return plots.save(fig, out, 'success_by_distance.png')


def _plot_ambiguous(out: Path, world: SimConfig, arena: Arena, seed: int) -> str:
    """The hypotheses at the end of one symmetric-world trial, with the truth."""
    pose = arena.sample_pose(np.random.default_rng(seed))
    pipeline = _pipeline(world, pose, seed, GENTLE, TRIAL_DURATION)
    pipeline.run()
    plt = plots._plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    posts = world.world.post_array
    ax.plot(posts[:, 0], posts[:, 1], 'ko', ms=5, label='posts')
    tracker = pipeline.tracker
    hypotheses = [h.pose for h in tracker.hypotheses] if tracker is not None else []
    for k, h in enumerate(hypotheses):
        ax.arrow(h[0], h[1], 0.4 * math.cos(h[2]), 0.4 * math.sin(h[2]), width=0.03,
                 color='C1', label='hypotheses' if k == 0 else None)
    truth = pipeline.sim.pose
    ax.arrow(truth[0], truth[1], 0.4 * math.cos(truth[2]), 0.4 * math.sin(truth[2]),
             width=0.015, color='C2', label='truth')
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_title(f'Symmetric world: {len(hypotheses)} hypotheses kept, '
                 f'state {tracker.status if tracker is not None else "none"}')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc='upper right')
    return plots.save(fig, out, 'ambiguous_hypotheses.png')
