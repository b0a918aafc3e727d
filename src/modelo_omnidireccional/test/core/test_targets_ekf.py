"""The EKF's targets, measured on the in-process pipeline: the landmark EKF on the simulator
(default slip: ground truth / odometry 0.98 x, 0.90 y, 1.10 yaw plus random slip; 16 posts;
circle-fit detections), the robot driven open loop by constant twists for 60 s.

The twists are chosen so the TRUE path (slip included) is a circle through the start pose
(-2, 2) facing +y, moving 45 degrees to the right of its heading: about 2.4 m around
(-0.3, 0.3) (even runs) or 2.0 m around (-0.6, 0.6) (odd runs), ~0.25 m/s, among the posts.

Consistency: for each run the NEES (3 DoF) is averaged over the run (20 Hz rows) and the NIS
(2 DoF) over its accepted updates; the mean of those over the 20 runs is compared with the
two-sided 95 % bounds of the mean of 20 independent chi^2 samples (chi2(20 d) / 20). Time
averages of a consistent filter vary less than single samples, so these bounds are on the
wide side: they catch a covariance that is wrong by a factor (the usual failure) rather than
by a few per cent.
"""
import dataclasses
import math

import numpy as np
import pytest

from modelo_omnidireccional.core import metrics
from modelo_omnidireccional.core.ekf import EkfConfig, measurement_model
from modelo_omnidireccional.core.geometry import wrap_angle
from modelo_omnidireccional.offline.pipeline import (EstimatorSpec, PipelineConfig, replay_estimator,
                                                  run_pipeline)
from modelo_omnidireccional.sim import FaultConfig, SimConfig, SlipConfig
from modelo_omnidireccional.sim.config import Kick
from modelo_omnidireccional.sim.world import config_from_dict
from modelo_omnidireccional.experiments.ekf import world_with_few_posts

from ..parallel import run_pipelines

RUNS = 20
DURATION = 60.0   # [s]
# Commanded (vx [m/s], vy [m/s], wz [rad/s]); slip turns (0.180, -0.196) into ~(0.177, -0.177).
CIRCLE_2_4 = (0.180, -0.196, -0.0947)
CIRCLE_2_0 = (0.180, -0.196, -0.1136)
# The measurement and process noise that match the simulator's circle-fit detections
# (range error std ~5 mm, bearing ~2 mrad, measured against the truth on these runs) and,
# WITHOUT scale estimation, its systematic slip as a random walk (noise_per_distance 0.15x
# the values that covered it, (0.03, 0.10, 0.10)): NEES ~3 on these runs, but ~1000 where
# few posts are seen (test_few_posts_*). The default is the same R and process noise with
# the odometry scales estimated.
MATCHED = dict(range_std=0.005, bearing_std=0.002, noise_per_distance=(0.0045, 0.015, 0.015),
               estimate_odometry_scale=False)
# The default before scale estimation: the seed's R and a per-distance noise for the slip.
UNESTIMATED_SLIP = dict(range_std=0.1, bearing_std=math.radians(5.0),
                        noise_per_distance=(0.03, 0.10, 0.10), estimate_odometry_scale=False)
ESTIMATORS = (
    EstimatorSpec('matched', EkfConfig(**MATCHED)),
    EstimatorSpec('seed', EkfConfig.seed()),
)
ORIGIN_RUNS = 5   # the seed's filter started at the map origin, replayed on the first runs
NEES_BOUNDS = metrics.averaged_chi2_bounds(RUNS, 3)   # (2.02, 4.16)
NIS_BOUNDS = metrics.averaged_chi2_bounds(RUNS, 2)    # (1.22, 2.97)


def circle_config(run: int, **changes) -> PipelineConfig:
    twist = CIRCLE_2_4 if run % 2 == 0 else CIRCLE_2_0
    values = dict(seed=run, control='schedule', twist_schedule=((0.0,) + twist,),
                  duration=DURATION, extra_estimators=ESTIMATORS)
    values.update(changes)
    return PipelineConfig(**values)


@pytest.fixture(scope='module')
def runs():
    return run_pipelines(circle_config(run) for run in range(RUNS))


def inside_post_ring(xy, posts):
    """Whether each point lies inside the polygon of the posts taken in order of angle
    about the map origin (even-odd rule)."""
    ring = posts[np.argsort(np.arctan2(posts[:, 1], posts[:, 0]))]
    a, b = ring, np.roll(ring, -1, axis=0)
    x, y = xy[:, None, 0], xy[:, None, 1]
    straddles = (a[:, 1] > y) != (b[:, 1] > y)
    crossing_x = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return np.count_nonzero(straddles & (x < crossing_x), axis=1) % 2 == 1


def time_averaged_nees(trace, name):
    estimate = trace.estimates[name]
    return float(np.mean(metrics.nees(estimate.pose, trace.truth, estimate.covariance)))


def run_average(runs, statistic):
    return float(np.mean([statistic(trace) for trace in runs]))


def test_the_circles_stay_among_the_posts_and_see_them(runs):
    """Precondition of every figure below: the robot neither leaves the posts nor drives
    through one, and sees several posts in every scan."""
    for trace in runs:
        xy = trace.truth[:, :2]
        clearance = np.min(np.hypot(xy[:, None, 0] - trace.posts[None, :, 0],
                                    xy[:, None, 1] - trace.posts[None, :, 1]))
        assert clearance > 0.45
        assert np.all(inside_post_ring(xy, trace.posts))
        assert trace.duration == pytest.approx(DURATION)
        assert np.mean(trace.scan_detections) > 4.0 and np.min(trace.scan_detections) >= 2


def test_ekf_rmse_meets_its_targets_while_odometry_drifts(runs):
    """Default EkfConfig: position RMSE <= 0.05 m and yaw RMSE <= 0.03 rad in EVERY run
    (measured: 0.0027-0.0031 m, 0.0027-0.0029 rad); odometry alone drifts by ~1 m RMSE."""
    for trace in runs:
        ekf = trace.ekf.pose
        assert metrics.position_rmse(ekf, trace.truth) <= 0.05
        assert metrics.yaw_rmse(ekf, trace.truth) <= 0.03
        odometry = metrics.position_rmse(trace.odom_map, trace.truth)
        assert odometry > 0.5
        assert odometry > 20.0 * metrics.position_rmse(ekf, trace.truth)


def test_the_seed_filter_works_from_the_start_pose_and_fails_from_the_origin(runs):
    """EkfConfig.seed() on the same runs. From the right start pose it tracks (its huge Q
    makes it follow the accurate detections; measured 0.004 m RMSE). Started at the map
    origin, as the seed's node did, its unguarded L1 association never recovers (measured
    4.0-4.7 m RMSE; the seed's recording reported 2.6 m)."""
    for trace in runs:
        assert metrics.position_rmse(trace.estimates['seed'].pose, trace.truth) <= 0.05
        np.testing.assert_allclose(trace.estimates['seed'].initial_pose[:2], (-2.0, 2.0),
                                   atol=0.01)
    for trace in runs[:ORIGIN_RUNS]:
        # The recorded odometry and landmarks of the run, fed to the seed's filter offline
        # (replay_estimator reproduces an in-run estimator exactly: test_pipeline.py).
        origin = replay_estimator(trace, EkfConfig.seed(), initial_pose=(0.0, 0.0, 0.0))
        np.testing.assert_array_equal(origin.initial_pose, 0.0)
        assert metrics.position_rmse(origin.pose, trace.truth) > 1.0


def test_default_ekf_nees_is_consistent(runs):
    """Default EkfConfig (odometry scales estimated, the detector's R): measured 2.49 in the
    bounds [2.02, 4.16]. Before scale estimation the default (seed's R, per-distance noise)
    measured 0.41."""
    nees = run_average(runs, lambda trace: time_averaged_nees(trace, 'ekf'))
    assert NEES_BOUNDS[0] <= nees <= NEES_BOUNDS[1]


def test_default_ekf_nis_is_consistent(runs):
    """Measured 1.63 in [1.22, 2.97] (a 99 % gate lowers a consistent filter's mean NIS to
    1.91); with the seed's R it was 0.015."""
    nis = run_average(runs, lambda trace: float(np.mean(trace.ekf.nis)))
    assert NIS_BOUNDS[0] <= nis <= NIS_BOUNDS[1]


def test_default_ekf_learns_the_simulators_odometry_scales(runs):
    """The scale states converge to the simulator's ground truth / odometry factors
    (0.98, 0.90, 1.10): over the 20 runs the mean final estimate is within 3 standard errors
    of them (measured 0.980, 0.901, 1.097; spread 0.006, 0.003, 0.017) and every run
    within 0.06 (the prior is 1 +- 0.1)."""
    truth = SlipConfig().scales
    final = np.array([trace.ekf.scales[-1] for trace in runs])
    assert np.all(np.abs(final - truth) < 0.06)
    standard_error = final.std(axis=0, ddof=1) / math.sqrt(len(runs))
    assert np.all(np.abs(final.mean(axis=0) - truth) < 3.0 * standard_error + 1e-3)
    # y and yaw, 10 % off, are learnt in every run; x is only 2 % off.
    assert np.all(np.abs(final[:, 1:] - truth[1:]) < 0.5 * np.abs(1.0 - truth[1:]))


FEW_POSTS_RUNS = 4


def test_few_posts_world_the_default_stays_consistent_where_a_random_walk_does_not():
    """The world without the posts east of x = 0.5 m, 90 s on the first circle: long
    stretches see one or two posts. MATCHED (the same R and noise, slip as a random walk)
    is badly over-confident there (measured run-averaged NEES ~1000-4500); the default,
    which estimates the scales, stays near 3 DoF (measured 2.5 over 20 runs; peaks ~24)
    and more accurate (measured ~0.02 m RMSE vs ~0.17 m)."""
    sim = config_from_dict(world_with_few_posts())
    traces = run_pipelines(circle_config(run, sim=sim, duration=90.0,
                                         extra_estimators=(ESTIMATORS[0],))
                           for run in range(FEW_POSTS_RUNS))
    default = run_average(traces, lambda trace: time_averaged_nees(trace, 'ekf'))
    matched = run_average(traces, lambda trace: time_averaged_nees(trace, 'matched'))
    assert default < 6.0          # 3 DoF: not in the hundreds, nor even far off
    assert matched > 100.0
    for trace in traces:
        assert metrics.position_rmse(trace.ekf.pose, trace.truth) < 0.05
        assert metrics.yaw_rmse(trace.ekf.pose, trace.truth) < 0.03


def test_matched_noise_ekf_is_consistent_and_accurate(runs):
    """The filter's structure is consistent once R and Q match the simulator (measured: NEES
    3.03, NIS 1.71; a 99 % gate alone lowers the expected NIS of a consistent filter to 1.91),
    and then even more accurate (measured 0.0034 m, 0.0029 rad)."""
    nees = run_average(runs, lambda trace: time_averaged_nees(trace, 'matched'))
    nis = run_average(runs, lambda trace: float(np.mean(trace.estimates['matched'].nis)))
    assert NEES_BOUNDS[0] <= nees <= NEES_BOUNDS[1]
    assert NIS_BOUNDS[0] <= nis <= NIS_BOUNDS[1]
    for trace in runs:
        matched = trace.estimates['matched']
        assert metrics.position_rmse(matched.pose, trace.truth) <= 0.01
        assert metrics.yaw_rmse(matched.pose, trace.truth) <= 0.01
        # About the 1 % a 99 % gate should refuse, not a filter fighting its measurements.
        refused = matched.rejected + matched.ambiguous
        assert refused <= 0.03 * (refused + matched.nis.size)


def test_the_seed_q_is_far_from_consistent(runs):
    """The seed's Q (0.05 m, 2 deg per 20 Hz step) is ~1000x the real slip: NEES ~0.01."""
    nees = run_average(runs, lambda trace: time_averaged_nees(trace, 'seed'))
    assert nees < 0.1 * NEES_BOUNDS[0]


def test_covariance_grows_without_posts_and_shrinks_on_reacquisition():
    """No scan from 20 s to 25 s (sim fault): P grows every step of the gap, the estimate
    drifts with odometry only, and the first scans after it pull both back."""
    sim = SimConfig(faults=FaultConfig(scan_dropouts=((20.0, 25.0),)))
    trace = run_pipeline(circle_config(0, sim=sim, duration=30.0, extra_estimators=()))
    ekf = trace.ekf
    assert not np.any((ekf.update_t >= 20.0) & (ekf.update_t <= 25.0))
    spread = np.trace(ekf.covariance[:, :2, :2], axis1=1, axis2=2)   # [m^2]
    t = trace.t
    gap = (t > 20.0 - 1e-9) & (t < 25.1 - 1e-9)
    assert np.all(np.diff(spread[gap]) > 0.0)
    before = spread[np.searchsorted(t, 19.95)]
    worst = spread[gap].max()
    assert worst > 10.0 * before
    after = spread[np.searchsorted(t, 26.0)]
    assert after < 2.0 * before
    errors = metrics.position_errors(ekf.pose, trace.truth)
    assert errors[gap].max() > 3.0 * errors[t < 20.0].max()     # odometry-only drift
    assert errors[t >= 26.0].max() < 0.03


def test_seed_filter_matches_filterpy_on_a_recorded_sequence(runs):
    """The seed's filter as run by the pipeline (odometry twist x dt, per-step Q, L1
    association, scans on arrival) against filterpy's ExtendedKalmanFilter replaying the
    same recorded odometry and landmarks: same posterior at every odometry row, to 1e-9."""
    pytest.importorskip('filterpy')
    from modelo_omnidireccional.bench.references import FilterpySeedEkf

    trace = runs[0]
    seed = trace.estimates['seed']
    posts = trace.posts
    theirs = FilterpySeedEkf(EkfConfig.seed(), seed.initial_pose)
    scans = {round(stamp, 6): landmarks for stamp, landmarks in zip(trace.scan_t, trace.landmarks)}
    updates = 0
    for row, stamp in enumerate(trace.t):
        if row > 0:
            theirs.predict(trace.odom_twist[row] * (stamp - trace.t[row - 1]))
        for z in scans.get(round(stamp, 6), ()):
            expected = np.array([measurement_model(theirs.x, p) for p in posts])
            score = np.abs(z[0] - expected[:, 0]) + np.abs(wrap_angle(z[1] - expected[:, 1]))
            theirs.update(z, posts[int(np.argmin(score))])
            updates += 1
        x = theirs.x
        np.testing.assert_allclose(seed.pose[row, :2], x[:2], atol=1e-9, rtol=0)
        assert abs(wrap_angle(seed.pose[row, 2] - x[2])) < 1e-9
        np.testing.assert_allclose(seed.covariance[row], theirs.P, atol=1e-9, rtol=0)
    assert updates == seed.nis.size > 3000


def recovery_time(trace, name, t_fault, threshold=0.05):
    """[s] after t_fault until the position error is below threshold for good (inf: never)."""
    error = metrics.position_errors(trace.estimates[name].pose, trace.truth)
    above = np.flatnonzero((trace.t >= t_fault) & (error >= threshold))
    if above.size == 0:
        return 0.0
    return float(trace.t[above[-1] + 1] - t_fault) if above[-1] + 1 < error.size else math.inf


def test_a_kidnapped_filter_reacquires_the_posts():
    """The small kidnapping of the fault scenarios, on the square, EKF in the loop: the robot
    pushed 0.3 m sideways (encoders blind to it), and a 0.5 m push. Most posts then fall
    outside the gate; the default widens its pose covariance after 3 such scans and is back
    under 5 cm within 10 s (measured 0.3 s and 0.4 s); without re-acquisition the same filter stays lost for
    20 s or more (measured 20.0, 24.6 s and never; 0.5 m: never)."""
    never = (EstimatorSpec('never', EkfConfig(reacquire_after_scans=0)),)
    traces = run_pipelines(
        PipelineConfig(sim=dataclasses.replace(SimConfig(), faults=FaultConfig(
            kicks=(Kick(time=30.0, dy=push),))), seed=seed, extra_estimators=never)
        for push, seed in ((0.3, 0), (0.3, 1), (0.3, 2), (0.5, 0)))
    for trace in traces:
        assert trace.done
        assert recovery_time(trace, 'ekf', 30.0) <= 10.0
        assert recovery_time(trace, 'never', 30.0) > 10.0


@pytest.mark.parametrize('dx, dy, dyaw', [(0.7, 0.0, 0.0), (0.0, 0.0, 0.3), (0.3, 0.3, 0.3)],
                         ids=['0.7 m along x', '0.3 rad', '0.3 m, 0.3 m, 0.3 rad'])
def test_reacquisition_envelope(dx, dy, dyaw):
    """Beyond the 0.3 m of the fault scenarios: pushes the re-acquisition still recovers from within 10 s
    (measured 0.55, 0.65 and 0.75 s, seed 0; with reacquire_after_scans=0 none of the three
    ever recovers). Its limit, measured on the same lap and left
    alone (there is no global relocalisation): a 1 m push takes 22.6 s, a 0.6 rad turn 39 s
    with a 3.2 m excursion on the way, and after a 1.5 m push the filter locks onto a wrong
    pose (the posts are a jittered ring, nearly symmetric) and never recovers."""
    kick = FaultConfig(kicks=(Kick(time=30.0, dx=dx, dy=dy, dyaw=dyaw),))
    trace = run_pipeline(PipelineConfig(sim=dataclasses.replace(SimConfig(), faults=kick)))
    assert trace.done
    assert recovery_time(trace, 'ekf', 30.0) <= 10.0
    yaw_error = np.abs(wrap_angle(trace.ekf.pose[-1, 2] - trace.truth[-1, 2]))
    assert yaw_error < 0.02
