"""The detector's targets, measured on simulator scans: its centre error, recall and false
positives.

Scans are the simulator's own (Simulator.true_ranges' ray casting, cast_rays, and its sensor
model measured_ranges: 1 cm Gaussian range noise, float32 ranges) taken from seeded random
poses spread over the world, so every range and bearing gets covered, which a single
trajectory would not do. The truth is the world's post list; a detection matches a post when
their centres (map) are within MATCH_RADIUS. Distances are from the laser to the post centre.
"""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.detector import DetectorConfig, PostDetector
from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.sim import (cast_rays, default_world_path, load_world,
                                                   measured_ranges, worlds_directory)

MATCH_RADIUS = 0.1     # [m] a detection further than this from every post is a false positive
CLEARANCE = 0.35       # [m] sampled robot and laser positions keep this far from any object
BANDS = ((0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 4.0))   # [m], laser to post centre


def _segment_distance(points, segments):
    """(P, K) distance from points (P, 2) to segments (K, 4)."""
    a, b = segments[:, :2], segments[:, 2:]
    ab = b - a
    t = np.einsum('pkj,kj->pk', points[:, None, :] - a, ab) / np.einsum('kj,kj->k', ab, ab)
    closest = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(points[:, None, :] - closest, axis=-1)


def simulated_scans(config, count, seed, half_extent):
    """count scans from random poses in [-half_extent, half_extent]^2 (any yaw) whose body
    and laser are clear of every object. Returns (poses (S, 3), laser poses in map (S, 3),
    ranges (S, B) float32, hit object per beam (S, B))."""
    lidar = config.lidar
    circles, segments = config.world.circles(), config.world.segments()
    beams = lidar.beam_angles()
    rng = np.random.default_rng(seed)
    poses, lasers, scans, hits = [], [], [], []
    while len(poses) < count:
        pose = np.array([*rng.uniform(-half_extent, half_extent, 2),
                         rng.uniform(-math.pi, math.pi)])
        laser = compose(pose, lidar.mount)
        points = np.array([pose[:2], laser[:2]])
        gaps = np.hypot(points[:, None, 0] - circles[:, 0], points[:, None, 1] - circles[:, 1]) \
            - circles[:, 2]
        if gaps.min() < CLEARANCE:
            continue
        if len(segments) and _segment_distance(points, segments).min() < CLEARANCE:
            continue
        true, hit = cast_rays(laser[:2], laser[2] + beams, circles, segments, lidar.range_max,
                              return_hits=True)
        ranges = measured_ranges(true, lidar, rng.standard_normal(beams.size))
        poses.append(pose)
        lasers.append(laser)
        scans.append(ranges.astype(np.float32))
        hits.append(hit)
    return np.array(poses), np.array(lasers), np.array(scans), np.array(hits)


def detect_all(config, detector, poses, scans):
    """Detected centres in map, one (M, 2) array per scan."""
    lidar = config.lidar
    out = []
    for pose, ranges in zip(poses, scans):
        result = detector.detect(ranges, lidar.angle_min, lidar.angle_increment,
                                 lidar.range_min, lidar.range_max, lidar.mount)
        assert result.scan_error is None
        centres = [compose(pose, (d.x, d.y, 0.0))[:2] for d in result.detections]
        out.append(np.array(centres).reshape(-1, 2))
    return out


@pytest.fixture(scope='module')
def course_scans():
    config = load_world(default_world_path())
    poses, lasers, scans, hits = simulated_scans(config, 1000, seed=4, half_extent=3.2)
    detections = {method: detect_all(config, PostDetector(DetectorConfig(method=method)),
                                     poses, scans)
                  for method in ('circle_fit', 'centroid')}
    return config, lasers, hits, detections


def matched_errors(config, lasers, detections):
    """(distance laser -> post centre, centre error) of every detection matched to a post."""
    posts = config.world.post_array
    distances, errors = [], []
    for laser, centres in zip(lasers, detections):
        if not len(centres):
            continue
        gap = np.hypot(centres[:, None, 0] - posts[:, 0], centres[:, None, 1] - posts[:, 1])
        post = np.argmin(gap, axis=1)
        ok = gap[np.arange(len(centres)), post] <= MATCH_RADIUS
        distances.append(np.hypot(*(posts[post[ok]] - laser[:2]).T))
        errors.append(gap[np.arange(len(centres)), post][ok])
    return np.concatenate(distances), np.concatenate(errors)


def test_circle_fit_centre_error_meets_its_targets(course_scans):
    """Median <= 1 cm and 95th percentile <= 2 cm over 0.5-4 m, and in every 1 m band of it
    (measured over the whole band: median 5.2 mm, p95 12.4 mm; worst band 3-4 m: 6.2 / 14.0)."""
    config, lasers, _, detections = course_scans
    distance, error = matched_errors(config, lasers, detections['circle_fit'])
    for low, high in BANDS + ((0.5, 4.0),):
        band = error[(distance >= low) & (distance < high)]
        assert band.size >= 150   # enough for a 95th percentile (>= 7 samples above it)
        assert np.median(band) <= 0.01
        assert np.percentile(band, 95) <= 0.02


def test_the_seeds_centroid_sits_pi_over_4_radii_in_front(course_scans):
    """The seed's method on the same clusters: biased ~pi/4 R = 39 mm towards the sensor at
    every range (measured median 40 mm, p95 47 mm over 0.5-4 m), the reason for circle_fit."""
    config, lasers, _, detections = course_scans
    distance, error = matched_errors(config, lasers, detections['centroid'])
    for low, high in BANDS:
        band = error[(distance >= low) & (distance < high)]
        assert np.median(band) == pytest.approx(math.pi / 4 * 0.05, abs=0.005)


def test_recall_of_posts_returning_at_least_4_beams(course_scans):
    """>= 99 % of the posts 0.5-4 m away, wholly inside the field of view, that return >= 4
    beams are detected (measured 99.8 %; the misses are posts partly hidden behind another
    post, which the detector refuses on purpose)."""
    config, lasers, hits, detections = course_scans
    lidar, posts = config.lidar, config.world.post_array
    radius = 0.5 * np.array(config.world.post_diameters)
    expected = found = 0
    for laser, hit, centres in zip(lasers, hits, detections['circle_fit']):
        offset = posts - laser[:2]
        distance = np.hypot(*offset.T)
        bearing = np.asarray([math.remainder(a, 2 * math.pi) for a in
                              np.arctan2(offset[:, 1], offset[:, 0]) - laser[2]])
        half_width = np.arcsin(np.clip(radius / distance, 0.0, 1.0))
        in_view = ((bearing - half_width > lidar.angle_min)
                   & (bearing + half_width < lidar.angle_max))
        beams = np.bincount(hit[(hit >= 0) & (hit < len(posts))], minlength=len(posts))
        eligible = (distance >= 0.5) & (distance <= 4.0) & in_view & (beams >= 4)
        if len(centres):
            gap = np.hypot(posts[:, None, 0] - centres[:, 0], posts[:, None, 1] - centres[:, 1])
            seen = gap.min(axis=1) <= MATCH_RADIUS
        else:
            seen = np.zeros(len(posts), dtype=bool)
        expected += int(eligible.sum())
        found += int((eligible & seen).sum())
    assert expected > 3000
    assert found / expected >= 0.99


def count_false_positives(posts, detections):
    false = 0
    for centres in detections:
        if len(centres):
            gap = np.hypot(centres[:, None, 0] - posts[:, 0], centres[:, None, 1] - posts[:, 1])
            false += int(np.sum(gap.min(axis=1) > MATCH_RADIUS))
    return false


def test_no_false_positive_among_the_posts(course_scans):
    config, _, _, detections = course_scans
    assert count_false_positives(config.world.post_array, detections['circle_fit']) == 0


def test_no_false_positive_on_walls_corners_and_cylinders():
    """worlds/clutter.yaml (room walls and corners, an L corner, an oblique wall, a square
    pillar, 0.3 m and 0.2 m cylinders near posts), 1200 scans from random poses in the room:
    zero detections away from a post (measured: none), while the distractors
    are seen often and closely (checked, so the zero is not for lack of looking)."""
    config = load_world(worlds_directory() / 'clutter.yaml')
    poses, lasers, scans, hits = simulated_scans(config, 1200, seed=5, half_extent=5.2)
    posts = config.world.post_array
    n_posts, n_circles = len(posts), len(config.world.circles())
    # Coverage: each distractor cylinder returns >= 5 beams in >= 50 scans, and so does every
    # wall segment at least once (the pillar's sides facing the room corner are rarely seen).
    beams = np.stack([np.sum(hits == index, axis=1)
                      for index in range(n_posts, n_circles + len(config.world.segments()))])
    scans_seeing = np.count_nonzero(beams >= 5, axis=1)
    assert np.all(scans_seeing[:n_circles - n_posts] >= 50)
    assert np.all(scans_seeing[n_circles - n_posts:] >= 1)
    detections = detect_all(config, PostDetector(), poses, scans)
    assert sum(len(c) for c in detections) > 4000
    assert count_false_positives(posts, detections) == 0
