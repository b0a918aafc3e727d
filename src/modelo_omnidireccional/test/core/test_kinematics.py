"""Mecanum kinematics (core/kinematics.py) against the seed's closed forms and numpy's pinv."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.kinematics import (
    MecanumGeometry, feasible_wheel_speeds, forward_kinematics, inverse_kinematics,
    slip_residual)

GEOMETRY = MecanumGeometry()
MOTOR_LIMIT = 10.4  # [rad/s], the scene's saturation


def random_twists(count, seed, scale=(1.0, 1.0, 3.0)):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, size=(count, 3)) * np.array(scale)


def test_course_platform_defaults():
    assert GEOMETRY.wheel_radius == 0.05
    assert GEOMETRY.lever == pytest.approx(0.35, abs=1e-15)
    assert GEOMETRY.radians_per_tick == pytest.approx(2.0 * math.pi / 500, abs=1e-15)


def test_forward_matrix_is_left_inverse_and_moore_penrose_pseudo_inverse():
    for geometry in (GEOMETRY, MecanumGeometry(0.03, 0.2, 0.11, 1024)):
        T, T_plus = geometry.inverse_matrix, geometry.forward_matrix
        np.testing.assert_allclose(T_plus @ T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T_plus, np.linalg.pinv(T), atol=1e-12)


def test_forward_of_inverse_recovers_1000_random_twists():
    for twist in random_twists(1000, seed=1):
        wheels = inverse_kinematics(GEOMETRY, twist)
        np.testing.assert_allclose(forward_kinematics(GEOMETRY, wheels), twist, atol=1e-12)


def test_seed_inverse_kinematics_example():
    # The seed's experiment: (vx, vy, wz) = (-0.5, -0.5, 0) asks 20 rad/s of FR and RL.
    np.testing.assert_allclose(inverse_kinematics(GEOMETRY, (-0.5, -0.5, 0.0)),
                               [0.0, -20.0, -20.0, 0.0], atol=1e-12)


def test_forward_kinematics_of_unit_wheel_vectors():
    r, L = 0.05, 0.35
    np.testing.assert_allclose(forward_kinematics(GEOMETRY, (1.0, 0.0, 0.0, 0.0)),
                               [r / 4, -r / 4, -r / (4 * L)], atol=1e-15)
    np.testing.assert_allclose(forward_kinematics(GEOMETRY, (0.0, 0.0, 0.0, 1.0)),
                               [r / 4, -r / 4, r / (4 * L)], atol=1e-15)
    np.testing.assert_allclose(forward_kinematics(GEOMETRY, (1.0, 1.0, 1.0, 1.0)),
                               [r, 0.0, 0.0], atol=1e-15)


def test_sign_conventions_follow_rep_103():
    # Forward: all wheels forward. Left strafe (+y): FL and RR backwards. CCW (+z): the
    # right-hand wheels forward.
    assert np.all(inverse_kinematics(GEOMETRY, (1.0, 0.0, 0.0)) > 0)
    np.testing.assert_array_equal(np.sign(inverse_kinematics(GEOMETRY, (0.0, 1.0, 0.0))),
                                  [-1, 1, 1, -1])
    np.testing.assert_array_equal(np.sign(inverse_kinematics(GEOMETRY, (0.0, 0.0, 1.0))),
                                  [-1, 1, -1, 1])


def test_saturation_of_the_seed_command_keeps_its_direction():
    command = feasible_wheel_speeds(GEOMETRY, (-0.5, -0.5, 0.0), MOTOR_LIMIT)
    np.testing.assert_allclose(command.wheel_speeds, [0.0, -10.4, -10.4, 0.0], atol=1e-12)
    assert command.scale == pytest.approx(0.52, abs=1e-12)
    assert command.saturated
    # What the platform did in the recording: 0.26 m/s on each axis.
    np.testing.assert_allclose(forward_kinematics(GEOMETRY, command.wheel_speeds),
                               [-0.26, -0.26, 0.0], atol=1e-12)


def test_feasible_command_is_untouched():
    command = feasible_wheel_speeds(GEOMETRY, (0.2, -0.1, 0.3), MOTOR_LIMIT)
    assert command.scale == 1.0 and not command.saturated
    np.testing.assert_allclose(command.wheel_speeds,
                               inverse_kinematics(GEOMETRY, (0.2, -0.1, 0.3)), atol=0)


def test_scaled_infeasible_twists_stay_parallel_to_the_command():
    twists = random_twists(500, seed=2, scale=(3.0, 3.0, 10.0))
    checked = 0
    for twist in twists:
        if np.max(np.abs(inverse_kinematics(GEOMETRY, twist))) <= MOTOR_LIMIT:
            continue
        command = feasible_wheel_speeds(GEOMETRY, twist, MOTOR_LIMIT)
        moved = forward_kinematics(GEOMETRY, command.wheel_speeds)
        assert 0.0 < command.scale < 1.0
        assert np.max(np.abs(command.wheel_speeds)) == pytest.approx(MOTOR_LIMIT, rel=1e-12)
        np.testing.assert_allclose(moved, command.scale * twist, atol=1e-12)
        # Parallel: unit vectors agree (norm of the cross product of 3-vectors is ~0).
        assert np.linalg.norm(np.cross(moved, twist)) <= 1e-12 * np.linalg.norm(twist) ** 2
        checked += 1
    assert checked > 400   # the range above makes nearly all of them infeasible


@pytest.mark.parametrize('limit', [0.0, -1.0, float('nan'), float('inf')])
def test_invalid_motor_limit_is_refused(limit):
    with pytest.raises(ConfigError, match='max_wheel_speed'):
        feasible_wheel_speeds(GEOMETRY, (0.1, 0.0, 0.0), limit)


@pytest.mark.parametrize('field, value', [
    ('wheel_radius', 0.0), ('wheel_radius', -0.05), ('wheel_radius', float('nan')),
    ('half_length', 0.0), ('half_length', float('inf')), ('half_width', -0.175),
    ('ticks_per_revolution', 0), ('ticks_per_revolution', 500.5), ('wheel_radius', '0.05'),
])
def test_invalid_geometry_is_refused_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        MecanumGeometry(**{field: value})


def test_slip_residual_is_zero_for_rigid_motion_and_flags_one_slipping_wheel():
    dt = 0.05
    for twist in random_twists(200, seed=3):
        angles = inverse_kinematics(GEOMETRY, twist) * dt
        assert abs(slip_residual(angles)) < 1e-12
        for wheel, sign in enumerate((1.0, 1.0, -1.0, -1.0)):
            slipped = angles.copy()
            slipped[wheel] += 0.1   # one wheel turned 0.1 rad more than the body moved
            assert slip_residual(slipped) == pytest.approx(sign * 0.1, abs=1e-12)
