"""Benchmarks of `./omni bench`: measured speed of the core and of the node graph.

Every figure is timed with time.perf_counter after a warm-up, over several repeats, and the
MEDIAN over repeats is reported; within a repeat the figure is the mean per call over the
whole data set (all odometry steps, all landmarks, all scans). Every benchmark also checks
the outputs it timed against an independent reference (``checks``): a fast path that
changes results is a bug, so a failed check is reported next to the figure, never hidden.

Figures (JSON keys; times in microseconds per call unless the name says otherwise):
  pipeline_rtf         simulated seconds / wall seconds of core.pipeline.run_pipeline over one
                       lap of the square, follower on the EKF pose (PipelineConfig defaults).
  ekf_predict_us       LandmarkEkf.predict, EkfConfig.seed() (twist x dt, per-step Q), replaying
                       the odometry of that lap.
  ekf_update_us        LandmarkEkf.update_landmark per landmark (the seed's L1 association over
                       the 16 posts + Joseph-form update), replaying the lap's landmarks.
  filterpy_update_us   filterpy.kalman.ExtendedKalmanFilter.update per landmark on the same
                       data, the post given (association done untimed, outside filterpy).
  filterpy_speed_ratio ours / filterpy update time (median over repeats of the ratio within a
                       repeat): ours includes the association that filterpy's figure leaves
                       out, so the ratio is on filterpy's side;
                       ekf_update_known_post_us / filterpy_speed_ratio_known_post: ours doing
                       only filterpy's share, LandmarkEkf.update(z, post).
  ekf_predict_default_us, ekf_update_default_us   the same for EkfConfig() (six states, chi^2
                       gate), the default filter, on the same data.
  filterpy_max_abs_diff  max |ours - filterpy| over every state and covariance entry after every
                       odometry step of the sequence (yaw difference wrapped).
  detector_us_683/_2880  PostDetector.detect (circle_fit) per scan of 683 / 2880 beams (240 deg),
                       scans cast by the core simulator's LiDAR in worlds/default.yaml from poses
                       of the lap, with its 1 cm range noise (seeded).
  centroid_us_683      the same scans with method='centroid'.
  scaling              {ekf_update_association: {n: us}, scan_cast: {n: us}, each with
                       'exponent': the log-log slope of time vs n} for 16, 64, 256 posts.
  graph_rtf_lockstep   the DDS graph in lock-step (`./omni up --rtf max`): its achieved real-time
                       factor (see bench_graph); graph_messages_per_sim_s its messages per
                       second of sim time, graph_messages_per_sim_s_wall the same on wall time
                       at 4x (the simulator then sends /clock at 100 Hz of wall time).
  graph_latency_ms_p50/_p99, rss_mb   scan to EKF output in lock-step, memory per node.
"""
from __future__ import annotations

import dataclasses
import math
import os
import platform
import statistics
import time
from typing import Callable, Optional

import numpy as np

from ..core.detector import DetectorConfig, PostDetector
from ..core.ekf import (ACCEPTED, AMBIGUOUS, REJECTED, EkfConfig, LandmarkEkf,
                       measurement_jacobian, measurement_model, motion_jacobian, motion_model)
from ..core.geometry import compose, wrap_angle
from ..offline.pipeline import PipelineConfig, Trace, run_pipeline
from ..sim import SimConfig, Simulator, cast_rays, measured_ranges
from ..sim.world import default_world_path, load_world

# The keys issue 8 names (and the default filter's update), in the order of the table.
KEYS = ('pipeline_rtf', 'ekf_predict_us', 'ekf_update_us', 'ekf_update_default_us',
        'filterpy_update_us', 'filterpy_speed_ratio', 'filterpy_max_abs_diff',
        'detector_us_683', 'detector_us_2880', 'centroid_us_683', 'scaling',
        'graph_rtf_lockstep', 'graph_messages_per_sim_s', 'graph_messages_per_sim_s_wall',
        'graph_latency_ms_p50', 'graph_latency_ms_p99', 'rss_mb')
GRAPH_KEYS = ('graph_rtf_lockstep', 'graph_messages_per_sim_s', 'graph_messages_per_sim_s_wall',
              'graph_latency_ms_p50', 'graph_latency_ms_p99', 'rss_mb')
WALL_RTF = 4.0                # the wall-time graph's factor, for comparison
# key -> (comparison, goal) as issue 8 states them.
GOALS = {'pipeline_rtf': ('>=', 100.0), 'filterpy_speed_ratio': ('<=', 1.0),
         'graph_rtf_lockstep': ('>=', 8.0),
         'filterpy_max_abs_diff': ('<=', 1e-9),
         'ekf_update_us': ('<=', 50.0), 'ekf_update_default_us': ('<=', 50.0)}   # issue 5
SCALING_POSTS = (16, 64, 256)
DETECTOR_BEAMS = (683, 2880)
DETECTOR_POSES = 40           # poses of the lap the detector scans are cast from
CAST_POSES = 10               # poses for the scan-cast scaling
SCALING_POSES = 20            # poses for the EKF association scaling
SEED = 8                      # of every random draw here (noise, extra posts): issue 8
# Acceptance of a detection: its centre (map) within this of a real post [m]. The circle fit
# is unbiased (~5 mm error); the centroid sits ~pi/4 R = 3.9 cm in front of the centre.
CENTRE_TOLERANCE = {'circle_fit': 0.03, 'centroid': 0.07}
RECALL_MIN_BEAMS = 5          # a fully visible post hit by this many noise-free beams must be found
RECALL_RANGE_MARGIN = 0.4     # [m] ... and its far side this far inside range_max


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


def _median_of_repeats(run_once: Callable[[], float], repeats: int, warmup: int) -> float:
    """run_once returns a time; warm-up calls are discarded, the median of the rest returned."""
    for _ in range(warmup):
        run_once()
    return statistics.median(run_once() for _ in range(max(1, repeats)))


# --- the whole pipeline ---------------------------------------------------------------------------
def pipeline_config() -> PipelineConfig:
    """One lap of the square, the follower closing its loop on the EKF (the defaults)."""
    return PipelineConfig(pose_source='ekf', control='follower')


def _same_trace(a: Trace, b: Trace) -> bool:
    return (np.array_equal(a.t, b.t) and np.array_equal(a.truth, b.truth)
            and np.array_equal(a.ekf.pose, b.ekf.pose)
            and np.array_equal(a.ekf.covariance, b.ekf.covariance))


def bench_pipeline(settings: Settings, checks: Checks) -> tuple[dict, Trace]:
    """pipeline_rtf; also returns the lap's Trace, the recorded data of the EKF benchmarks."""
    config = pipeline_config()
    walls, traces = [], []
    for run in range(settings.pipeline_warmup + max(1, settings.pipeline_repeats)):
        start = time.perf_counter()
        trace = run_pipeline(config)
        wall = time.perf_counter() - start
        traces.append(trace)
        if run >= settings.pipeline_warmup:
            walls.append(wall)
    trace = traces[0]
    checks.add('pipeline_lap_done', trace.done,
               f'lap of {trace.total_waypoints} waypoints in {trace.lap_time} s sim')
    checks.add('pipeline_deterministic', all(_same_trace(trace, t) for t in traces[1:]),
               f'{len(traces)} runs, EKF poses and covariances bit-identical')
    wall = statistics.median(walls)
    return {'pipeline_rtf': trace.duration / wall, 'pipeline_sim_s': trace.duration,
            'pipeline_wall_s': wall, 'pipeline_runs_timed': len(walls)}, trace


# Where a lap's time goes: (label, function) of the pipeline's stages, named by the function
# object so that a move or rename shows up here; cumulative times, so each includes the numpy
# calls it makes.
def profile_stages() -> tuple:
    from ..core.control import WaypointFollower
    from ..core.ekf.timeline import EkfLocalizer
    from ..core.kinematics import feasible_wheel_speeds
    from ..core.odometry import WheelOdometry
    return (
        ('simulator step (physics, motors, slip, encoders, LiDAR)', Simulator.advance),
        ('  of which the LiDAR scan (ray cast + noise)', Simulator._measure_scan),
        ('detector (PostDetector.detect)', PostDetector.detect),
        ('EKF on odometry (EkfLocalizer.on_odometry)', EkfLocalizer.on_odometry),
        ('EKF on landmarks (EkfLocalizer.on_landmarks)', EkfLocalizer.on_landmarks),
        ('wheel odometry (WheelOdometry.update)', WheelOdometry.update),
        ('follower (WaypointFollower.compute)', WaypointFollower.compute),
        ('wheel limits (feasible_wheel_speeds)', feasible_wheel_speeds),
    )


def profile_pipeline(config: PipelineConfig | None = None) -> dict:
    """cProfile of one lap (or of config's run): {'total_s', 'stages': [(label, cumulative s,
    share)]}. The profiler slows everything down by a similar factor, so read the shares, not
    the seconds."""
    import cProfile
    import pstats

    profiler = cProfile.Profile()
    config = pipeline_config() if config is None else config
    profiler.enable()
    run_pipeline(config)
    profiler.disable()
    stats = pstats.Stats(profiler).stats
    total = sum(tt for (_, _, _), (_, _, tt, _, _) in stats.items())
    stages = []
    for label, function in profile_stages():
        code = function.__code__
        seconds = sum(ct for (file, line, name), (_, _, _, ct, _) in stats.items()
                      if (file, line, name) == (code.co_filename, code.co_firstlineno,
                                                code.co_name))
        stages.append((label, seconds, seconds / total if total else 0.0))
    return {'total_s': total, 'stages': stages}


# --- EKF against filterpy -------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EkfSequence:
    """A lap's inputs to the seed's filter: per odometry row, the increment twist x dt (None
    for the first row) and the landmarks of the scan stamped at that row."""

    initial_pose: np.ndarray
    posts: np.ndarray
    deltas: tuple         # (N,) of (3,) arrays or None
    dts: tuple            # (N,) [s]
    landmarks: tuple      # (N,) of (M, 2) arrays (range [m], bearing [rad])

    @property
    def updates(self) -> int:
        return sum(len(z) for z in self.landmarks)


def ekf_sequence(trace: Trace) -> EkfSequence:
    """The recorded odometry and landmarks, as test_targets_ekf's filterpy comparison uses
    them: each scan is applied after the odometry row with the same stamp."""
    scans = {round(float(s), 6): z for s, z in zip(trace.scan_t, trace.landmarks)}
    deltas, dts, landmarks = [], [], []
    empty = np.zeros((0, 2))
    for row, stamp in enumerate(trace.t):
        if row == 0:
            deltas.append(None)
            dts.append(0.0)
        else:
            dt = float(stamp - trace.t[row - 1])
            deltas.append(trace.odom_twist[row] * dt)
            dts.append(dt)
        landmarks.append(scans.get(round(float(stamp), 6), empty))
    return EkfSequence(np.array(trace.odom_map[0]), trace.posts.copy(), tuple(deltas),
                       tuple(dts), tuple(landmarks))


def run_ours(seq: EkfSequence, config: EkfConfig, given_posts=None):
    """(predict seconds, update seconds, poses (N, 3), covariances (N, 3, 3), posts used,
    statuses) of LandmarkEkf replaying seq: update_landmark (association + update), or with
    given_posts (one post index per landmark) update(z, post), filterpy's share of the work."""
    ekf = LandmarkEkf(config, seq.initial_pose, posts=seq.posts)
    given = None if given_posts is None else iter(given_posts)
    clock = time.perf_counter
    t_predict = t_update = 0.0
    poses, covariances, used, statuses = [], [], [], []
    for delta, dt, zs in zip(seq.deltas, seq.dts, seq.landmarks):
        if delta is not None:
            start = clock()
            ekf.predict(delta, dt)
            t_predict += clock() - start
        for z in zs:
            if given is None:
                start = clock()
                result = ekf.update_landmark(z)
            else:
                post = next(given)
                start = clock()
                result = ekf.update(z, post)
            t_update += clock() - start
            used.append(result.post)
            statuses.append(result.status)
        poses.append(ekf.x[:3].copy())
        covariances.append(ekf.P[:3, :3].copy())
    return t_predict, t_update, np.array(poses), np.array(covariances), used, statuses


def _l1_association(x, z, posts) -> int:
    """The seed's association (min |d range| + |d bearing|), written independently of ours."""
    dx, dy = posts[:, 0] - x[0], posts[:, 1] - x[1]
    score = (np.abs(z[0] - np.hypot(dx, dy))
             + np.abs(wrap_angle(z[1] - (np.arctan2(dy, dx) - x[2]))))
    return int(np.argmin(score))


class FilterpySeedEkf:
    """The seed's model in filterpy.kalman.ExtendedKalmanFilter: the same f, F, h, H, per-step
    Q and R (the functions of core.ekf), filterpy's own predict/update algebra. The
    independent reference our EKF is checked against, here and in the EKF tests."""

    def __init__(self, config: EkfConfig, initial_pose):
        from filterpy.kalman import ExtendedKalmanFilter

        f = self.filter = ExtendedKalmanFilter(dim_x=3, dim_z=2)
        f.x = np.array(initial_pose, dtype=float).reshape(3, 1)
        f.P = np.diag(config.initial_covariance_diagonal)
        f.R = self.R = config.measurement_covariance
        f.Q = config.step_covariance
        f.predict_x = self._predict_x

    @property
    def x(self) -> np.ndarray:
        """(3,) the state (x, y, theta)."""
        return self.filter.x.ravel()

    @property
    def P(self) -> np.ndarray:
        return self.filter.P

    def _predict_x(self, u) -> None:
        self.filter.x = motion_model(self.filter.x.ravel(), u).reshape(3, 1)

    def predict(self, delta) -> None:
        """x <- f(x, delta) for a body-frame increment delta (dx, dy, dtheta), P <- F P F^T + Q."""
        self.filter.F = motion_jacobian(self.filter.x.ravel(), delta)
        self.filter.predict(u=delta)

    def update(self, z, post) -> None:
        """One detection z = (range, bearing) of the post at (x, y) in map."""
        self.filter.update(np.asarray(z, dtype=float).reshape(2, 1), _filterpy_jacobian,
                           _filterpy_hx, R=self.R, args=(post,), hx_args=(post,),
                           residual=_filterpy_residual)


def _filterpy_jacobian(x, post):
    return measurement_jacobian(x.ravel(), post)


def _filterpy_hx(x, post):
    return measurement_model(x.ravel(), post).reshape(2, 1)


def _filterpy_residual(a, b):
    y = a - b
    y[1] = wrap_angle(y[1])
    return y


def run_filterpy(seq: EkfSequence, config: EkfConfig):
    """FilterpySeedEkf replaying seq, the seed's L1 association done on its state outside the
    timed call. Returns (predict seconds, update seconds, poses, covariances, posts used)."""
    ref = FilterpySeedEkf(config, seq.initial_pose)
    clock = time.perf_counter
    t_predict = t_update = 0.0
    poses, covariances, used = [], [], []
    for delta, zs in zip(seq.deltas, seq.landmarks):
        if delta is not None:
            start = clock()
            ref.predict(delta)
            t_predict += clock() - start
        for z in zs:
            index = _l1_association(ref.x, z, seq.posts)   # untimed: not filterpy's
            post = seq.posts[index]
            start = clock()
            ref.update(z, post)
            t_update += clock() - start
            used.append(index)
        poses.append(ref.x.copy())
        covariances.append(ref.P.copy())
    return t_predict, t_update, np.array(poses), np.array(covariances), used


def posterior_difference(poses_a, cov_a, poses_b, cov_b) -> float:
    """max |a - b| over x, y, wrapped yaw and every covariance entry, over all rows."""
    position = np.abs(poses_a[:, :2] - poses_b[:, :2]).max()
    yaw = np.abs(wrap_angle(poses_a[:, 2] - poses_b[:, 2])).max()
    return float(max(position, yaw, np.abs(cov_a - cov_b).max()))


def bench_ekf(trace: Trace, settings: Settings, checks: Checks) -> dict:
    seq = ekf_sequence(trace)
    config = EkfConfig.seed()
    steps = sum(d is not None for d in seq.deltas)
    updates = seq.updates
    ours, theirs, known = [], [], []
    for _ in range(settings.warmup):
        run_ours(seq, config)
        run_filterpy(seq, config)
    # Interleaved, so a load change on the shared machine hits all three alike.
    for _ in range(max(1, settings.repeats)):
        ours.append(run_ours(seq, config))
        theirs.append(run_filterpy(seq, config))
        known.append(run_ours(seq, config, given_posts=theirs[-1][4]))
    median = statistics.median
    known_us = median(r[1] for r in known) / updates * 1e6
    predict_us = median(r[0] for r in ours) / steps * 1e6
    update_us = median(r[1] for r in ours) / updates * 1e6
    fp_predict_us = median(r[0] for r in theirs) / steps * 1e6
    fp_update_us = median(r[1] for r in theirs) / updates * 1e6
    _, _, poses, covariances, used, statuses = ours[0]
    _, _, fp_poses, fp_covariances, fp_used = theirs[0]
    difference = posterior_difference(poses, covariances, fp_poses, fp_covariances)
    checks.add('ekf_same_associations_as_filterpy_replay', used == fp_used,
               f'{updates} landmarks, {sum(a != b for a, b in zip(used, fp_used))} differ')
    checks.add('ekf_every_seed_update_accepted', all(s == ACCEPTED for s in statuses),
               f'{sum(s != ACCEPTED for s in statuses)} of {updates} not accepted')
    checks.add('ekf_repeats_identical', all(np.array_equal(r[2], poses)
                                            and np.array_equal(r[3], covariances)
                                            for r in ours), f'{len(ours)} repeats')
    checks.add('ekf_matches_filterpy', difference <= GOALS['filterpy_max_abs_diff'][1],
               f'max |diff| {difference:.3g}')
    # The default filter (six states with the odometry scales, chi^2-gated association) on
    # the same data: issue 5's per-landmark budget applies to it as well.
    default = [run_ours(seq, EkfConfig()) for _ in range(max(1, settings.repeats))]
    checks.add('ekf_default_finite_and_repeatable',
               all(np.all(np.isfinite(r[2])) and np.all(np.isfinite(r[3]))
                   and np.array_equal(r[2], default[0][2]) for r in default),
               f'{len(default)} repeats')
    known_difference = posterior_difference(known[0][2], known[0][3], fp_poses, fp_covariances)
    checks.add('ekf_known_post_matches_filterpy',
               known_difference <= GOALS['filterpy_max_abs_diff'][1],
               f'max |diff| {known_difference:.3g}')
    return {'ekf_predict_us': predict_us, 'ekf_update_us': update_us,
            'filterpy_predict_us': fp_predict_us, 'filterpy_update_us': fp_update_us,
            # Ratios per repeat (ours and filterpy ran back to back), then the median: the
            # load of a shared machine changes between repeats more than within one.
            'filterpy_speed_ratio': median(a[1] / b[1] for a, b in zip(ours, theirs)),
            'ekf_update_known_post_us': known_us,
            'filterpy_speed_ratio_known_post': median(a[1] / b[1]
                                                      for a, b in zip(known, theirs)),
            'filterpy_predict_speed_ratio': median(a[0] / b[0] for a, b in zip(ours, theirs)),
            'filterpy_max_abs_diff': difference,
            'ekf_predict_default_us': median(r[0] for r in default) / steps * 1e6,
            'ekf_update_default_us': median(r[1] for r in default) / updates * 1e6,
            'ekf_sequence': {'odometry_steps': steps, 'landmark_updates': updates,
                             'filter': 'EkfConfig.seed()'}}


# --- detector -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ScanSet:
    """Scans of one LiDAR from several true poses, with what the noise-free cast saw."""

    num_beams: int
    poses: np.ndarray            # (K, 3) base_link in map
    ranges: tuple                # K float32 arrays, as the simulator publishes them
    expected: tuple              # K sets of post indices every detector must find
    visible: tuple               # K sets of post indices hit by >= 1 beam
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    laser_pose: tuple            # base_link -> laser
    posts: np.ndarray


def _world_config(num_beams: int) -> SimConfig:
    config = load_world(default_world_path())
    return dataclasses.replace(config, lidar=dataclasses.replace(config.lidar,
                                                                 num_beams=num_beams))


def _expected_posts(hits, true_ranges, n_posts: int, range_max: float) -> tuple[set, set]:
    """(posts any detector must find, posts hit at all) from a noise-free cast: found means
    >= RECALL_MIN_BEAMS consecutive beams, not at the edge of the field of view, both
    neighbouring beams farther or empty (not partly hidden), far side well inside range."""
    expected, visible = set(), set()
    n = hits.size
    for post in range(n_posts):
        beams = np.flatnonzero(hits == post)
        if beams.size == 0:
            continue
        visible.add(post)
        first, last = int(beams[0]), int(beams[-1])
        contiguous = last - first + 1 == beams.size
        inside_fov = first > 0 and last < n - 1
        if not (contiguous and inside_fov and beams.size >= RECALL_MIN_BEAMS):
            continue
        farthest = float(true_ranges[beams].max())
        neighbours_behind = all(true_ranges[i] > farthest + 0.1 for i in (first - 1, last + 1))
        if neighbours_behind and farthest < range_max - RECALL_RANGE_MARGIN:
            expected.add(post)
    return expected, visible


def scan_set(num_beams: int, poses) -> ScanSet:
    """Scans cast by the core simulator (exact ray casting + its range noise, seeded)."""
    config = _world_config(num_beams)
    sim = Simulator(config)
    lidar = config.lidar
    rng = np.random.default_rng(SEED)
    circles, segments = config.world.circles(), config.world.segments()
    angles = lidar.beam_angles()
    n_posts = len(config.world.posts)
    ranges, expected, visible = [], [], []
    for pose in poses:
        true = sim.true_ranges(pose)
        ranges.append(measured_ranges(true, lidar, rng.standard_normal(num_beams))
                      .astype(np.float32))
        x, y, yaw = compose(pose, lidar.mount)
        _, hits = cast_rays((x, y), yaw + angles, circles, segments, lidar.range_max,
                            return_hits=True)
        found, seen = _expected_posts(hits, true, n_posts, lidar.range_max)
        expected.append(found)
        visible.append(seen)
    return ScanSet(num_beams, np.asarray(poses, dtype=float), tuple(ranges), tuple(expected),
                   tuple(visible), lidar.angle_min, lidar.angle_increment, lidar.range_min,
                   lidar.range_max, tuple(float(v) for v in lidar.mount), sim.posts)


def check_detections(scans: ScanSet, results, method: str) -> tuple[bool, str]:
    """Every detection is a distinct real post (centre within CENTRE_TOLERANCE in map); every
    expected post is found. Returns (passed, detail)."""
    tolerance = CENTRE_TOLERANCE[method]
    false, missed, found_total, expected_total = 0, 0, 0, 0
    worst = 0.0
    for pose, result, expected in zip(scans.poses, results, scans.expected):
        matched = set()
        for d in result.detections:
            centre = compose(pose, (d.x, d.y, 0.0))[:2]
            distance = np.hypot(*(scans.posts - centre).T)
            nearest = int(np.argmin(distance))
            if distance[nearest] > tolerance or nearest in matched:
                false += 1
            else:
                matched.add(nearest)
                worst = max(worst, float(distance[nearest]))
        missed += len(expected - matched)
        found_total += len(result.detections)
        expected_total += len(expected)
    detail = (f'{found_total} detections in {len(results)} scans, {false} not a distinct post, '
              f'{missed} of {expected_total} fully visible posts missed, worst centre error '
              f'{worst * 1000:.1f} mm')
    return false == 0 and missed == 0, detail


def time_detector(detector: PostDetector, scans: ScanSet, settings: Settings):
    """(median over repeats of the mean seconds per scan, the results of the last repeat)."""
    results = []

    def once() -> float:
        results.clear()
        start = time.perf_counter()
        for ranges in scans.ranges:
            results.append(detector.detect(ranges, scans.angle_min, scans.angle_increment,
                                           scans.range_min, scans.range_max, scans.laser_pose))
        return (time.perf_counter() - start) / len(scans.ranges)

    return _median_of_repeats(once, settings.repeats, settings.warmup), list(results)


def _spread_rows(rows: np.ndarray, count: int) -> np.ndarray:
    return rows[np.linspace(0, len(rows) - 1, count).round().astype(int)]


def bench_detector(trace: Trace, settings: Settings, checks: Checks) -> dict:
    poses = _spread_rows(trace.scan_truth, DETECTOR_POSES)
    out = {}
    circle_results = {}
    for beams in DETECTOR_BEAMS:
        scans = scan_set(beams, poses)
        seconds, results = time_detector(PostDetector(DetectorConfig()), scans, settings)
        out[f'detector_us_{beams}'] = seconds * 1e6
        checks.add(f'detector_{beams}_finds_the_posts', *check_detections(scans, results,
                                                                         'circle_fit'))
        circle_results[beams] = (scans, results)
    scans, circle = circle_results[683]
    seconds, centroid = time_detector(PostDetector(DetectorConfig(method='centroid')), scans,
                                      settings)
    out['centroid_us_683'] = seconds * 1e6
    checks.add('centroid_683_finds_the_posts', *check_detections(scans, centroid, 'centroid'))
    same = all([(d.first_beam, d.last_beam) for d in a.detections]
               == [(d.first_beam, d.last_beam) for d in b.detections]
               for a, b in zip(circle, centroid))
    checks.add('centroid_accepts_the_same_clusters', same,
               'circle_fit and centroid accept the same beam runs in every scan')
    out['detector_scans'] = len(poses)
    return out


# --- scaling --------------------------------------------------------------------------------------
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


def reference_association(ekf: LandmarkEkf, z) -> tuple[str, int]:
    """The gated nearest-neighbour rule of EkfConfig (mahalanobis), by brute force with
    matrices: S = H P H^T + R and d2 = y^T S^-1 y for every post."""
    config, x, P = ekf.config, ekf.x[:3], ekf.P[:3, :3]   # H is zero on any scale states
    R = config.measurement_covariance
    d2 = np.full(len(ekf.posts), math.inf)
    for i, post in enumerate(ekf.posts):
        H = measurement_jacobian(x, post)
        h = measurement_model(x, post)
        y = np.array([z[0] - h[0], wrap_angle(z[1] - h[1])])
        d2[i] = y @ np.linalg.solve(H @ P @ H.T + R, y)
    order = np.argsort(d2)
    best, runner_up = int(order[0]), float(d2[order[1]]) if len(order) > 1 else math.inf
    if d2[best] > config.gate_threshold:
        return REJECTED, best
    if runner_up < d2[best] + config.ambiguity_margin:
        return AMBIGUOUS, best
    return ACCEPTED, best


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

        ekf_us[n] = _median_of_repeats(once, settings.repeats, settings.warmup) * 1e6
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
    origins = [compose(p, lidar.mount) for p in _spread_rows(trace.truth, CAST_POSES)]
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

        cast_us[n] = _median_of_repeats(once, settings.repeats, settings.warmup) * 1e6
        for (x, y, yaw), got in zip(origins, ranges):
            want = _reference_cast(x, y, yaw + angles[::17], circles, lidar.range_max)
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


def _reference_cast(ox: float, oy: float, angles, circles, max_range: float) -> np.ndarray:
    """Nearest positive root of |o + t d - c| = r per beam, scalar textbook formula."""
    out = np.full(len(angles), math.inf)
    for k, angle in enumerate(angles):
        dx, dy = math.cos(angle), math.sin(angle)
        for cx, cy, r in circles:
            fx, fy = ox - cx, oy - cy
            b = dx * fx + dy * fy
            c = fx * fx + fy * fy - r * r
            disc = b * b - c
            if disc < 0.0:
                continue
            t = -b - math.sqrt(disc)
            if t >= 0.0 and t < out[k]:
                out[k] = t
    out[out > max_range] = math.inf
    return out


# --- the DDS graph --------------------------------------------------------------------------------
class _Sink:
    """Keeps the node set's output (prefixed lines) instead of mixing it into ours."""

    def __init__(self, keep: int = 200):
        self.lines: list[str] = []
        self.keep = keep

    def write(self, text: str) -> None:
        self.lines.extend(text.splitlines())
        del self.lines[:-self.keep]

    def flush(self) -> None:
        pass


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def answer_times(scans, outputs, not_before=None) -> list:
    """For each (stamp_ns, received) in scans: the reception time of the first output
    (stamp_ns, received), in reception order, received after it (and after not_before[i]
    when given) with a stamp >= its stamp; None when no output answered it."""
    answers = []
    start = 0
    for i, (stamp, received) in enumerate(scans):
        since = received if not_before is None else max(received, not_before[i])
        while start < len(outputs) and outputs[start][1] < received:
            start += 1   # scans are in reception order, so this only moves forward
        answer = None
        for out_stamp, out_received in outputs[start:]:
            if out_received >= since and out_stamp >= stamp:
                answer = out_received
                break
        answers.append(answer)
    return answers


def first_output_after(scans, outputs, not_before=None) -> list[float]:
    """Latencies [s] of the answered scans (answer_times minus the scan's reception)."""
    return [answer - received for (_, received), answer
            in zip(scans, answer_times(scans, outputs, not_before)) if answer is not None]


def _percentile_ms(values, q: float) -> Optional[float]:
    return float(np.percentile(np.asarray(values) * 1e3, q)) if values else None


def read_rss_mb(pid: int) -> tuple[Optional[float], Optional[float]]:
    """(VmRSS, VmHWM) of a process in MiB from /proc/PID/status; None where unreadable."""
    values = {}
    try:
        with open(f'/proc/{pid}/status') as status:
            for line in status:
                key, _, rest = line.partition(':')
                if key in ('VmRSS', 'VmHWM'):
                    values[key] = int(rest.split()[0]) / 1024.0   # kB -> MiB
    except (OSError, ValueError, IndexError):
        pass
    return values.get('VmRSS'), values.get('VmHWM')


def bench_graph(settings: Settings, checks: Checks, startup_timeout: float = 90.0,
                sync: bool = True, real_time_factor: float = 0.0) -> dict:
    """The five processes of `./omni up --rtf max --pose-source ekf` (lock-step; or, with
    sync=False, on wall time at real_time_factor) and a probe node in this process (its own
    rclpy context, ROS_DOMAIN_ID from the environment, use_sim_time). The probe does not take
    part in lock-step: the graph does not wait for it.

    real_time_factor_seen: sim seconds / wall seconds over the collection, from the scans'
    stamps and receptions. messages_per_sim_s: every message the probe received on every
    topic of the graph (it subscribes to each, raw, as `ros2 topic hz` would), per second of
    sim time; by topic in messages_by_topic.
    graph_latency_ms_*: for every /robot/front_laser/scan the probe receives, the wall time
    (perf_counter, in the probe's callback) from that reception to the reception of the first
    /robot/odometry_ekf received after it whose header stamp >= the scan's header stamp. It
    includes the probe's own reception of both messages and sim-time ordering only: the
    first such output can come from the odometry at the scan's stamp rather than from the
    scan's landmarks. graph_latency_landmarks_ms_*: the same, counted only from the EKF
    output received after the probe received the scan's /landmarks (scans with detections
    only), i.e. an output the EKF sent after it could have used them, still from the scan's
    reception; detector_latency_ms_p50: scan to its /landmarks. rss_mb: VmRSS of each node
    process at the end of collection."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from robmovil_msgs.msg import LandmarkArray
    from sensor_msgs.msg import LaserScan

    from ..launching import NodeSet, system_specs
    from ..nodelogic.lockstep import ACK_TOPIC
    from ..ros import qos
    from ..ros.node_main import make_executor

    domain = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    sink = _Sink()
    scans, outputs, landmarks = [], [], []
    counts: dict = {}
    clock = time.perf_counter
    nodes = NodeSet(system_specs(real_time_factor=real_time_factor, pose_source='ekf',
                                 sync=sync), stdout=sink, stderr=sink)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    result: dict = {}
    try:
        node = rclpy.create_node('bench_probe', context=context,
                                 parameter_overrides=[Parameter('use_sim_time', value=True)])
        executor = make_executor(context=context)
        executor.add_node(node)
        collecting = [False]

        def on_scan(msg):
            if collecting[0]:
                scans.append((_stamp_ns(msg.header.stamp), clock()))

        def on_ekf(msg):
            outputs.append((_stamp_ns(msg.header.stamp), clock()))

        def on_landmarks(msg):
            if collecting[0]:
                landmarks.append((_stamp_ns(msg.header.stamp), clock(), len(msg.landmarks)))

        def count(topic):
            def on_raw(_raw):
                if collecting[0]:
                    counts[topic] = counts.get(topic, 0) + 1
            return on_raw

        # The same QoS as the nodes that consume these topics.
        node.create_subscription(LaserScan, '/robot/front_laser/scan', on_scan, qos.SENSOR)
        node.create_subscription(Odometry, '/robot/odometry_ekf', on_ekf, qos.DEFAULT)
        node.create_subscription(LandmarkArray, '/landmarks', on_landmarks, qos.DEFAULT)
        counted: set = set()

        def subscribe_all():
            """A raw, best-effort, deep subscription to each topic not counted yet."""
            from ..offline.recorder import message_class as _message_class
            for topic, types in node.get_topic_names_and_types():
                if topic in counted or topic in ('/rosout', '/parameter_events'):
                    continue
                if not sync and topic == ACK_TOPIC:
                    continue   # a listener would make the nodes acknowledge on wall time
                counted.add(topic)
                node.create_subscription(
                    _message_class(types[0]), topic, count(topic),
                    QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT),
                    raw=True)

        with nodes:
            deadline = time.monotonic() + startup_timeout
            while not outputs and time.monotonic() < deadline and not nodes.exited():
                executor.spin_once(timeout_sec=0.05)
                subscribe_all()
            if not outputs:
                tail = ' | '.join(sink.lines[-5:])
                checks.add('graph_started', False,
                           f'no /robot/odometry_ekf within {startup_timeout:g} s '
                           f'(exited: {nodes.exited()}); last output: {tail}')
                return {}
            checks.add('graph_started', True, f'domain {domain}')
            # Start-up (discovery, first TF, imports finishing) is not the steady state.
            settle = clock()
            while clock() - settle < settings.graph_settle_seconds and not nodes.exited():
                executor.spin_once(timeout_sec=0.05)
                subscribe_all()
            outputs.clear()
            collecting[0] = True
            start = clock()
            while clock() - start < settings.graph_seconds and not nodes.exited():
                executor.spin_once(timeout_sec=0.05)
            collecting[0] = False
            # Let the outputs answering the last scans arrive (bounded).
            last_stamp = scans[-1][0] if scans else 0
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and not (outputs and outputs[-1][0] >= last_stamp):
                executor.spin_once(timeout_sec=0.05)
            wall = clock() - start
            memory = {name: read_rss_mb(pid) for name, pid in nodes.pids.items()}
            crashed = nodes.exited()
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    mode = 'lock-step' if sync else 'wall time'
    checks.add(f'graph_nodes_ran_and_stopped_cleanly ({mode})', not crashed and nodes.ok,
               '; '.join(nodes.failures()) or 'every node stopped on SIGINT')

    latencies = first_output_after(scans, outputs)
    used = {stamp: received for stamp, received, count in landmarks if count}
    with_landmarks = [(stamp, received) for stamp, received in scans if stamp in used]
    after_landmarks = first_output_after(with_landmarks, outputs,
                                         not_before=[used[stamp] for stamp, _ in with_landmarks])
    scan_of = dict(scans)
    detector = [received - scan_of[stamp] for stamp, received in used.items() if stamp in scan_of]
    checks.add(f'graph_latency_measured ({mode})', len(latencies) >= 0.9 * len(scans) > 0,
               f'{len(latencies)} of {len(scans)} scans answered by an EKF output')
    sim_span = (scans[-1][0] - scans[0][0]) * 1e-9 if len(scans) > 1 else 0.0
    wall_span = scans[-1][1] - scans[0][1] if len(scans) > 1 else 0.0
    # The probe counted from the first scan it collected to the end: the same span, give or
    # take a scan period.
    per_sim_s = {t: n / sim_span for t, n in sorted(counts.items())} if sim_span else {}
    return {
        'sync': sync, 'real_time_factor_asked': real_time_factor or 'max',
        'real_time_factor_seen': sim_span / wall_span if wall_span > 0 else None,
        'messages_per_sim_s': sum(per_sim_s.values()) if per_sim_s else None,
        'messages_by_topic': per_sim_s,
        'latency_ms_p50': _percentile_ms(latencies, 50),
        'latency_ms_p99': _percentile_ms(latencies, 99),
        'latency_ms_max': _percentile_ms(latencies, 100),
        'latency_landmarks_ms_p50': _percentile_ms(after_landmarks, 50),
        'latency_landmarks_ms_p99': _percentile_ms(after_landmarks, 99),
        'detector_latency_ms_p50': _percentile_ms(detector, 50),
        'seconds': wall, 'scans': len(scans), 'answered': len(latencies),
        'rss_mb': {name: rss for name, (rss, _) in memory.items()},
        'rss_peak_mb': {name: hwm for name, (_, hwm) in memory.items()},
        'domain_id': domain}


def graph_figures(lockstep: dict, wall: dict) -> dict:
    """The table's graph keys from the lock-step run and the wall-time one (side by side)."""
    return {'graph_rtf_lockstep': lockstep.get('real_time_factor_seen'),
            'graph_messages_per_sim_s': lockstep.get('messages_per_sim_s'),
            'graph_messages_per_sim_s_wall': wall.get('messages_per_sim_s'),
            'graph_latency_ms_p50': lockstep.get('latency_ms_p50'),
            'graph_latency_ms_p99': lockstep.get('latency_ms_p99'),
            'rss_mb': lockstep.get('rss_mb'),
            'graph': lockstep, 'graph_wall': wall}


# --- everything -----------------------------------------------------------------------------------
def machine_info() -> dict:
    import numpy
    try:
        import filterpy
        filterpy_version = filterpy.__version__
    except ImportError:
        filterpy_version = None
    return {'python': platform.python_version(), 'machine': platform.machine(),
            'system': f'{platform.system()} {platform.release()}',
            'cpus': os.cpu_count(), 'load_average': list(os.getloadavg()),
            'numpy': numpy.__version__, 'filterpy': filterpy_version}


def machine_reference(repeats: int = 5) -> dict:
    """[us] two fixed workloads that say how fast this machine runs the kind of code timed
    here, so figures from different machines (or sessions on a shared one) can be compared:
    'numpy_call', one np.add of two 3-vectors (the per-call overhead that bounds the EKF,
    the detector and the pipeline on these small arrays), and 'python_loop', 1000 float
    multiply-adds in a plain Python loop. Medians of repeats."""
    a, b = np.ones(3), np.full(3, 0.5)
    calls = 20000

    def numpy_call() -> float:
        start = time.perf_counter()
        for _ in range(calls):
            np.add(a, b)
        return (time.perf_counter() - start) / calls * 1e6

    def python_loop() -> float:
        start = time.perf_counter()
        total, x = 0.0, 1.000001
        for _ in range(1000):
            total = total * x + 0.5
        return (time.perf_counter() - start) * 1e6

    return {'numpy_call': _median_of_repeats(numpy_call, repeats, 1),
            'python_loop': _median_of_repeats(python_loop, repeats * 20, 5)}


def run(settings: Settings | None = None, graph: bool = True,
        progress: Callable[[str], None] | None = None) -> dict:
    """Every benchmark; a dict with KEYS (graph ones None without graph), extra figures,
    'checks' ({name: {passed, detail}}), 'checks_passed', 'machine' and 'settings'."""
    settings = Settings() if settings is None else settings
    say = progress or (lambda _text: None)
    checks = Checks()
    results: dict = {key: None for key in KEYS}
    machine = machine_info()
    machine['reference_us'] = machine_reference()
    say('pipeline: one lap of the square, EKF feedback')
    figures, trace = bench_pipeline(settings, checks)
    results.update(figures)
    if settings.profile_when_short and not goal_met('pipeline_rtf', results['pipeline_rtf']):
        say('pipeline short of its goal: profiling one lap')
        results['pipeline_profile'] = profile_pipeline()
    say('EKF and filterpy on the recorded lap')
    results.update(bench_ekf(trace, settings, checks))
    say('detector at 683 and 2880 beams')
    results.update(bench_detector(trace, settings, checks))
    say('scaling with 16, 64, 256 posts')
    results.update(bench_scaling(trace, settings, checks))
    say('global localization: search per scan, tracking with the global layer')
    from .localization import localization_figures
    results['localization'] = localization_figures()
    if graph:
        domain = os.environ.get('ROS_DOMAIN_ID', '0 (ROS_DOMAIN_ID unset: shared default)')
        say(f'DDS graph in lock-step, as fast as it goes, for {settings.graph_seconds:g} s, '
            f'domain {domain}')
        lockstep = bench_graph(settings, checks)
        say(f'DDS graph on wall time at {WALL_RTF:g}x for {settings.graph_seconds:g} s')
        wall = bench_graph(settings, checks, sync=False, real_time_factor=WALL_RTF)
        results.update(graph_figures(lockstep, wall))
    machine['load_average_end'] = list(os.getloadavg())
    results.update({'checks': checks.results, 'checks_passed': checks.passed,
                    'machine': machine, 'settings': dataclasses.asdict(settings),
                    'graph_run': graph})
    return results


def goal_met(key: str, value) -> Optional[bool]:
    """True/False against issue 8's goal for key, None when it has none (or no value)."""
    if key not in GOALS or value is None:
        return None
    comparison, goal = GOALS[key]
    return value >= goal if comparison == '>=' else value <= goal
