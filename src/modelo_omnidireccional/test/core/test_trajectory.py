"""Square waypoints, nearest start and distance to the path, against closed forms."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.trajectory import (
    SquareConfig,
    distance_to_square,
    nearest_waypoint_index,
    square_corners,
    square_waypoints,
)

SEED_CORNERS = np.array([[2.0, -2.0], [2.0, 2.0], [-2.0, 2.0], [-2.0, -2.0]])


def shoelace_area(xy):
    """Signed area [m^2] of the closed polygon through xy: positive when counter-clockwise."""
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_default_is_80_waypoints_of_pose_triples():
    w = square_waypoints()
    assert w.shape == (80, 3)
    assert np.all(np.isfinite(w))
    assert SquareConfig().count == 80


def test_ccw_order_polar_angle_increases_once_around():
    w = square_waypoints()
    closed = np.vstack([w, w[:1]])   # back to the first waypoint
    polar = np.unwrap(np.arctan2(closed[:, 1], closed[:, 0]))
    assert np.all(np.diff(polar) > 0)
    assert polar[-1] - polar[0] == pytest.approx(2.0 * math.pi, abs=1e-12)
    # Corners are waypoints, so the waypoint polygon is the square itself: area (2h)^2.
    assert shoelace_area(w[:, :2]) == pytest.approx(16.0, abs=1e-12)


def test_every_corner_appears_exactly_once_at_the_end_of_its_side():
    w = square_waypoints()
    for k, corner in enumerate([SEED_CORNERS[1], SEED_CORNERS[2], SEED_CORNERS[3], SEED_CORNERS[0]]):
        matches = np.flatnonzero(np.all(w[:, :2] == corner, axis=1))   # linspace is exact at ends
        assert matches.tolist() == [20 * k + 19]
    assert w[0, :2].tolist() == pytest.approx([2.0, -1.8])


def test_spacing_is_0_2_m_everywhere_including_the_wrap():
    w = square_waypoints()
    steps = np.linalg.norm(np.diff(w[:, :2], axis=0, append=w[:1, :2]), axis=1)
    np.testing.assert_allclose(steps, 0.2, atol=1e-12)
    assert SquareConfig().spacing == pytest.approx(0.2)


def test_each_side_lies_on_its_edge_of_the_square():
    w = square_waypoints()
    sides = w[:, :2].reshape(4, 20, 2)
    np.testing.assert_allclose(sides[0, :, 0], 2.0)   # (2,-2) -> (2,2): x = 2
    np.testing.assert_allclose(sides[1, :, 1], 2.0)   # (2,2) -> (-2,2): y = 2
    np.testing.assert_allclose(sides[2, :, 0], -2.0)  # (-2,2) -> (-2,-2): x = -2
    np.testing.assert_allclose(sides[3, :, 1], -2.0)  # (-2,-2) -> (2,-2): y = -2


def test_orientation_faces_away_from_the_centre():
    w = square_waypoints()
    np.testing.assert_allclose(w[:, 2], np.arctan2(w[:, 1], w[:, 0]), atol=1e-15)
    assert w[39, 2] == pytest.approx(3.0 * math.pi / 4.0)   # corner (-2, 2)


def test_cw_is_the_reversed_cycle_and_ends_on_corner_0():
    ccw = square_waypoints(direction='ccw')
    cw = square_waypoints(direction='cw')
    np.testing.assert_allclose(cw, np.roll(ccw[::-1], -1, axis=0), atol=1e-12)
    assert cw[0, :2].tolist() == pytest.approx([1.8, -2.0])
    assert cw[-1, :2].tolist() == [2.0, -2.0]
    assert shoelace_area(cw[:, :2]) == pytest.approx(-16.0, abs=1e-12)
    np.testing.assert_allclose(cw[:, 2], np.arctan2(cw[:, 1], cw[:, 0]), atol=1e-15)


def test_parameters_change_size_count_and_spacing():
    w = square_waypoints(half_side=1.0, per_side=5)
    assert w.shape == (20, 3)
    steps = np.linalg.norm(np.diff(w[:, :2], axis=0, append=w[:1, :2]), axis=1)
    np.testing.assert_allclose(steps, 0.4, atol=1e-12)
    np.testing.assert_allclose(np.max(np.abs(w[:, :2]), axis=1), 1.0)   # all on the 2 m square
    assert square_corners(1.0).tolist() == (SEED_CORNERS / 2.0).tolist()
    assert square_corners(1.0, 'cw').tolist() == (SEED_CORNERS[[0, 3, 2, 1]] / 2.0).tolist()


def test_integral_float_per_side_is_accepted_as_int():
    config = SquareConfig(per_side=20.0)
    assert config.per_side == 20 and isinstance(config.per_side, int)


@pytest.mark.parametrize('kwargs, field', [
    ({'half_side': 0.0}, 'half_side'),
    ({'half_side': -2.0}, 'half_side'),
    ({'half_side': math.nan}, 'half_side'),
    ({'half_side': math.inf}, 'half_side'),
    ({'half_side': True}, 'half_side'),
    ({'per_side': 0}, 'per_side'),
    ({'per_side': 2.5}, 'per_side'),
    ({'per_side': True}, 'per_side'),
    ({'per_side': '20'}, 'per_side'),
    ({'direction': 'clockwise'}, 'direction'),
])
def test_invalid_parameters_are_refused_naming_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        square_waypoints(**kwargs)


def test_nearest_start_from_the_scene_start_pose_is_that_corner():
    w = square_waypoints()
    assert nearest_waypoint_index(w, (-2.0, 2.0, math.pi / 2.0)) == 39


def test_nearest_matches_brute_force_at_random_points():
    w = square_waypoints()
    rng = np.random.default_rng(20150)
    for x, y in rng.uniform(-3.0, 3.0, size=(200, 2)):
        brute = min(range(len(w)), key=lambda i: (math.hypot(w[i, 0] - x, w[i, 1] - y), i))
        assert nearest_waypoint_index(w, (x, y, 0.0)) == brute


def test_nearest_tie_goes_to_the_lowest_index():
    w = square_waypoints()
    # The origin is 2 m from the four side midpoints (indices 9, 29, 49, 69).
    assert nearest_waypoint_index(w, (0.0, 0.0)) == 9


@pytest.mark.parametrize('point, expected', [
    ((2.0, 0.3), 0.0),              # on a side
    ((-2.0, -2.0), 0.0),            # on a corner
    ((0.0, 0.0), 2.0),              # centre: h
    ((1.5, 0.0), 0.5),              # inside: h - |x|
    ((1.5, -1.8), 0.2),             # inside, nearest side y = -2
    ((3.0, 0.0), 1.0),              # outside a side: |x| - h
    ((0.4, -2.5), 0.5),
    ((3.0, 3.0), math.sqrt(2.0)),   # outside a corner: distance to the corner
    ((-2.3, 2.4), 0.5),             # hypot(0.3, 0.4)
])
def test_distance_to_square_closed_forms(point, expected):
    assert float(distance_to_square(np.array([point]))[0]) == pytest.approx(expected, abs=1e-12)


def test_distance_to_square_matches_a_densely_sampled_path():
    # Reference independent of the formula: the nearest of 16 000 points 1 mm apart on the
    # boundary, which overestimates the true distance by at most 0.5 mm.
    s = np.linspace(-2.0, 2.0, 4001)
    edge = np.concatenate([np.column_stack([np.full_like(s, 2.0), s]),
                           np.column_stack([s, np.full_like(s, 2.0)]),
                           np.column_stack([np.full_like(s, -2.0), s]),
                           np.column_stack([s, np.full_like(s, -2.0)])])
    rng = np.random.default_rng(3)
    points = rng.uniform(-3.5, 3.5, size=(300, 2))
    reference = np.min(np.linalg.norm(points[:, None, :] - edge[None, :, :], axis=2), axis=1)
    got = distance_to_square(points)
    assert got.shape == (300,)
    assert np.all(got <= reference + 1e-12)
    assert np.all(reference - got <= 5e-4 + 1e-12)


def test_distance_to_square_shapes_half_side_and_nan():
    w = square_waypoints(half_side=1.0, per_side=7)
    np.testing.assert_allclose(distance_to_square(w[:, :2], 1.0), 0.0, atol=1e-12)
    assert distance_to_square(np.array([0.0, 0.0]), 1.0).shape == ()
    assert float(distance_to_square([0.25, 0.0], 1.0)) == pytest.approx(0.75)
    assert math.isnan(float(distance_to_square([math.nan, 0.0])))
    with pytest.raises(ValueError):
        distance_to_square(np.zeros((4, 3)))
    with pytest.raises(ConfigError, match='half_side'):
        distance_to_square(np.zeros((4, 2)), half_side=-1.0)
