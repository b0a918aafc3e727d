"""Global localization (core/ekf/search/): the pair index, the scanner's
visibility model, the search (exact recovery from noise-free detections, seeded noise
statistics, outliers, a symmetric map), the scan likelihood and its Occam factor."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import measurement_model
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import wrap_angle
from modelo_omnidireccional.core.ekf.search import (
    GlobalSearch, PairIndex, ScannerModel, ScoringConfig, SearchConfig,
    joint_innovation_log_det, predict_measurements, scan_log_likelihood)
from modelo_omnidireccional.core.metrics import averaged_chi2_bounds
from modelo_omnidireccional.sim import DEFAULT_POSTS
from modelo_omnidireccional.sim.world import load_world, worlds_directory

POSTS = np.array(DEFAULT_POSTS, dtype=float)
SCANNER = ScannerModel()


def symmetric_posts():
    """The 16 posts of the shipped worlds/symmetric.yaml: exactly 4-fold symmetric."""
    return load_world(worlds_directory() / 'symmetric.yaml').world.post_array


def random_pose(rng, half=2.5):
    return np.array([rng.uniform(-half, half), rng.uniform(-half, half),
                     rng.uniform(-math.pi, math.pi)])


def detections_of(pose, posts, scanner=SCANNER, rng=None, search=None):
    """(range, bearing) of the posts the scanner sees from pose, optionally with the search's
    noise model; and the index of each detected post."""
    seen = np.flatnonzero(scanner.visible(pose, posts))
    z = np.array([measurement_model(pose, posts[j]) for j in seen]).reshape(-1, 2)
    if rng is not None:
        R = search.measurement_covariances(z)
        z = z + np.stack([rng.multivariate_normal(np.zeros(2), r) for r in R]).reshape(-1, 2)
    return z, seen


# --- pair index -----------------------------------------------------------------------------

def test_pair_index_holds_every_pair_sorted_and_finds_exactly_those_in_a_range():
    rng = np.random.default_rng(3)
    posts = rng.uniform(-4, 4, size=(12, 2))
    index = PairIndex(posts)
    assert len(index) == 12 * 11 // 2
    assert np.all(np.diff(index.distance) >= 0)
    np.testing.assert_allclose(index.distance, np.hypot(*(posts[index.second]
                                                          - posts[index.first]).T))
    for low, high in ((0.5, 1.0), (2.0, 2.01), (0.0, 20.0), (30.0, 31.0)):
        start, stop = index.within(np.array([low]), np.array([high]))
        found = set(zip(index.first[start[0]:stop[0]].tolist(),
                        index.second[start[0]:stop[0]].tolist()))
        expected = {(i, j) for i in range(12) for j in range(i + 1, 12)
                    if low <= math.dist(posts[i], posts[j]) <= high}
        assert found == expected


# --- visibility -------------------------------------------------------------------------------

def test_visibility_range_field_of_view_and_occlusion():
    scanner = ScannerModel()
    pose = np.array([0.0, 0.0, 0.0])          # laser at (0.2736, 0) facing +x
    posts = np.array([[3.0, 0.0],              # ahead: visible
                      [5.0, 0.0],              # behind the first on the same ray: hidden
                      [-3.0, 0.0],             # behind the robot: outside the 240 deg view
                      [0.27, 6.0],             # 6 m away: beyond visible_range_max
                      [0.2736 + 2.0 * math.cos(math.radians(110)),
                       2.0 * math.sin(math.radians(110))],   # 110 deg: inside the margin
                      [0.2736 + 2.0 * math.cos(math.radians(118)),
                       2.0 * math.sin(math.radians(118))]])  # 118 deg: in the margin
    assert scanner.visible(pose, posts).tolist() == [True, False, False, False, True, False]
    assert scanner.missed(pose, posts, [0]) == 1          # post 4 not seen
    assert scanner.missed(pose, posts, [0, 4]) == 0
    assert scanner.missed(pose, posts, []) == 2


def test_counting_the_visible_posts_over_many_poses_is_visible_pose_by_pose():
    """Visibility.count_visible (every pose at once, with a table of which post hides which,
    for the average pose's count) against the per-pose visible() it stands for: equal on random maps, close post pairs included, random
    scanner windows, mounts and post radii, and random poses."""
    import dataclasses
    from modelo_omnidireccional.core.ekf.search.visibility import Visibility
    rng = np.random.default_rng(5)
    for trial in range(40):
        posts = rng.uniform(-4.0, 4.0, (int(rng.integers(2, 30)), 2))
        if trial % 3 == 0:
            posts[1] = posts[0] + rng.normal(0.0, 0.05, 2)
        scanner = dataclasses.replace(
            ScannerModel(), angle_min=float(-rng.uniform(0.3, 3.1)),
            angle_max=float(rng.uniform(0.3, 3.1)), visible_range_max=float(rng.uniform(1, 8)),
            post_radius=float(rng.uniform(0.02, 0.3)), laser_x=float(rng.uniform(-0.2, 0.2)),
            laser_yaw=float(rng.uniform(-0.5, 0.5)))
        visibility = Visibility(scanner, posts)
        poses = np.column_stack([rng.uniform(-5, 5, (300, 2)), rng.uniform(-4, 4, 300)])
        expected = sum(int(np.count_nonzero(visibility.visible(p))) for p in poses)
        assert visibility.count_visible(poses) == expected
        # The occlusion table in other blocks, and given (as the average view keeps it).
        table = visibility.occluders(visibility.sensor_positions(poses), pairs=50)
        assert visibility.count_visible(poses, table) == expected


def test_missed_counts_the_visible_posts_not_seen_on_random_poses():
    rng = np.random.default_rng(11)
    for _ in range(500):
        pose = random_pose(rng, 3.0)
        visible = SCANNER.visible(pose, POSTS)
        seen = [j for j in np.flatnonzero(visible) if rng.random() < 0.6] \
            + rng.integers(0, len(POSTS), size=2).tolist()
        expected = visible.copy()
        expected[seen] = False
        assert SCANNER.missed(pose, POSTS, seen) == int(expected.sum())


def test_scanner_for_a_short_range_scanner():
    scanner = ScannerModel.for_scanner(-math.pi / 2, math.pi / 2, 0.01, 3.0)
    assert scanner.visible_range_max == pytest.approx(2.6)
    assert scanner.field_of_view == pytest.approx(math.pi)


# --- search ---------------------------------------------------------------------------------

def test_noise_free_detections_give_the_exact_pose_and_pairing():
    rng = np.random.default_rng(5)
    search = GlobalSearch(POSTS)
    for _ in range(40):
        pose = random_pose(rng)
        z, seen = detections_of(pose, POSTS)
        if len(z) < 3:
            continue
        result = search.search(z)
        assert len(result.candidates) == 1
        best = result.candidates[0]
        np.testing.assert_allclose(best.pose[:2], pose[:2], atol=1e-9)
        assert abs(wrap_angle(best.pose[2] - pose[2])) < 1e-9
        assert best.pairing.tolist() == seen.tolist()
        assert best.chi2 < 1e-12 and best.missed == 0


def test_residual_chi2_and_least_squares_covariance_are_consistent_under_the_noise_model():
    """Detections drawn from the search's own R: the joint chi^2 of the true pairing is
    chi^2(2n - 3), and the pose error's NEES under the LS covariance chi^2(3)."""
    rng = np.random.default_rng(7)
    search = GlobalSearch(POSTS)
    chi2_normalised, nees = [], []
    while len(nees) < 300:
        pose = random_pose(rng)
        z, seen = detections_of(pose, POSTS, rng=rng, search=search)
        if len(z) < 4:
            continue
        best = search.search(z).candidates[0]
        assert best.pairing.tolist() == seen.tolist()
        chi2_normalised.append(best.chi2 / best.dof)
        error = best.pose - pose
        error[2] = wrap_angle(error[2])
        nees.append(error @ np.linalg.solve(best.covariance, error))
    low, high = averaged_chi2_bounds(len(nees), 3, 0.99)
    assert low <= np.mean(nees) <= high
    # Normalised chi^2 has mean 1; its spread depends on each run's dof (>= 5 here).
    assert 0.85 <= np.mean(chi2_normalised) <= 1.15


def test_an_outlier_detection_is_left_unpaired():
    rng = np.random.default_rng(8)
    search = GlobalSearch(POSTS)
    for _ in range(20):
        pose = random_pose(rng)
        z, seen = detections_of(pose, POSTS, rng=rng, search=search)
        if len(z) < 4:
            continue
        clutter = np.array([[rng.uniform(0.5, 3.0), rng.uniform(-1.5, 1.5)]])
        result = search.search(np.vstack((z, clutter)))
        best = result.candidates[0]
        assert math.dist(best.pose[:2], pose[:2]) < 0.02
        assert best.pairing[-1] == -1
        assert best.pairing[:-1].tolist() == seen.tolist()


def test_too_few_or_invalid_detections_give_no_candidate():
    search = GlobalSearch(POSTS)
    assert search.search(np.zeros((0, 2))).candidates == ()
    assert search.search([[3.0, 0.1]]).candidates == ()
    assert search.search([[3.0, 0.1], [math.nan, 0.2]]).candidates == ()


def test_a_symmetric_map_gives_four_equal_candidates_related_by_quarter_turns():
    posts = symmetric_posts()
    search = GlobalSearch(posts)
    rng = np.random.default_rng(9)
    for _ in range(10):
        pose = random_pose(rng, 2.0)
        z, _ = detections_of(pose, posts, rng=rng, search=search)
        candidates = search.search(z).candidates
        assert len(candidates) == 4
        scores = [c.log_likelihood for c in candidates]
        assert max(scores) - min(scores) < 1e-6
        for k in range(4):
            c, s = round(math.cos(k * math.pi / 2)), round(math.sin(k * math.pi / 2))
            twin = np.array([c * pose[0] - s * pose[1], s * pose[0] + c * pose[1],
                             wrap_angle(pose[2] + k * math.pi / 2)])
            assert any(math.dist(cand.pose[:2], twin[:2]) < 0.03
                       and abs(wrap_angle(cand.pose[2] - twin[2])) < 0.01
                       for cand in candidates)


def test_negative_information_costs_log_one_minus_pd_per_visible_post_not_detected():
    search = GlobalSearch(POSTS)
    pose = np.array([0.4, -0.2, 1.0])
    z, seen = detections_of(pose, POSTS)
    assert len(z) >= 4
    R = search.measurement_covariances(z)
    full = search.refine(z, R, pose, seen.copy())
    # The same scan with the last detection gone: its post is now a missed visible post.
    short = search.refine(z[:-1], R[:-1], pose, seen[:-1].copy())
    assert (full.missed, short.missed) == (0, 1)
    per_detection = (math.log(0.9 / search.scoring.clutter_density(search.scanner))
                     - math.log(2 * math.pi) - 0.5 * math.log(np.linalg.det(R[-1])))
    assert full.log_likelihood - short.log_likelihood == pytest.approx(
        per_detection - math.log(0.1), abs=1e-6)


def test_candidates_outside_the_region_are_not_returned():
    pose = np.array([0.5, 0.3, 0.2])
    z, _ = detections_of(pose, POSTS)
    assert GlobalSearch(POSTS).search(z).candidates
    away = SearchConfig(region=(10.0, 10.0, 12.0, 12.0))
    assert GlobalSearch(POSTS, away).search(z).candidates == ()


@pytest.mark.parametrize('changes, field', [
    (dict(range_std=0.0), 'range_std'), (dict(bearing_std=-1.0), 'bearing_std'),
    (dict(joint_probability=1.0), 'joint_probability'), (dict(min_pairings=1), 'min_pairings'),
    (dict(max_candidates=0), 'max_candidates'), (dict(region=(0, 0, -1, 1)), 'region'),
    (dict(inlier_slack=-1), 'inlier_slack'),
])
def test_search_config_refuses_invalid_values_naming_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        SearchConfig(**changes)


@pytest.mark.parametrize('cls, changes, field', [
    (ScannerModel, dict(angle_max=-3.0), 'angle_max'),
    (ScannerModel, dict(visible_range_max=0.05), 'visible_range_max'),
    (ScoringConfig, dict(detection_probability=1.0), 'detection_probability'),
    (ScoringConfig, dict(false_detections_per_scan=0.0), 'false_detections_per_scan'),
])
def test_scanner_and_scoring_refuse_invalid_values(cls, changes, field):
    with pytest.raises(ConfigError, match=field):
        cls(**changes)


# --- likelihood -------------------------------------------------------------------------------

def test_scan_log_likelihood_closed_form():
    scoring, scanner = ScoringConfig(), ScannerModel()
    lam = scoring.false_detections_per_scan / (scanner.visible_range_max * scanner.field_of_view)
    assert scoring.clutter_density(scanner) == pytest.approx(lam)
    value = scan_log_likelihood(3, 4.0, -60.0, 2, scoring, scanner)
    expected = (3 * (math.log(0.9 / lam) - math.log(2 * math.pi)) - 0.5 * (4.0 - 60.0)
                + 2 * math.log(0.1))
    assert value == pytest.approx(expected, rel=1e-12)
    # Each missed post costs log(1 - P_D); each explained detection is worth the rest.
    assert scan_log_likelihood(3, 4.0, -60.0, 3, scoring, scanner) - value == \
        pytest.approx(math.log(0.1))


def test_joint_innovation_log_det_matches_the_dense_form_and_the_determinant_lemma():
    rng = np.random.default_rng(12)
    pose = np.array([0.3, -0.4, 0.7])
    posts = POSTS[:5]
    A = rng.normal(size=(3, 3))
    P = A @ A.T * 1e-3 + np.eye(3) * 1e-4
    R = np.stack([np.diag([0.005 ** 2, 0.002 ** 2])] * 5)
    value = joint_innovation_log_det(pose, P, posts, R)
    _, H = predict_measurements(pose, posts)
    Hs = H.reshape(-1, 3)
    R_joint = np.zeros((10, 10))
    for i in range(5):
        R_joint[2 * i:2 * i + 2, 2 * i:2 * i + 2] = R[i]
    S = Hs @ P @ Hs.T + R_joint
    assert value == pytest.approx(np.linalg.slogdet(S)[1], rel=1e-12)
    # det S = det R det P / det P_post, P_post = (P^-1 + H^T R^-1 H)^-1.
    P_post = np.linalg.inv(np.linalg.inv(P) + Hs.T @ np.linalg.inv(R_joint) @ Hs)
    lemma = (np.linalg.slogdet(R_joint)[1] + np.linalg.slogdet(P)[1]
             - np.linalg.slogdet(P_post)[1])
    assert value == pytest.approx(lemma, rel=1e-9)


def test_predicted_measurements_and_jacobians_match_the_ekf():
    from modelo_omnidireccional.core.ekf import measurement_jacobian
    pose = np.array([0.3, -0.4, 2.9])
    h, H = predict_measurements(pose, POSTS)
    for j, post in enumerate(POSTS):
        expected = measurement_model(pose, post)
        assert h[j, 0] == pytest.approx(expected[0], abs=1e-12)
        assert abs(wrap_angle(h[j, 1] - expected[1])) < 1e-12
        np.testing.assert_allclose(H[j], measurement_jacobian(pose, post), atol=1e-12)


def test_the_pairing_in_blocks_gives_the_same_candidates(monkeypatch):
    from modelo_omnidireccional.core.ekf.search import search as module
    rng = np.random.default_rng(13)
    search = GlobalSearch(POSTS)
    scans = []
    while len(scans) < 5:
        pose = random_pose(rng)
        z, _ = detections_of(pose, POSTS, rng=rng, search=search)
        if len(z) >= 3:
            scans.append(z)
    whole = [search.search(z) for z in scans]
    monkeypatch.setattr(module, '_BLOCK_ELEMENTS', 50)      # a few candidates per block
    for z, expected in zip(scans, whole):
        result = search.search(z)
        assert result.raw_candidates == expected.raw_candidates
        assert len(result.candidates) == len(expected.candidates)
        for a, b in zip(result.candidates, expected.candidates):
            np.testing.assert_array_equal(a.pose, b.pose)
            assert a.pairing.tolist() == b.pairing.tolist()
