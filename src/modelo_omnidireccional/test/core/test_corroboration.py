"""A second sighting before a risky detection moves the pose (EkfConfig.corroboration_risk):
after a stretch without landmarks a wide prior puts a post in the gate of nearly every false
detection, and one of them pulls the pose metres off; a real landmark is seen again within a
few scans, a false one is not. Seeded statistics on the camera-like landmark sensor of the
simulator (sim/landmarks.py) in the sparse world, the pose truth known exactly (exact
odometry), each compared with the same runs with the check off (corroboration_risk 1)."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import ACCEPTED, AMBIGUOUS_POST, EkfConfig
from modelo_omnidireccional.core.ekf.filter import LandmarkEkf
from modelo_omnidireccional.core.ekf.timeline import EkfLocalizer
from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.sim.landmarks import LandmarkSensorConfig, measure
from modelo_omnidireccional.sim.world import load_world, worlds_directory

WORLD = load_world(worlds_directory() / 'sparse.yaml').world
POSTS = WORLD.post_array
DEFAULT_POSTS = load_world(worlds_directory() / 'default.yaml').world.post_array
CAMERA = LandmarkSensorConfig(enabled=True)
WINDOW = CAMERA.range_max - CAMERA.range_min, CAMERA.angle_max - CAMERA.angle_min


def camera_config(**overrides) -> EkfConfig:
    """The EKF told the camera's noise and detection model (as the robustness experiment
    configures it: clutter = false landmarks plus the outliers of about two detections)."""
    clutter = (CAMERA.false_per_scan + 0.06) / (WINDOW[0] * WINDOW[1])
    return EkfConfig(range_std=CAMERA.range_std, bearing_std=CAMERA.bearing_std,
                     detection_probability=CAMERA.detection_probability,
                     clutter_density=clutter, **overrides)


def run(seed, config, start_error, start_std, camera, duration=10.0, see_posts=True,
        posts=POSTS, start=(-2.0, 0.5, 0.5 * math.pi), twist=(0.15, 0.0, 0.0)):
    """A robot driving with exact odometry (by default north through the sparse world, the
    post at (-1.3, 3.6) the only one in the camera's view), the camera's scans at 10 Hz; the
    EKF starts at the truth plus start_error with covariance diag(start_std^2). Returns
    (t, position error, real-post detections applied so far) per scan."""
    rng = np.random.default_rng(seed)
    truth = np.array(start, dtype=float)
    truth[2] += 0.05 * rng.standard_normal()
    twist = np.asarray(twist, dtype=float)
    ekf = EkfLocalizer(config, compose(truth, start_error), np.diag(np.square(start_std)),
                       posts)
    odom = np.zeros(3)
    circles = np.column_stack((posts, np.full(len(posts), 0.05))) if see_posts \
        else np.zeros((0, 3))
    ekf.on_odometry(0.0, odom, twist)
    out, applied = [], 0
    for k in range(1, int(duration / 0.1) + 1):
        t = round(0.1 * k, 9)
        truth, odom = compose(truth, twist * 0.1), compose(odom, twist * 0.1)
        ekf.on_odometry(t, odom, twist)
        scan = measure(camera, truth, circles, np.arange(len(circles)), t,
                       np.random.default_rng(rng.integers(2 ** 32)))
        result = ekf.on_landmarks(t, scan.detections)
        applied += sum(u.status == ACCEPTED and truth_index >= 0
                       for u, truth_index in zip(result.updates, scan.truth))
        out.append((t, math.hypot(*(ekf.pose[:2] - truth[:2])), applied))
    return np.array(out)


SEEDS = range(20)


def test_false_landmarks_alone_do_not_pull_a_wide_prior():
    """Only false landmarks (0.2 per scan, four times the camera's) for 10 s, the prior 1 m
    wide and right: with the check, no run is pulled more than 5 cm; without it most are
    pulled tens of centimetres to metres (what the check is for)."""
    clutter_only = LandmarkSensorConfig(enabled=True, false_per_scan=0.2)
    worst = {}
    for risk in (1e-3, 1.0):
        config = camera_config(corroboration_risk=risk)
        worst[risk] = [float(run(s, config, (0.0, 0.0, 0.0), (1.0, 1.0, 0.1), clutter_only,
                                 see_posts=False)[:, 1].max()) for s in SEEDS]
    assert max(worst[1e-3]) <= 0.05, worst[1e-3]
    assert sum(w > 0.3 for w in worst[1.0]) >= len(SEEDS) // 2, worst[1.0]


def test_real_landmarks_still_bring_a_wide_prior_back():
    """The camera as simulated (detection probability 0.7, 3 % outliers, false landmarks) in
    the default world (two to four posts in view), the start 0.5 m and 0.1 rad off with a
    prior 0.7 m wide: with the check as without it, every run is within 0.2 m after 2 s and
    0.1 m at the end; the second sighting costs a few scans (the first real detection applied
    within 0.6 s), not the reacquisition."""
    for risk in (1e-3, 1.0):
        config = camera_config(corroboration_risk=risk)
        for seed in SEEDS:
            rows = run(seed, config, (0.4, -0.3, 0.1), (0.7, 0.7, 0.15), CAMERA,
                       posts=DEFAULT_POSTS, start=(0.0, 0.0, 0.5), twist=(0.15, 0.0, 0.05))
            first = rows[np.argmax(rows[:, 2] > 0), 0]
            later = rows[rows[:, 0] >= 2.0, 1]
            assert rows[-1, 2] > 0 and first <= 0.6, (risk, seed, first)
            assert later.max() <= 0.2 and rows[-1, 1] <= 0.1, (risk, seed, later.max())


def test_a_risky_detection_waits_for_a_second_sighting_and_a_safe_one_does_not():
    """The filter's rule itself: one detection of a post under a 1 m prior is risky (its
    clutter probability above 1e-3) and is applied only when corroborated; under a 5 cm
    prior the same detection is safe and is applied either way."""
    config = camera_config()
    post = POSTS[0]
    pose = np.array((post[0] - 3.0, post[1], 0.0))
    z = [(3.0, 0.0)]
    for std, risky in ((1.0, True), (0.05, False)):
        for seen in (False, True):
            ekf = LandmarkEkf(config, pose + (0.1, 0.0, 0.0),
                              np.diag((std ** 2, std ** 2, 0.01)), POSTS)
            before = ekf.x.copy()
            result, = ekf.update_scan(z, corroborated=lambda i: seen)
            applied = not np.array_equal(ekf.x, before)
            assert applied == (seen or not risky), (std, seen, result)
            if risky and not seen:
                assert result.status == AMBIGUOUS_POST and result.post == 0
                assert result.reason.startswith('unconfirmed')


def test_the_second_sighting_is_declared_and_validated():
    """Its three parameters are ekf_node parameters with ranges; invalid values are refused
    with the parameter's name; the seed's preset turns it off."""
    from modelo_omnidireccional.core.errors import ConfigError
    from modelo_omnidireccional.nodelogic import ekf as ekf_logic
    declared = {p.name: p for p in ekf_logic.PARAMS}
    for name in ('corroboration_risk', 'corroboration_window', 'corroboration_sightings'):
        assert declared[name].default == getattr(EkfConfig(), name) and declared[name].range
    assert EkfConfig.seed().corroboration_risk == 1.0
    for field, bad in (('corroboration_risk', -0.1), ('corroboration_risk', 1.5),
                       ('corroboration_risk', math.nan), ('corroboration_window', 0.0),
                       ('corroboration_sightings', 0), ('corroboration_sightings', 1.5)):
        with pytest.raises(ConfigError, match=field):
            EkfConfig(**{field: bad})


def test_detections_that_waited_are_applied_once_their_second_sighting_comes():
    """Under a 1 m prior a post seen in three scans in a row: the first two wait (their
    clutter risk is above the limit), the third has its two earlier sightings; the track then
    replays from the first, so all three inform the pose, in order. The end state is the one
    of the filter that never waits (learned Q off, so the replay and the first application
    are the same arithmetic), to the bit."""
    post = DEFAULT_POSTS[5]
    truth = np.array((post[0], post[1] - 3.0, 0.5 * math.pi))   # the post 3 m ahead
    ends = {}
    for risk in (1e-3, 1.0):
        config = camera_config(corroboration_risk=risk, max_process_noise_scale=1.0)
        ekf = EkfLocalizer(config, compose(truth, (0.3, -0.2, 0.05)),
                           np.diag((1.0, 1.0, 0.01)), DEFAULT_POSTS)
        odom, statuses = np.zeros(3), []
        ekf.on_odometry(0.0, odom, np.zeros(3))
        rng = np.random.default_rng(3)
        for k in range(1, 4):
            t = 0.1 * k
            ekf.on_odometry(t, odom, np.zeros(3))
            z = np.array(measure_truth(truth, post)) + rng.standard_normal(2) * (0.15, 0.013)
            statuses.append(ekf.on_landmarks(t, [z]).updates[0].status)
        ends[risk] = (ekf.filter.x.copy(), ekf.filter.P.copy(), statuses)
    waited, never = ends[1e-3], ends[1.0]
    assert waited[2][:2] == [AMBIGUOUS_POST, AMBIGUOUS_POST] and waited[2][2] == ACCEPTED
    assert never[2] == [ACCEPTED] * 3
    assert np.array_equal(waited[0], never[0]) and np.array_equal(waited[1], never[1])


def measure_truth(pose, post):
    dx, dy = post[0] - pose[0], post[1] - pose[1]
    return math.hypot(dx, dy), math.remainder(math.atan2(dy, dx) - pose[2], 2.0 * math.pi)
