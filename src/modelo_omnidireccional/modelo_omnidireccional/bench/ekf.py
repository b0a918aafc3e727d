"""The landmark EKF replayed on a recorded lap, timed and checked against filterpy."""
from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np

from ..core.ekf import ACCEPTED, EkfConfig, LandmarkEkf
from ..offline.pipeline import Trace
from .common import Checks, GOALS, Settings
from .references import posterior_difference, run_filterpy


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
    # the same data: the per-landmark budget applies to it as well.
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
