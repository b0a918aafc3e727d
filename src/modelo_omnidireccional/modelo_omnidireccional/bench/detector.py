"""The post detector on simulator scans of 683 and 2880 beams, timed and checked for
recall and centre error."""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..core.detector import DetectorConfig, PostDetector
from ..core.geometry import compose
from ..offline.pipeline import Trace
from ..sim import SimConfig, Simulator, cast_rays, measured_ranges
from ..sim.world import default_world_path, load_world
from .common import Checks, SEED, Settings, median_of_repeats


DETECTOR_BEAMS = (683, 2880)
DETECTOR_POSES = 40           # poses of the lap the detector scans are cast from
# Acceptance of a detection: its centre (map) within this of a real post [m]. The circle fit
# is unbiased (~5 mm error); the centroid sits ~pi/4 R = 3.9 cm in front of the centre.
CENTRE_TOLERANCE = {'circle_fit': 0.03, 'centroid': 0.07}
RECALL_MIN_BEAMS = 5          # a fully visible post hit by this many noise-free beams must be found
RECALL_RANGE_MARGIN = 0.4     # [m] ... and its far side this far inside range_max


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

    return median_of_repeats(once, settings.repeats, settings.warmup), list(results)


def spread_rows(rows: np.ndarray, count: int) -> np.ndarray:
    return rows[np.linspace(0, len(rows) - 1, count).round().astype(int)]


def bench_detector(trace: Trace, settings: Settings, checks: Checks) -> dict:
    poses = spread_rows(trace.scan_truth, DETECTOR_POSES)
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
