"""Ray casting against closed forms and high-precision references; the scan's format."""
import math
from decimal import Decimal, getcontext

import numpy as np
import pytest

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.sim import LidarConfig, cast_rays, measured_ranges

TOL = 1e-9   # [m]: the brief's accuracy for noise-free ranges


def circle_hit_decimal(origin, angle, circle, digits=50):
    """Near intersection of a ray with a circle in 50-digit arithmetic (None if missed)."""
    getcontext().prec = digits
    ox, oy = (Decimal(float(v)) for v in origin)
    dx, dy = Decimal(math.cos(angle)), Decimal(math.sin(angle))
    cx, cy, r = (Decimal(float(v)) for v in circle)
    # |o + t d - c|^2 = r^2 with |d| = 1 (to 1e-16, far below TOL at these ranges)
    norm = dx * dx + dy * dy
    bx, by = ox - cx, oy - cy
    b = (dx * bx + dy * by) / norm
    c = (bx * bx + by * by - r * r) / norm
    disc = b * b - c
    if disc < 0:
        return None
    t = -b - disc.sqrt()
    return float(t) if t >= 0 else None


def test_circle_straight_ahead_is_distance_minus_radius():
    ranges = cast_rays((0.0, 0.0), [0.0], circles=[[2.0, 0.0, 0.05]])
    assert ranges[0] == pytest.approx(1.95, abs=TOL)
    # The same from an arbitrary origin and heading.
    origin, heading = np.array([-1.3, 0.7]), 2.1
    centre = origin + 3.2 * np.array([math.cos(heading), math.sin(heading)])
    got = cast_rays(origin, [heading], circles=[[*centre, 0.25]])
    assert got[0] == pytest.approx(3.2 - 0.25, abs=TOL)


def test_off_axis_rays_match_the_chord_closed_form():
    d, r = 2.0, 0.3
    alphas = np.linspace(-0.95, 0.95, 41) * math.asin(r / d)
    expected = d * np.cos(alphas) - np.sqrt(r * r - (d * np.sin(alphas)) ** 2)
    np.testing.assert_allclose(cast_rays((0.0, 0.0), alphas, circles=[[d, 0.0, r]]), expected,
                               rtol=0, atol=TOL)


def test_nearly_tangent_rays_hit_just_inside_and_miss_just_outside():
    origin, circle = (0.1, -0.2), (3.0, 1.0, 0.05)
    centre_bearing = math.atan2(1.2, 2.9)
    half_width = math.asin(0.05 / math.hypot(2.9, 1.2))
    inside = centre_bearing + half_width - np.array([1e-6, 1e-8, 1e-10])
    got = cast_rays(origin, inside, circles=[circle])
    for angle, value in zip(inside, got):
        reference = circle_hit_decimal(origin, angle, circle)
        assert reference is not None and value == pytest.approx(reference, abs=1e-7)
    # Grazing rays are ill-conditioned (d range / d angle -> inf); away from the last 1e-8 rad
    # they agree with the 50-digit reference to 1e-9.
    assert got[0] == pytest.approx(circle_hit_decimal(origin, inside[0], circle), abs=TOL)
    outside = centre_bearing + half_width + np.array([1e-9, 1e-6])
    assert np.all(np.isinf(cast_rays(origin, outside, circles=[circle])))


def test_random_rays_against_many_circles_match_the_reference():
    rng = np.random.default_rng(117)
    circles = np.column_stack([rng.uniform(-5, 5, (12, 2)), rng.uniform(0.05, 0.4, 12)])
    origin = (0.3, -0.4)
    angles = rng.uniform(-math.pi, math.pi, 400)
    ranges, hits = cast_rays(origin, angles, circles=circles, return_hits=True)
    for angle, value, hit in zip(angles, ranges, hits):
        candidates = [(circle_hit_decimal(origin, angle, c), i) for i, c in enumerate(circles)]
        candidates = [(t, i) for t, i in candidates if t is not None]
        if not candidates:
            assert math.isinf(value) and hit == -1
        else:
            t, i = min(candidates)
            assert value == pytest.approx(t, abs=TOL) and hit == i
    assert np.sum(hits >= 0) > 20   # the sample exercises hits, not only misses


def test_wall_at_an_angle_matches_the_normal_form():
    # Wall on the line x cos(phi) + y sin(phi) = p: a ray at alpha meets it at
    # p / cos(alpha - phi).
    phi, p = math.radians(35.0), 1.7
    foot = p * np.array([math.cos(phi), math.sin(phi)])
    along = np.array([-math.sin(phi), math.cos(phi)])
    wall = [*(foot - 10.0 * along), *(foot + 10.0 * along)]
    alphas = phi + np.radians(np.linspace(-70.0, 70.0, 29))
    np.testing.assert_allclose(cast_rays((0.0, 0.0), alphas, segments=[wall]),
                               p / np.cos(alphas - phi), rtol=0, atol=TOL)


def test_segment_ends_parallel_rays_and_rays_pointing_away():
    wall = [[1.0, -0.5, 1.0, 0.5]]
    end = math.atan2(0.5, 1.0)
    got = cast_rays((0.0, 0.0), [end, end + 1e-9, math.pi, math.pi / 2], segments=wall)
    assert got[0] == pytest.approx(math.hypot(1.0, 0.5), abs=TOL)   # through the end point
    assert np.all(np.isinf(got[1:]))
    along_the_wall = cast_rays((1.0, -2.0), [math.pi / 2], segments=wall)   # collinear
    assert np.isinf(along_the_wall[0])
    assert np.isinf(cast_rays((0.0, 0.0), [math.pi], circles=[[2.0, 0.0, 0.1]])[0])


def test_occlusion_nearest_object_wins():
    circles = [[4.0, 0.0, 0.05], [2.0, 0.0, 0.05]]   # the far post listed first
    ranges, hits = cast_rays((0.0, 0.0), [0.0], circles=circles, return_hits=True)
    assert ranges[0] == pytest.approx(1.95, abs=TOL) and hits[0] == 1
    wall = [[1.0, -1.0, 1.0, 1.0]]
    ranges, hits = cast_rays((0.0, 0.0), [0.0, 0.9], circles=circles, segments=wall,
                             return_hits=True)
    assert ranges[0] == pytest.approx(1.0, abs=TOL) and hits[0] == 2   # segments after circles
    assert np.isinf(ranges[1]) and hits[1] == -1   # tan(0.9) > 1: past the wall's end
    # A post in front of the wall occludes it.
    ranges, hits = cast_rays((0.0, 0.0), [0.0], circles=[[0.5, 0.0, 0.1]], segments=wall,
                             return_hits=True)
    assert ranges[0] == pytest.approx(0.4, abs=TOL) and hits[0] == 0


def test_max_range_gives_inf_and_no_hit():
    ranges, hits = cast_rays((0.0, 0.0), [0.0, 0.0], circles=[[5.7, 0.0, 0.05]],
                             max_range=5.6, return_hits=True)
    assert np.all(np.isposinf(ranges)) and np.all(hits == -1)
    assert cast_rays((0.0, 0.0), [0.0], circles=[[5.6, 0.0, 0.05]], max_range=5.6)[0] == \
        pytest.approx(5.55, abs=TOL)
    assert np.all(np.isposinf(cast_rays((0.0, 0.0), np.linspace(-1, 1, 5))))   # empty world


def test_ray_starting_inside_a_circle_is_blocked_at_zero():
    angles = np.linspace(-math.pi, math.pi, 13)
    ranges, hits = cast_rays((0.01, 0.0), angles, circles=[[0.0, 0.0, 0.05], [3.0, 0.0, 0.05]],
                             return_hits=True)
    assert np.all(ranges == 0.0) and np.all(hits == 0)
    # On the boundary: heading in is blocked at 0, heading out sees past it.
    ranges = cast_rays((0.05, 0.0), [math.pi, 0.0], circles=[[0.0, 0.0, 0.05], [3.0, 0.0, 0.05]])
    assert ranges[0] == 0.0 and ranges[1] == pytest.approx(2.9, abs=TOL)


def test_measured_ranges_noise_limits_and_rep117_codes():
    config = LidarConfig(range_noise_std=0.01)
    true = np.array([1.0, 1.0, 0.01, math.inf, 5.599, 0.025])
    normals = np.array([1.0, -2.0, 0.0, 0.0, 3.0, -1.0])
    got = measured_ranges(true, config, normals)
    np.testing.assert_allclose(got[:2], [1.01, 0.98], rtol=0, atol=1e-15)
    assert got[2] == -math.inf      # a true return closer than range_min: "too close"
    assert got[3] == math.inf       # no return
    assert got[4] == 5.6            # noise never carries a reading past range_max
    assert got[5] == 0.02           # ... nor below range_min


def test_default_scan_geometry():
    config = LidarConfig()
    angles = config.beam_angles()
    assert angles.shape == (683,)
    assert config.angle_increment == pytest.approx(math.radians(240.0) / 682, abs=1e-15)
    assert angles[0] == pytest.approx(-2.0 * math.pi / 3.0, abs=1e-15)
    assert angles[-1] == pytest.approx(2.0 * math.pi / 3.0, abs=1e-12)
    assert abs(angles[341]) < 1e-12   # the middle beam looks straight ahead
    assert config.scan_time == pytest.approx(0.1)
    np.testing.assert_array_equal(config.mount, [0.2736, 0.0, 0.0])


@pytest.mark.parametrize('kwargs, field', [
    ({'num_beams': 1}, 'num_beams'),
    ({'num_beams': 683.5}, 'num_beams'),
    ({'angle_max': -3.0}, 'angle_max'),
    ({'angle_min': -4.0}, 'angle_min'),
    ({'range_max': 0.01}, 'range_max'),
    ({'range_noise_std': -0.1}, 'range_noise_std'),
    ({'rate': 0.0}, 'rate'),
    ({'mount_x': math.nan}, 'mount_x'),
    ({'enabled': 1}, 'enabled'),
])
def test_invalid_lidar_config_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        LidarConfig(**kwargs)
