"""LiDAR post detector against scans cast exactly from known circles and segments.

The caster below intersects each beam with the scene analytically, so noise-free scans put
every point exactly on a post and the fixed-radius fit must recover the centre to rounding.
Scanner defaults: 240° field of view, 683 beams, 0.02-5.6 m, laser at (0.2736, 0, 0) in
base_link (the course scene's figures)."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.detector import (
    REASON_AT_FOV_EDGE,
    REASON_BELOW_MIN_POINTS,
    REASON_DUPLICATE,
    REASON_TOO_FEW_POINTS,
    REASON_TOO_MANY_POINTS,
    DetectorConfig,
    PostDetector,
    validate_scan,
)
from modelo_omnidireccional.core.errors import ConfigError

FOV = math.radians(240.0)
N_BEAMS = 683
ANGLE_MIN = -FOV / 2.0
INCREMENT = FOV / (N_BEAMS - 1)
RANGE_MIN, RANGE_MAX = 0.02, 5.6
LASER = (0.2736, 0.0, 0.0)
POST_RADIUS = 0.05
NOISE = 0.01

CIRCLE_FIT = PostDetector(DetectorConfig(method='circle_fit'))
CENTROID = PostDetector(DetectorConfig(method='centroid'))

ROOM = (((-5.0, -5.0), (5.0, -5.0)), ((5.0, -5.0), (5.0, 5.0)),
        ((5.0, 5.0), (-5.0, 5.0)), ((-5.0, 5.0), (-5.0, -5.0)))


def cast(circles=(), segments=(), laser_pose=LASER, angle_min=ANGLE_MIN,
         increment=INCREMENT, n_beams=N_BEAMS):
    """Exact ranges [m] of a planar scan, and per beam the index of the object hit (-1 none).

    Objects are in base_link: circles (cx, cy, radius), then segments ((x1, y1), (x2, y2)),
    numbered in that order. A beam that hits nothing reads inf."""
    lx, ly, lyaw = laser_pose
    angle = lyaw + angle_min + increment * np.arange(n_beams)
    ux, uy = np.cos(angle), np.sin(angle)
    best = np.full(n_beams, np.inf)
    hit = np.full(n_beams, -1)
    objects = 0
    for cx, cy, radius in circles:
        ox, oy = cx - lx, cy - ly
        along = ux * ox + uy * oy
        disc = along ** 2 - (ox ** 2 + oy ** 2 - radius ** 2)
        t = along - np.sqrt(np.maximum(disc, 0.0))   # nearer root: the laser is outside
        ok = (disc >= 0) & (t > 0) & (t < best)
        best[ok], hit[ok] = t[ok], objects
        objects += 1
    for (x1, y1), (x2, y2) in segments:
        ex, ey = x2 - x1, y2 - y1
        wx, wy = x1 - lx, y1 - ly
        cross = ux * ey - uy * ex
        safe = np.where(np.abs(cross) > 1e-15, cross, 1.0)
        t = (wx * ey - wy * ex) / safe                # along the beam
        s = (wx * uy - wy * ux) / safe                # along the segment, 0..1
        ok = (np.abs(cross) > 1e-15) & (t > 0) & (s >= 0) & (s <= 1) & (t < best)
        best[ok], hit[ok] = t[ok], objects
        objects += 1
    return best, hit


def detect(detector, ranges, **scan):
    fields = dict(angle_min=ANGLE_MIN, angle_increment=INCREMENT, range_min=RANGE_MIN,
                  range_max=RANGE_MAX, laser_pose=LASER)
    fields.update(scan)
    return detector.detect(ranges, **fields)


def post_seen_from_laser(distance, bearing, laser_pose=LASER):
    """Centre (x, y) in base_link of a post at distance [m], bearing [rad] from the laser."""
    lx, ly, lyaw = laser_pose
    return (lx + distance * math.cos(lyaw + bearing), ly + distance * math.sin(lyaw + bearing))


def centre_error(detection, centre):
    return math.hypot(detection.x - centre[0], detection.y - centre[1])


# --- configuration and scan validation -------------------------------------------------

def test_default_config_is_the_circle_fit_of_the_course_posts():
    cfg = DetectorConfig()
    assert cfg.method == 'circle_fit'
    assert cfg.post_radius == 0.05 and cfg.range_noise_std == 0.01


@pytest.mark.parametrize('field, value', [
    ('method', 'hough'), ('post_radius', 0.0), ('post_radius', float('nan')),
    ('range_noise_std', -0.01), ('range_jump_base', -1.0), ('breakpoint_angle', 0.0),
    ('breakpoint_angle', 2.0), ('min_points', 2), ('min_points', 3.5), ('fit_iterations', 0),
    ('points_ratio_min', 1.5), ('points_ratio_max', 0.8), ('residual_sigmas', 0.0),
    ('extent_margin', float('inf')), ('min_range_std', -0.001), ('points_slack', True),
])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        DetectorConfig(**{field: value})


def test_detector_refuses_a_non_config():
    with pytest.raises(ConfigError, match='DetectorConfig'):
        PostDetector({'method': 'circle_fit'})


def test_validate_scan_accepts_consistent_fields_and_driver_rounding():
    angle_max = ANGLE_MIN + INCREMENT * (N_BEAMS - 1)
    assert validate_scan(N_BEAMS, ANGLE_MIN, angle_max, INCREMENT) is None
    assert validate_scan(N_BEAMS - 1, ANGLE_MIN, angle_max, INCREMENT) is None
    assert validate_scan(N_BEAMS + 1, ANGLE_MIN, angle_max, INCREMENT) is None
    assert validate_scan(np.int64(N_BEAMS), ANGLE_MIN, angle_max, INCREMENT) is None
    # A 360° scan whose angle_max stops one increment short of angle_min + 2 pi.
    assert validate_scan(1440, -math.pi, math.pi - 2 * math.pi / 1440, 2 * math.pi / 1440) is None


@pytest.mark.parametrize('n, amin, amax, inc, words', [
    (N_BEAMS + 2, ANGLE_MIN, -ANGLE_MIN, INCREMENT, '685 entries'),
    (N_BEAMS - 2, ANGLE_MIN, -ANGLE_MIN, INCREMENT, 'imply 683'),
    (0, ANGLE_MIN, -ANGLE_MIN, INCREMENT, '0 entries'),
    (N_BEAMS, ANGLE_MIN, -ANGLE_MIN, 0.0, 'angle_increment must be positive'),
    (N_BEAMS, ANGLE_MIN, -ANGLE_MIN, -INCREMENT, 'angle_increment must be positive'),
    (N_BEAMS, ANGLE_MIN, -ANGLE_MIN, float('nan'), 'angle_increment must be a finite'),
    (N_BEAMS, ANGLE_MIN, -ANGLE_MIN, float('inf'), 'angle_increment must be a finite'),
    (N_BEAMS, float('nan'), -ANGLE_MIN, INCREMENT, 'angle_min must be a finite'),
    (N_BEAMS, -ANGLE_MIN, ANGLE_MIN, INCREMENT, 'below angle_min'),
    (-1, ANGLE_MIN, -ANGLE_MIN, INCREMENT, 'whole number'),
])
def test_validate_scan_gives_one_line_reasons(n, amin, amax, inc, words):
    reason = validate_scan(n, amin, amax, inc)
    assert reason is not None and words in reason and '\n' not in reason


# --- single posts, noise off: closed-form answers ---------------------------------------

POSITIONS = [(distance, bearing) for distance in (0.5, 1.0, 2.0, 3.0, 4.0)
             for bearing in (-1.9, -0.6, 0.0, 0.0031, 0.4, 1.5)]


@pytest.mark.parametrize('distance, bearing', POSITIONS)
def test_circle_fit_recovers_the_centre_exactly(distance, bearing):
    centre = post_seen_from_laser(distance, bearing)
    ranges, hit = cast([(*centre, POST_RADIUS)])
    result = detect(CIRCLE_FIT, ranges)
    assert result.scan_error is None and result.clusters_total == 1
    assert len(result.detections) == 1
    found = result.detections[0]
    assert centre_error(found, centre) < 1e-6
    assert found.range == pytest.approx(math.hypot(*centre), abs=1e-6)
    assert found.bearing == pytest.approx(math.atan2(centre[1], centre[0]), abs=1e-6)
    assert found.n_points == np.count_nonzero(hit == 0)
    assert (found.first_beam, found.last_beam) == tuple(np.flatnonzero(hit == 0)[[0, -1]])
    assert found.residual_rms < 1e-9


@pytest.mark.parametrize('distance, bearing', POSITIONS)
def test_centroid_sits_a_few_centimetres_in_front_of_the_centre(distance, bearing):
    centre = post_seen_from_laser(distance, bearing)
    ranges, hit = cast([(*centre, POST_RADIUS)])
    found = detect(CENTROID, ranges).detections[0]
    # Measured along the beam from the laser, where the bias lies.
    along_ray = math.hypot(found.x - LASER[0], found.y - LASER[1])
    bias = distance - along_ray
    assert 0.025 < bias < 0.05
    if np.count_nonzero(hit == 0) >= 15:
        # Beams spread evenly across the half circle: the mean depth is pi/4 R behind the
        # nearest point, so the centroid is pi/4 R (3.9 cm) in front of the centre.
        assert bias == pytest.approx(math.pi / 4 * POST_RADIUS, abs=0.003)
    assert centre_error(found, centre) == pytest.approx(bias, abs=0.003)   # mostly radial


def test_laser_offset_and_yaw_are_applied():
    laser = (0.1, -0.05, 0.7)
    for distance, bearing in ((0.8, 0.3), (2.5, -1.0), (3.7, 1.9)):
        centre = post_seen_from_laser(distance, bearing, laser)
        ranges, _ = cast([(*centre, POST_RADIUS)], laser_pose=laser)
        found = detect(CIRCLE_FIT, ranges, laser_pose=laser).detections
        assert len(found) == 1 and centre_error(found[0], centre) < 1e-6


def test_a_post_behind_the_base_link_origin_has_the_right_bearing():
    # Laser far ahead and turned back: the post is behind base_link, bearing near pi.
    laser = (1.0, 0.0, math.pi)
    centre = post_seen_from_laser(2.0, 0.05, laser)
    ranges, _ = cast([(*centre, POST_RADIUS)], laser_pose=laser)
    found = detect(CIRCLE_FIT, ranges, laser_pose=laser).detections[0]
    assert found.bearing == pytest.approx(math.atan2(centre[1], centre[0]), abs=1e-9)
    assert abs(found.bearing) > 3.0


def test_covariance_is_a_floored_psd_matrix_that_grows_with_range():
    cfg = CIRCLE_FIT.config
    variances = []
    for distance in (0.5, 1.0, 2.0, 4.0):
        centre = post_seen_from_laser(distance, 0.2)
        ranges, _ = cast([(*centre, POST_RADIUS)])
        cov = detect(CIRCLE_FIT, ranges).detections[0].covariance
        assert cov.shape == (2, 2) and np.allclose(cov, cov.T)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        assert cov[0, 0] >= cfg.min_range_std ** 2 and cov[1, 1] >= cfg.min_bearing_std ** 2
        assert not cov.flags.writeable
        variances.append(cov[0, 0])
    assert variances[-1] > variances[1]   # fewer beams at 4 m than at 1 m
    # The centroid's range variance carries its bias (up to R): far larger.
    centroid_cov = detect(CENTROID, ranges).detections[0].covariance
    assert centroid_cov[0, 0] > POST_RADIUS ** 2


def test_reported_covariance_matches_the_spread_of_noisy_fits():
    # Floors off, so the number compared is the Gauss-Newton propagation itself.
    detector = PostDetector(DetectorConfig(min_range_std=0.0, min_bearing_std=0.0))
    rng = np.random.default_rng(11)
    for distance in (1.0, 3.0):
        centre = post_seen_from_laser(distance, 0.8)
        clean, _ = cast([(*centre, POST_RADIUS)])
        measured, reported = [], []
        for _ in range(300):
            found = detect(detector, clean + rng.normal(0.0, NOISE, clean.size)).detections
            assert len(found) == 1
            measured.append((found[0].range, found[0].bearing))
            reported.append(found[0].covariance)
        spread = np.std(measured, axis=0)
        claimed = np.sqrt(np.diag(np.mean(reported, axis=0)))
        # 300 samples estimate a std to about 4 %; the residual inflation max(1, s^2/sigma^2)
        # makes the claim deliberately a little conservative, never optimistic.
        assert np.all(claimed / spread > 0.85) and np.all(claimed / spread < 1.4)


# --- harder scenes ------------------------------------------------------------------------

def test_post_at_the_edge_of_the_field_of_view_is_exact_or_rejected():
    rng = np.random.default_rng(3)
    edge = ANGLE_MIN + INCREMENT * (N_BEAMS - 1)
    half_width = math.asin(POST_RADIUS / 2.0)
    outcomes = {'detected': 0, 'rejected': 0}
    for bearing in np.linspace(edge - 2 * half_width, edge + 2 * half_width, 41):
        centre = post_seen_from_laser(2.0, bearing)
        clean, hit = cast([(*centre, POST_RADIUS)])
        seen = np.flatnonzero(hit == 0)
        noisy = clean + rng.normal(0.0, NOISE, clean.size)
        for ranges, tolerance in ((clean, 1e-6), (noisy, 0.03)):
            result = detect(CIRCLE_FIT, ranges)
            for found in result.detections:
                assert centre_error(found, centre) < tolerance
            outcomes['detected' if result.detections else 'rejected'] += 1
            if seen.size and seen[-1] == N_BEAMS - 1:
                # Cut by the end of the scan: its full extent was not seen.
                assert not result.detections
                assert {reason for reason, _ in result.rejected} <= {
                    REASON_AT_FOV_EDGE, REASON_TOO_FEW_POINTS, REASON_BELOW_MIN_POINTS}
    assert outcomes['detected'] > 0 and outcomes['rejected'] > 0


@pytest.mark.parametrize('wall', [False, True])
def test_two_posts_a_quarter_metre_apart_are_two_detections(wall):
    a = post_seen_from_laser(2.0, 0.0)
    side_by_side = (a, (a[0], a[1] + 0.25))
    diagonal = (a, (a[0] + 0.25 * math.cos(math.pi / 4), a[1] + 0.25 * math.sin(math.pi / 4)))
    segments = [((3.5, -3.0), (3.5, 3.0))] if wall else []
    for centres in (side_by_side, diagonal):
        ranges, _ = cast([(*c, POST_RADIUS) for c in centres], segments)
        found = detect(CIRCLE_FIT, ranges).detections
        assert len(found) == 2
        for centre in centres:
            assert min(centre_error(f, centre) for f in found) < 1e-6


@pytest.mark.parametrize('gap', [1.0, 0.3])
def test_post_in_front_of_a_wall_is_found_and_the_wall_rejected(gap):
    centre = post_seen_from_laser(2.0, 0.1)
    wall_x = centre[0] + gap
    ranges, _ = cast([(*centre, POST_RADIUS)], [((wall_x, -2.0), (wall_x, 2.0))])
    result = detect(CIRCLE_FIT, ranges)
    assert len(result.detections) == 1 and centre_error(result.detections[0], centre) < 1e-6
    # The post's shadow splits the wall in two; both halves are far too many points.
    assert result.clusters_total == 3
    assert result.rejected_counts == {REASON_TOO_MANY_POINTS: 2}


def _scenes_without_posts():
    def box(centre_x, size, yaw):
        c, s = math.cos(yaw), math.sin(yaw)
        half = size / 2.0
        corners = [(centre_x + c * u - s * v, s * u + c * v)
                   for u, v in ((-half, -half), (half, -half), (half, half), (-half, half))]
        return tuple((corners[i], corners[(i + 1) % 4]) for i in range(4))

    yield 'wall at 1 m', (), (((1.0, -3.0), (1.0, 3.0)),)
    yield 'wall at 3 m', (), (((3.0, -3.0), (3.0, 3.0)),)
    yield 'oblique wall', (), (((0.5, -4.0), (4.5, 2.0)),)
    yield 'corridor', (), (((0.3, 0.6), (8.0, 0.6)), ((0.3, -0.9), (8.0, -0.9)))
    yield 'room corner', (), (((3.0, -3.0), (3.0, 2.0)), ((3.0, 2.0), (-2.0, 2.0)))
    yield 'box face on', (), box(2.5, 1.0, 0.0)
    yield 'box corner on', (), box(2.5, 1.0, math.pi / 4)
    yield 'small box corner on at 1 m', (), box(1.3, 0.3, math.pi / 4)
    yield 'room', (), ROOM
    for distance in (0.5, 1.0, 2.0, 3.0, 4.0):
        yield f'0.3 m cylinder at {distance} m', ((*post_seen_from_laser(distance, 0.3), 0.15),), ()


@pytest.mark.parametrize('seed, name, circles, segments',
                         [(i, *scene) for i, scene in enumerate(_scenes_without_posts())])
def test_walls_corners_and_wide_cylinders_are_not_posts(seed, name, circles, segments):
    clean, _ = cast(circles, segments)
    assert np.isfinite(clean).any(), name
    rng = np.random.default_rng(seed)
    for detector in (CIRCLE_FIT, CENTROID):
        assert detect(detector, clean).detections == ()
        for _ in range(40):
            noisy = clean + rng.normal(0.0, NOISE, clean.size)
            assert detect(detector, noisy).detections == ()


def test_wall_fragments_cut_by_range_max_are_not_posts():
    # Noise flips beams of a wall near range_max in and out of range, leaving short pieces
    # of 3-5 points that a fixed-radius circle fits within the noise.
    rng = np.random.default_rng(5)
    for _ in range(150):
        x = LASER[0] + rng.uniform(5.3, RANGE_MAX)
        clean, _ = cast([], [((x, -4.0), (x, 4.0))])
        for detector in (CIRCLE_FIT, CENTROID):
            assert detect(detector, clean + rng.normal(0.0, NOISE, clean.size)).detections == ()


@pytest.mark.parametrize('fill', [np.nan, np.inf, -np.inf, 0.0, 0.01, 6.0])
def test_scans_without_valid_beams_detect_nothing(fill):
    result = detect(CIRCLE_FIT, np.full(N_BEAMS, fill))
    assert result.detections == () and result.clusters_total == 0
    assert result.valid_beams == 0 and result.scan_error is None


def test_empty_scan_detects_nothing():
    result = detect(CIRCLE_FIT, np.array([]))
    assert result.detections == () and result.scan_error is None


@pytest.mark.parametrize('bad', [
    dict(angle_increment=0.0), dict(angle_increment=-INCREMENT),
    dict(angle_increment=float('nan')), dict(angle_min=float('inf')),
    dict(range_min=3.0, range_max=1.0), dict(range_max=float('nan')),
    dict(laser_pose=(0.2, float('nan'), 0.0)), dict(laser_pose=(0.2, 0.0)),
    dict(angle_increment=math.radians(15.0)), dict(ranges=np.ones((2, 3))),
    dict(ranges=['a', 'b']), dict(ranges=None),
])
def test_unusable_scans_give_a_reason_not_an_exception(bad):
    fields = dict(ranges=np.ones(N_BEAMS))
    fields.update(bad)
    ranges = fields.pop('ranges')
    result = detect(CIRCLE_FIT, ranges, **fields)
    assert result.detections == () and result.scan_error and '\n' not in result.scan_error


def test_infinite_range_max_means_no_upper_limit():
    centre = post_seen_from_laser(3.0, -0.4)
    ranges, _ = cast([(*centre, POST_RADIUS)])
    found = detect(CIRCLE_FIT, ranges, range_max=float('inf')).detections
    assert len(found) == 1 and centre_error(found[0], centre) < 1e-6


def test_invalid_beams_break_a_cluster():
    centre = post_seen_from_laser(0.5, 0.0)   # 33 beams: 16 either side of the dropout
    ranges, hit = cast([(*centre, POST_RADIUS)])
    beams = np.flatnonzero(hit == 0)
    assert detect(CIRCLE_FIT, ranges).clusters_total == 1
    middle = beams[beams.size // 2]
    for bad in (np.nan, np.inf, 0.0, RANGE_MAX + 1.0):
        broken = ranges.copy()
        broken[middle] = bad
        result = detect(CIRCLE_FIT, broken)
        # Not rejoined because the two halves are now neighbours in the list of valid beams.
        assert result.clusters_total == 2
        # Both halves fit the same centre exactly; the smaller is suppressed as a duplicate.
        assert len(result.detections) == 1
        assert centre_error(result.detections[0], centre) < 1e-6
        assert result.rejected_counts == {REASON_DUPLICATE: 1}


def test_input_ranges_are_not_modified():
    ranges, _ = cast([(*post_seen_from_laser(1.0, 0.0), POST_RADIUS)])
    ranges[:5] = np.nan
    before = ranges.copy()
    detect(CIRCLE_FIT, ranges)
    np.testing.assert_array_equal(ranges, before)


# --- 360° scans --------------------------------------------------------------------------

FULL_N = 1440
FULL_INC = 2 * math.pi / FULL_N


@pytest.mark.parametrize('angle_min', [-math.pi, 0.0, 1.0])
def test_a_post_straddling_the_seam_of_a_360_scan_is_found_once(angle_min):
    laser = (0.0, 0.0, 0.0)
    scan = dict(angle_min=angle_min, angle_increment=FULL_INC, laser_pose=laser)
    seam = angle_min   # the first beam; the last is one increment before it
    centres = (post_seen_from_laser(1.5, seam - 0.5 * FULL_INC, laser),
               post_seen_from_laser(2.5, seam + math.pi / 2, laser))
    ranges, hit = cast([(*c, POST_RADIUS) for c in centres], laser_pose=laser,
                       angle_min=angle_min, increment=FULL_INC, n_beams=FULL_N)
    assert hit[0] == 0 and hit[-1] == 0   # the first post really straddles the seam
    result = detect(CIRCLE_FIT, ranges, **scan)
    assert result.clusters_total == 2 and len(result.detections) == 2
    straddling = min(result.detections, key=lambda f: centre_error(f, centres[0]))
    assert centre_error(straddling, centres[0]) < 1e-6
    assert straddling.first_beam > straddling.last_beam
    assert straddling.n_points == np.count_nonzero(hit == 0)
    assert min(centre_error(f, centres[1]) for f in result.detections) < 1e-6


def test_a_closed_ring_of_points_in_a_360_scan_is_no_post():
    ranges = np.full(FULL_N, 3.0)   # a round room: every beam links to the next, seam included
    result = detect(CIRCLE_FIT, ranges, angle_min=-math.pi, angle_increment=FULL_INC,
                    laser_pose=(0.0, 0.0, 0.0))
    assert result.detections == () and result.clusters_total == 1


def test_beams_beyond_one_turn_are_not_counted_twice():
    laser = (0.0, 0.0, 0.0)
    n = FULL_N + 10   # the driver repeats the first 10 directions at the end
    centre = post_seen_from_laser(1.5, -math.pi + 4 * FULL_INC, laser)
    ranges, _ = cast([(*centre, POST_RADIUS)], laser_pose=laser, angle_min=-math.pi,
                     increment=FULL_INC, n_beams=n)
    result = detect(CIRCLE_FIT, ranges, angle_min=-math.pi, angle_increment=FULL_INC,
                    laser_pose=laser)
    assert len(result.detections) == 1 and centre_error(result.detections[0], centre) < 1e-6


# --- seeded statistics with 1 cm range noise --------------------------------------------

def test_centre_error_recall_and_covariance_with_one_centimetre_noise():
    rng = np.random.default_rng(20240601)
    trials = 1200
    bins = ((0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 4.0))
    errors = {method: [] for method in ('circle_fit', 'centroid')}
    distances, beams, nees = [], [], []
    for _ in range(trials):
        distance = rng.uniform(0.5, 4.0)
        # Keep the whole post inside the field of view.
        limit = -ANGLE_MIN - math.asin(POST_RADIUS / distance) - 2 * INCREMENT
        centre = post_seen_from_laser(distance, rng.uniform(-limit, limit))
        clean, hit = cast([(*centre, POST_RADIUS)], ROOM)
        ranges = clean + rng.normal(0.0, NOISE, clean.size)
        distances.append(distance)
        beams.append(np.count_nonzero(hit == 0))
        counts = []
        for method, detector in (('circle_fit', CIRCLE_FIT), ('centroid', CENTROID)):
            found = detect(detector, ranges).detections
            counts.append(len(found))
            # The room's walls never pass for posts.
            assert all(centre_error(f, centre) < 0.1 for f in found)
            errors[method].append(min((centre_error(f, centre) for f in found), default=np.nan))
            if method == 'circle_fit' and found:
                f = found[0]
                z = np.array([f.range - math.hypot(*centre),
                              f.bearing - math.atan2(centre[1], centre[0])])
                nees.append(z @ np.linalg.solve(f.covariance, z))
        assert counts[0] == counts[1]   # both methods accept the same clusters
    distances, beams = np.array(distances), np.array(beams)
    fit, centroid = np.array(errors['circle_fit']), np.array(errors['centroid'])

    eligible = beams >= 4
    assert eligible.mean() > 0.99
    recall = np.mean(np.isfinite(fit[eligible]))
    assert recall >= 0.99
    found = np.isfinite(fit)
    assert np.median(fit[found]) <= 0.01 and np.percentile(fit[found], 95) <= 0.02
    for lo, hi in bins:
        in_bin = found & (distances >= lo) & (distances < hi)
        assert in_bin.sum() > 100
        assert np.median(fit[in_bin]) <= 0.01 and np.percentile(fit[in_bin], 95) <= 0.02
        # The seed's centroid is clearly worse in every bin: its bias is pi/4 R ~ 3.9 cm.
        assert np.median(centroid[in_bin]) > 0.03 > 3 * np.median(fit[in_bin])
    # The covariance is honest: normalised errors follow chi-square with 2 dof (mean 2,
    # 5 % above 5.99), allowing for the floors and the conservative residual inflation.
    nees = np.array(nees)
    assert 1.2 < nees.mean() < 2.4
    assert np.mean(nees > 5.99) < 0.07
