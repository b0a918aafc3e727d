"""The simulator's range/bearing landmark sensor (sim/landmarks.py) against its configuration:
detection rate, noise, field of view and range, truth indices, outliers and false landmarks,
occlusion, seeding; its configuration and world-file section; the worlds that go with it;
and its detections reaching the EKF through the pipeline.

Statistical bounds are two-sided at 99.9 % (Clopper-Pearson for proportions, chi-square for
the noise, a Poisson interval for the false landmarks), on seeded runs."""
import dataclasses
import itertools
import math

import numpy as np
import pytest

from modelo_omnidireccional.core import metrics
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import compose, inverse, wrap_angle
from modelo_omnidireccional.offline.pipeline import NOT_APPLIED, PipelineConfig, run_pipeline
from modelo_omnidireccional.sim import (LandmarkSensorConfig, LidarConfig, SimConfig, Simulator,
                                        World, config_from_dict)
from modelo_omnidireccional.sim.landmarks import FALSE, UNMAPPED, measure, visible
from modelo_omnidireccional.sim.world import load_world, worlds_directory

CONFIDENCE = 0.999
SCANS = 3000
CAMERA = LandmarkSensorConfig(enabled=True)
# A robot standing at the default world's centre, facing posts 10, 11, 12 and 13.
STAND = (0.0, 0.0, -2.25)


def standing_scans(sensor, scans=SCANS, seed=3, world=None, pose=None):
    """Scans of a robot that never moves (no command: the pose stays the start pose)."""
    base = SimConfig() if world is None else SimConfig(world=world)
    base = dataclasses.replace(base, initial_pose=STAND if pose is None else pose)
    config = dataclasses.replace(base, lidar=LidarConfig(enabled=False),
                                 landmark_sensor=sensor)
    sim = Simulator(config, seed=seed)
    out = []
    while len(out) < scans:
        sim.advance()
        if sim.landmarks is not None:
            out.append(sim.landmarks)
    return sim, out


def two_sided_binomial(k, n, p):
    low, high = metrics.clopper_pearson(k, n, CONFIDENCE)
    return low <= p <= high


def test_detections_come_at_the_rate_with_stamps_k_over_rate():
    sim, scans = standing_scans(dataclasses.replace(CAMERA, rate=5.0), scans=20)
    assert [s.stamp for s in scans] == [pytest.approx((k + 1) / 5.0, abs=1e-12)
                                        for k in range(20)]


def test_detection_rate_is_the_detection_probability_times_the_inliers():
    sensor = dataclasses.replace(CAMERA, false_per_scan=0.0)
    sim, scans = standing_scans(sensor)
    seen = visible(sensor, sim.pose, sim.config.world.circles())
    assert seen.sum() == 4    # the test needs posts in view
    n = SCANS * int(seen.sum())
    k = sum(int(np.sum(s.truth >= 0)) for s in scans)
    p = sensor.detection_probability * (1.0 - sensor.outlier_probability)
    assert two_sided_binomial(k, n, p), (k, n, p)
    outliers = sum(int(np.sum(s.truth == FALSE)) for s in scans)
    detected = k + outliers
    assert two_sided_binomial(detected, n, sensor.detection_probability)
    assert two_sided_binomial(outliers, detected, sensor.outlier_probability)


def test_noise_has_the_configured_sigma_and_no_bias():
    sensor = dataclasses.replace(CAMERA, outlier_probability=0.0, false_per_scan=0.0)
    sim, scans = standing_scans(sensor)
    x, y, yaw = sim.pose
    posts = sim.posts
    dr, db = [], []
    for scan in scans:
        for r, b, k in zip(scan.ranges, scan.bearings, scan.truth):
            dx, dy = posts[k] - (x, y)
            dr.append(r - math.hypot(dx, dy))
            db.append(wrap_angle(b - (math.atan2(dy, dx) - yaw)))
    dr, db = np.array(dr), np.array(db)
    n = len(dr)
    low, high = metrics.chi2_bounds(n, CONFIDENCE)
    assert low <= np.sum((dr / sensor.range_std) ** 2) <= high
    assert low <= np.sum((db / sensor.bearing_std) ** 2) <= high
    # The means within 3.3 standard errors (99.9 %).
    assert abs(dr.mean()) <= 3.3 * sensor.range_std / math.sqrt(n)
    assert abs(db.mean()) <= 3.3 * sensor.bearing_std / math.sqrt(n)


def test_false_landmarks_are_poisson_at_the_configured_rate_inside_the_fov_and_range():
    sensor = dataclasses.replace(CAMERA, false_per_scan=0.4, outlier_probability=0.0,
                                 mount_x=0.3, mount_y=0.1, mount_yaw=0.2)
    sim, scans = standing_scans(sensor)
    count = sum(int(np.sum(s.truth == FALSE)) for s in scans)
    expected = sensor.false_per_scan * SCANS
    # Poisson: within 3.3 sigma (99.9 %), sigma = sqrt(expected).
    assert abs(count - expected) <= 3.3 * math.sqrt(expected), (count, expected)
    mount = sensor.mount
    for scan in scans:
        for r, b in zip(scan.ranges[scan.truth == FALSE], scan.bearings[scan.truth == FALSE]):
            # The point back in the sensor frame: inside the fov and the range limits.
            px, py, _ = compose(inverse(mount), (r * math.cos(b), r * math.sin(b), 0.0))
            assert sensor.range_min - 1e-9 <= math.hypot(px, py) <= sensor.range_max + 1e-9
            assert sensor.angle_min - 1e-9 <= math.atan2(py, px) <= sensor.angle_max + 1e-9


def test_nothing_outside_the_field_of_view_or_range_is_detected():
    # Posts at every bearing and range around a robot at the origin facing +x.
    rings = [(d * math.cos(a), d * math.sin(a)) for d in (0.3, 1.0, 3.0, 7.5, 8.5, 12.0)
             for a in np.linspace(-math.pi, math.pi, 37)[:-1]]
    world = World(posts=rings)
    sensor = dataclasses.replace(CAMERA, detection_probability=1.0, outlier_probability=0.0,
                                 false_per_scan=0.0, range_min=0.5, mount_x=0.0)
    sim, scans = standing_scans(sensor, scans=30, world=world, pose=(0.0, 0.0, 0.0))
    posts = sim.posts
    d = np.hypot(posts[:, 0], posts[:, 1])
    a = np.arctan2(posts[:, 1], posts[:, 0])
    inside = (d >= 0.5) & (d <= 8.0) & (a >= -0.6) & (a <= 0.6)
    for scan in scans:
        assert sorted(scan.truth.tolist()) == sorted(np.flatnonzero(inside).tolist())


def test_truth_indices_name_the_post_or_the_unmapped_object():
    world = dataclasses.replace(SimConfig().world, cylinders=((-1.5, -2.0, 0.1),))
    sensor = dataclasses.replace(CAMERA, outlier_probability=0.0, false_per_scan=0.0,
                                 range_std=0.01, bearing_std=0.001)
    sim, scans = standing_scans(sensor, scans=200, world=world)
    x, y, yaw = sim.pose
    objects = sim.config.world.circles()[:, :2]
    seen_unmapped = 0
    for scan in scans:
        for r, b, k in zip(scan.ranges, scan.bearings, scan.truth):
            point = (x + r * math.cos(yaw + b), y + r * math.sin(yaw + b))
            nearest = int(np.argmin(np.hypot(*(objects - point).T)))
            if k == UNMAPPED:
                assert nearest == len(sim.posts)     # the cylinder, after the posts
                seen_unmapped += 1
            else:
                assert k == nearest
    assert seen_unmapped > 0


def test_occlusion_hides_an_object_behind_a_nearer_one():
    sensor = dataclasses.replace(CAMERA, mount_x=0.0, occlusion=True)
    circles = np.array([(2.0, 0.0, 0.05), (4.0, 0.01, 0.05), (4.0, 1.0, 0.05)])
    assert visible(sensor, (0.0, 0.0, 0.0), circles).tolist() == [True, False, True]
    assert visible(dataclasses.replace(sensor, occlusion=False), (0.0, 0.0, 0.0),
                   circles).tolist() == [True, True, True]


def test_a_run_is_a_function_of_its_seed_and_the_sensor_changes_no_other_stream():
    _, a = standing_scans(CAMERA, scans=50, seed=11)
    _, b = standing_scans(CAMERA, scans=50, seed=11)
    _, c = standing_scans(CAMERA, scans=50, seed=12)
    same = all(np.array_equal(x.ranges, y.ranges) and np.array_equal(x.truth, y.truth)
               for x, y in zip(a, b))
    assert same
    assert not all(np.array_equal(x.ranges, y.ranges) for x, y in zip(a, c))
    # The LiDAR's ranges and the slip with the landmark sensor on and off: bit for bit.
    plain = Simulator(SimConfig(), seed=5)
    with_sensor = Simulator(dataclasses.replace(SimConfig(), landmark_sensor=CAMERA), seed=5)
    for sim in (plain, with_sensor):
        sim.set_wheel_commands(np.array([3.0, 2.0, 3.0, 2.0]))
    for _ in range(400):
        _, _, s1 = plain.advance()
        _, _, s2 = with_sensor.advance()
        assert (s1 is None) == (s2 is None)
        if s1 is not None:
            assert np.array_equal(s1.ranges, s2.ranges)
    assert np.array_equal(plain.pose, with_sensor.pose)


@pytest.mark.parametrize('changes, field', [
    (dict(detection_probability=1.5), 'detection_probability'),
    (dict(outlier_probability=-0.1), 'outlier_probability'),
    (dict(range_std=math.nan), 'range_std'),
    (dict(false_per_scan=-1.0), 'false_per_scan'),
    (dict(angle_min=0.5, angle_max=0.4), 'angle_max'),
    (dict(range_min=5.0, range_max=4.0), 'range_max'),
    (dict(rate=0.0), 'rate'),
    (dict(enabled='yes'), 'enabled'),
])
def test_bad_configuration_is_refused_naming_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        LandmarkSensorConfig(**changes)


def test_world_files_configure_the_sensor_in_degrees_and_name_bad_keys():
    config = config_from_dict({'landmark_sensor': {
        'enabled': True, 'angle_min_deg': -30.0, 'angle_max_deg': 30.0,
        'bearing_std_deg': 1.0, 'rate': 20.0}})
    sensor = config.landmark_sensor
    assert sensor.enabled and sensor.angle_max == pytest.approx(math.radians(30.0))
    assert sensor.bearing_std == pytest.approx(math.radians(1.0))
    with pytest.raises(ConfigError, match='landmark_sensor.detection_probability'):
        config_from_dict({'landmark_sensor': {'detection_probability': 2.0}})
    with pytest.raises(ConfigError, match='landmark_sensor.fov'):
        config_from_dict({'landmark_sensor': {'fov': 2.0}})
    with pytest.raises(ConfigError, match='landmark_sensor.rate'):
        config_from_dict({'landmark_sensor': {'rate': 30.0}})   # 200 Hz physics: not whole


def clusters_of(posts, link=0.3):
    """Groups of posts linked by distances below `link` [m]."""
    groups, left = [], set(range(len(posts)))
    while left:
        stack, group = [left.pop()], set()
        while stack:
            i = stack.pop()
            group.add(i)
            near = {j for j in left if math.dist(posts[i], posts[j]) < link}
            left -= near
            stack += near
        groups.append(sorted(group))
    return groups


def test_the_clusters_world_has_tight_irregular_clusters():
    world = load_world(worlds_directory() / 'clusters.yaml').world
    posts = world.post_array
    assert len(posts) >= 12
    groups = clusters_of(posts)
    clusters = [g for g in groups if len(g) > 1]
    assert len(clusters) >= 5 and all(len(g) in (2, 3) for g in clusters)
    for g in clusters:
        for i, j in itertools.combinations(g, 2):
            assert 0.15 <= math.dist(posts[i], posts[j]) <= 0.25
    # Between clusters: far more than the noise of a camera-like sensor.
    for a, b in itertools.combinations(groups, 2):
        assert min(math.dist(posts[i], posts[j]) for i in a for j in b) > 1.0
    assert len(world.walls) == 4


@pytest.mark.parametrize('name', ['clusters.yaml', 'sparse.yaml'])
def test_the_new_worlds_are_not_symmetric(name):
    posts = load_world(worlds_directory() / name).world.post_array
    centre = posts.mean(axis=0)
    p = posts - centre
    for angle in (math.pi / 2, math.pi, 3 * math.pi / 2):
        c, s = math.cos(angle), math.sin(angle)
        turned = p @ np.array([[c, s], [-s, c]])
        assert np.max(np.min(np.hypot(*(turned[:, None] - p[None]).transpose(2, 0, 1)),
                             axis=1)) > 0.3
    for mirror in (np.diag([1.0, -1.0]), np.diag([-1.0, 1.0])):
        flipped = p @ mirror
        assert np.max(np.min(np.hypot(*(flipped[:, None] - p[None]).transpose(2, 0, 1)),
                             axis=1)) > 0.3


def test_the_sparse_world_has_six_posts_and_the_start_pose_is_clear():
    config = load_world(worlds_directory() / 'sparse.yaml')
    assert len(config.world.posts) == 6
    for name in ('clusters.yaml', 'sparse.yaml'):
        config = load_world(worlds_directory() / name)
        start = np.array(config.initial_pose[:2])
        assert np.min(np.hypot(*(config.world.post_array - start).T)) > 1.0


def camera_run(**changes):
    sim = dataclasses.replace(SimConfig(), lidar=LidarConfig(enabled=False),
                              landmark_sensor=CAMERA)
    values = dict(sim=sim, duration=8.0, pose_source='truth',
                  ekf_params={'range_std': 0.15, 'bearing_std': 0.013})
    values.update(changes)
    return run_pipeline(PipelineConfig(**values))


def test_the_pipeline_delivers_the_sensor_to_the_ekf_with_truth_and_outcomes():
    trace = camera_run()
    assert len(trace.landmarks) == 80     # 10 Hz for 8 s, no detector in between
    assert len(trace.landmark_truth) == len(trace.landmark_status) == len(trace.landmarks)
    for values, truth, status, post in zip(trace.landmarks, trace.landmark_truth,
                                           trace.landmark_status, trace.landmark_post):
        assert len(values) == len(truth) == len(status) == len(post)
        # float32 on delivery, as DDS carries robmovil_msgs/Landmark.
        assert np.array_equal(values, values.astype(np.float32).astype(float))
        assert set(status) <= {'accepted', 'rejected', 'ambiguous', 'invalid', NOT_APPLIED}
        assert np.all(post[status != 'accepted'] == -1)
    assert sum(int(np.sum(s == 'accepted')) for s in trace.landmark_status) > 0
    # A robot standing (zero twist): the simulator's own scans, float32-rounded, and their truth.
    standing = camera_run(control='schedule')
    sim = Simulator(dataclasses.replace(SimConfig(), lidar=LidarConfig(enabled=False),
                                        landmark_sensor=CAMERA), seed=0)
    k = 0
    while k < len(standing.landmarks):
        sim.advance()
        if sim.landmarks is not None:
            scan = sim.landmarks
            assert np.array_equal(standing.landmarks[k],
                                  scan.detections.astype(np.float32).astype(float))
            assert np.array_equal(standing.landmark_truth[k], scan.truth)
            k += 1


def test_lidar_detections_get_their_truth_from_the_true_pose():
    world = dataclasses.replace(SimConfig().world, cylinders=((-1.2, 3.3, 0.1),))
    trace = run_pipeline(PipelineConfig(sim=SimConfig(world=world), duration=6.0,
                                        pose_source='truth'))
    truth = np.concatenate(trace.landmark_truth)
    assert np.sum(truth >= 0) > 100 and np.sum(truth == UNMAPPED) > 0
    assert np.sum(truth == FALSE) == 0     # the detector reports no false post here
    # A detection named post k lies within 0.15 m of it, placed with the true pose.
    for values, idx, pose in zip(trace.landmarks, trace.landmark_truth, trace.scan_truth):
        for (r, b), k in zip(values, idx):
            if k >= 0:
                point = (pose[0] + r * math.cos(pose[2] + b), pose[1] + r * math.sin(pose[2] + b))
                assert math.dist(point, trace.posts[k]) <= 0.15


def test_ekf_params_are_built_as_the_node_builds_them_and_bad_ones_are_named():
    from modelo_omnidireccional.offline.pipeline import Pipeline
    pipeline = Pipeline(PipelineConfig(duration=1.0, ekf_params={
        'range_std': 0.15, 'bearing_std': 0.013, 'gate_probability': 0.95}))
    ekf = pipeline.ekf_processor.config.ekf
    assert (ekf.range_std, ekf.bearing_std, ekf.gate_probability) == (0.15, 0.013, 0.95)
    with pytest.raises(ConfigError, match="'no_such_parameter'"):
        PipelineConfig(ekf_params={'no_such_parameter': 1.0})
    with pytest.raises(ConfigError, match='range_std'):
        PipelineConfig(ekf_params={'range_std': math.nan})
    with pytest.raises(ConfigError, match='ekf_params and ekf'):
        from modelo_omnidireccional.core.ekf import EkfConfig
        PipelineConfig(ekf=EkfConfig(range_std=0.2), ekf_params={'bearing_std': 0.01})


def test_map_posts_give_the_ekf_a_map_other_than_the_world():
    from modelo_omnidireccional.offline.pipeline import Pipeline
    posts = np.array(SimConfig().world.posts)
    posts[3] += (0.3, 0.0)
    pipeline = Pipeline(PipelineConfig(duration=1.0, map_posts=tuple(map(tuple, posts))))
    assert np.array_equal(pipeline.ekf_processor.posts, posts)
    assert not np.array_equal(pipeline.sim.posts, posts)
    trace = pipeline.run()
    assert np.array_equal(trace.map_posts, posts) and not np.array_equal(trace.posts, posts)
    with pytest.raises(ConfigError, match='map_posts'):
        PipelineConfig(map_posts=((0.0, math.nan),))
