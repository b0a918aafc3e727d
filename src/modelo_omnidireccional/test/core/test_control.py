"""Per-axis P waypoint follower: frames, angle wrap, advancement, limits, reconfigure,
and closed loops on an ideal holonomic robot."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.control import (
    DONE,
    HOLDING,
    REJECTED,
    STALE_POSE,
    TRACKING,
    FollowerConfig,
    WaypointFollower,
    limit_twist,
    map_error_to_robot,
)
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import rotation, wrap_angle
from modelo_omnidireccional.core.trajectory import distance_to_square, square_waypoints

DEG = math.pi / 180.0
SCENE_START = (-2.0, 2.0, math.pi / 2.0)   # map -> odom of the course scene
DT = 0.05                                  # [s] 20 Hz control


def integrate_body_twist(pose, twist, dt):
    """Exact motion of an ideal holonomic robot holding body twist (vx, vy, wz) for dt:
    the SE(2) exponential, so the reference robot adds no integration error."""
    x, y, th = pose
    vx, vy, wz = twist
    a = wz * dt
    if abs(a) < 1e-9:
        dx, dy = vx * dt, vy * dt
    else:
        dx = (math.sin(a) * vx - (1.0 - math.cos(a)) * vy) / wz
        dy = ((1.0 - math.cos(a)) * vx + math.sin(a) * vy) / wz
    c, s = math.cos(th), math.sin(th)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(th + a)])


def run_closed_loop(follower, start, t_max):
    """Drive the ideal robot from ``start`` until done or t_max [s]; returns the log."""
    pose = np.array(start, dtype=float)
    t = 0.0
    poses, outputs = [pose], []
    while t < t_max:
        out = follower.compute(pose, t)
        outputs.append(out)
        if out.done:
            break
        pose = integrate_body_twist(pose, out.twist, DT)
        poses.append(pose)
        t += DT
    return np.array(poses), outputs, t


def test_reference_robot_matches_fine_euler_integration():
    pose, twist = (0.3, -0.2, 0.4), (0.5, -0.3, 0.9)
    fine = np.array(pose)
    for _ in range(10000):
        th = fine[2]
        fine = fine + np.array([twist[0] * math.cos(th) - twist[1] * math.sin(th),
                                twist[0] * math.sin(th) + twist[1] * math.cos(th),
                                twist[2]]) * (1.0 / 10000)
    np.testing.assert_allclose(integrate_body_twist(pose, twist, 1.0), fine, atol=1e-4)


# --- configuration -------------------------------------------------------------------
def test_config_defaults_are_the_seeds():
    c = FollowerConfig()
    assert (c.kp_x, c.kp_y, c.kp_theta) == (1.0, 1.0, 1.0)
    assert (c.position_tolerance, c.angle_tolerance) == (0.1, 0.15)
    assert (c.max_linear_speed, c.max_angular_speed, c.loops) == (0.5, 1.0, 1)


@pytest.mark.parametrize('field, value', [
    ('kp_x', -1.0), ('kp_y', 0.0), ('kp_theta', math.nan), ('kp_x', math.inf), ('kp_y', True),
    ('position_tolerance', -0.1), ('angle_tolerance', 0.0), ('position_tolerance', '0.1'),
    ('max_linear_speed', 0.0), ('max_angular_speed', -1.0), ('max_linear_speed', math.nan),
    ('pose_timeout', 0.0), ('loops', 0), ('loops', 1.5), ('loops', math.inf),
])
def test_config_refuses_invalid_values_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field) as info:
        FollowerConfig(**{field: value})
    assert '\n' not in str(info.value)


def test_config_accepts_inf_limits_and_integral_float_loops():
    c = FollowerConfig(max_linear_speed=math.inf, max_angular_speed=math.inf, loops=2.0)
    assert c.loops == 2 and isinstance(c.loops, int)


def test_follower_refuses_malformed_waypoints():
    for bad in ([], np.zeros((3, 2)), [[0.0, math.nan, 0.0]]):
        with pytest.raises(ConfigError, match='waypoints'):
            WaypointFollower(bad)


# --- frames and angles ---------------------------------------------------------------
def test_map_error_to_robot_is_the_transposed_rotation():
    rng = np.random.default_rng(1)
    errors = rng.normal(size=(50, 2))
    thetas = rng.uniform(-math.pi, math.pi, size=50)
    got = map_error_to_robot(errors, thetas)
    expected = np.array([rotation(th).T @ e for e, th in zip(errors, thetas)])
    np.testing.assert_allclose(got, expected, atol=1e-12)
    np.testing.assert_allclose(map_error_to_robot([1.0, 0.0], math.pi / 2.0), [0.0, -1.0], atol=1e-15)


def test_robot_facing_plus_y_told_to_go_plus_x_moves_along_its_minus_y():
    follower = WaypointFollower([[1.0, 0.0, math.pi / 2.0]])
    out = follower.compute((0.0, 0.0, math.pi / 2.0))
    vx, vy, wz = out.twist
    assert abs(vx) < 1e-12 and vy < 0.0 and abs(wz) < 1e-12
    # Within the limits the command is exactly kp * error; 1 m at kp 1 is limited to 0.5 m/s.
    assert vy == pytest.approx(-0.5)
    np.testing.assert_allclose(out.error_map, [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(out.error_robot, [0.0, -1.0, 0.0], atol=1e-12)


def test_heading_error_is_normalised_across_pi():
    # A 1 deg tolerance, so the 2 deg error is tracked rather than taken as reached.
    config = FollowerConfig(kp_theta=1.5, angle_tolerance=1.0 * DEG)
    follower = WaypointFollower([[0.0, 0.0, 179.0 * DEG]], config)
    out = follower.compute((0.0, 0.0, -179.0 * DEG))
    assert out.status == TRACKING
    assert out.error_map[2] == pytest.approx(-2.0 * DEG, abs=1e-12)
    assert out.twist[2] == pytest.approx(-3.0 * DEG, abs=1e-12)   # turn the short way


def test_commands_are_gain_times_robot_frame_error_within_limits():
    config = FollowerConfig(kp_x=0.8, kp_y=1.3, kp_theta=2.0,
                            max_linear_speed=math.inf, max_angular_speed=math.inf)
    follower = WaypointFollower([[1.0, 2.0, 0.5]], config)
    pose = (0.7, 1.6, 0.2)
    out = follower.compute(pose)
    e_robot = rotation(0.2).T @ np.array([0.3, 0.4])
    np.testing.assert_allclose(out.twist, [0.8 * e_robot[0], 1.3 * e_robot[1], 2.0 * 0.3], atol=1e-12)
    assert not out.limited and out.scale == 1.0 and out.status == TRACKING


# --- advancement ---------------------------------------------------------------------
@pytest.mark.parametrize('pose, advances', [
    ((0.05, 0.05, 0.10), True),     # inside both tolerances
    ((0.05, 0.05, 0.20), False),    # position only
    ((0.12, 0.00, 0.00), False),    # heading only
    ((0.10, 0.00, 0.00), False),    # on the position boundary: the test is strict
    ((0.00, 0.00, 0.15), False),    # on the angle boundary
])
def test_advance_only_inside_both_tolerances(pose, advances):
    follower = WaypointFollower([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    out = follower.compute(pose)
    assert follower.start_index == 0
    assert out.advanced is advances
    assert out.reached == follower.reached == int(advances)
    assert out.goal_index == follower.goal_index == int(advances)


def test_at_most_one_waypoint_per_call():
    # Four identical waypoints: the robot satisfies all of them at once.
    follower = WaypointFollower([[0.0, 0.0, 0.0]] * 4)
    counts = [follower.compute((0.0, 0.0, 0.0)).reached for _ in range(5)]
    assert counts == [1, 2, 3, 4, 4]
    assert follower.done


def test_after_advancing_the_command_heads_for_the_next_goal():
    config = FollowerConfig(max_linear_speed=math.inf, max_angular_speed=math.inf)
    follower = WaypointFollower([[0.0, 0.0, 0.0], [0.0, 0.2, 0.0]], config)
    out = follower.compute((0.0, 0.0, 0.0))
    assert out.advanced and out.goal_index == 1
    np.testing.assert_allclose(out.twist, [0.0, 0.2, 0.0], atol=1e-12)


def test_start_is_the_nearest_waypoint_and_the_lap_wraps():
    follower = WaypointFollower(square_waypoints())
    assert follower.compute(SCENE_START).goal_index == 39
    assert follower.start_index == 39
    follower.start((1.9, -1.45, 0.0))          # nearest (2, -1.4), index 2
    assert follower.start_index == 2 and follower.reached == 0
    with pytest.raises(ValueError):
        follower.start((math.nan, 0.0, 0.0))


# --- speed limits --------------------------------------------------------------------
def test_limit_twist_keeps_direction_and_respects_both_limits():
    rng = np.random.default_rng(42)
    saw = {'none': 0, 'linear': 0, 'angular': 0}
    for twist in rng.normal(scale=[0.6, 0.6, 1.2], size=(500, 3)):
        out, scale = limit_twist(twist, 0.5, 1.0)
        linear, angular = math.hypot(out[0], out[1]), abs(out[2])
        assert linear <= 0.5 + 1e-12 and angular <= 1.0 + 1e-12
        assert 0.0 < scale <= 1.0
        np.testing.assert_allclose(out, scale * twist, atol=1e-15)   # same direction
        if scale == 1.0:
            saw['none'] += 1
        else:
            # The factor is the largest allowed: one of the limits is met exactly.
            binding = 'linear' if abs(linear - 0.5) < 1e-12 else 'angular'
            assert (linear == pytest.approx(0.5)) or (angular == pytest.approx(1.0))
            saw[binding] += 1
    assert all(count > 50 for count in saw.values()), saw


def test_limit_twist_closed_forms():
    np.testing.assert_allclose(limit_twist((0.6, 0.8, 0.5), 0.5, 1.0)[0], [0.3, 0.4, 0.25])
    np.testing.assert_allclose(limit_twist((0.1, 0.0, 2.0), 0.5, 1.0)[0], [0.05, 0.0, 1.0])
    # Both over: the tighter ratio wins (linear 1.0/0.5 = 2, angular 4/1 = 4).
    out, scale = limit_twist((0.0, 1.0, 4.0), 0.5, 1.0)
    assert scale == pytest.approx(0.25)
    np.testing.assert_allclose(out, [0.0, 0.25, 1.0])
    assert limit_twist((3.0, 4.0, 9.0), math.inf, math.inf)[1] == 1.0


def test_limit_twist_zeroes_non_finite_and_refuses_bad_limits():
    out, scale = limit_twist((math.nan, 0.0, 0.0), 0.5, 1.0)
    assert out.tolist() == [0.0, 0.0, 0.0] and scale == 0.0
    with pytest.raises(ConfigError, match='max_linear_speed'):
        limit_twist((0.0, 0.0, 0.0), -0.5, 1.0)
    with pytest.raises(ConfigError, match='max_angular_speed'):
        limit_twist((0.0, 0.0, 0.0), 0.5, math.nan)


def test_compute_reports_when_the_command_was_limited():
    follower = WaypointFollower([[2.0, 0.0, 0.0]])
    out = follower.compute((0.0, 0.0, 0.0))
    assert out.limited and out.scale == pytest.approx(0.25)
    np.testing.assert_allclose(out.twist, [0.5, 0.0, 0.0])


# --- run-time changes, done, bad input -----------------------------------------------
def test_reconfigure_validates_is_atomic_and_keeps_progress():
    follower = WaypointFollower(square_waypoints())
    pose = np.array(SCENE_START)
    for _ in range(60):
        pose = integrate_body_twist(pose, follower.compute(pose).twist, DT)
    reached, goal = follower.reached, follower.goal_index
    assert reached >= 1
    new = follower.reconfigure(kp_x=2.0, max_linear_speed=0.3)
    assert new.kp_x == 2.0 and follower.config.max_linear_speed == 0.3
    assert (follower.reached, follower.goal_index) == (reached, goal)
    for changes, field in [({'kp_theta': -1.0}, 'kp_theta'),
                           ({'kp_y': 1.0, 'angle_tolerance': -0.1}, 'angle_tolerance'),
                           ({'gain': 1.0}, 'gain')]:
        with pytest.raises(ConfigError, match=field):
            follower.reconfigure(**changes)
        assert follower.config == new   # nothing applied
    assert (follower.reached, follower.goal_index) == (reached, goal)


def test_changing_loops_ends_or_resumes_the_run():
    follower = WaypointFollower([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], FollowerConfig(loops=2))
    for _ in range(3):
        follower.compute((0.0, 0.0, 0.0))
    assert follower.reached == 3 and not follower.done
    follower.reconfigure(loops=1)
    assert follower.done and follower.compute((0.0, 0.0, 0.0)).status == DONE
    follower.reconfigure(loops=3)
    assert not follower.done and follower.goal_index == 1
    assert follower.compute((0.0, 0.0, 0.0)).reached == 4


def test_done_commands_zero_and_holds():
    follower = WaypointFollower([[0.0, 0.0, 0.0]])
    first = follower.compute((0.05, 0.0, 0.0), t=3.0)
    assert first.done and first.advanced and first.status == DONE
    assert first.twist.tolist() == [0.0, 0.0, 0.0]
    assert follower.finished_at == 3.0
    later = follower.compute((1.0, -1.0, 2.0), t=4.0)   # pushed away: still holds zero
    assert later.done and later.twist.tolist() == [0.0, 0.0, 0.0] and later.reached == 1
    assert later.goal_index == 0 and later.error_map[0] == pytest.approx(-1.0)


@pytest.mark.parametrize('bad', [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0),
                                 (0.0, 0.0, 0.0, 0.0), None, 'pose', [[0.0, 0.0, 0.0]]])
def test_bad_pose_is_rejected_without_touching_state(bad):
    follower = WaypointFollower(square_waypoints())
    before = follower.compute(bad)
    assert before.status == REJECTED and before.reason and not follower.started
    assert before.twist.tolist() == [0.0, 0.0, 0.0] and before.goal_index is None
    follower.compute(SCENE_START)
    out = follower.compute(bad)
    assert out.status == REJECTED and out.goal_index == 39
    assert np.all(np.isfinite(out.error_map)) and np.all(np.isfinite(out.twist))


def test_stale_pose_stops_and_is_not_used_to_advance():
    follower = WaypointFollower([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], FollowerConfig(pose_timeout=0.5))
    for age in (0.51, math.nan):
        out = follower.compute((0.0, 0.0, 0.0), pose_age=age)   # would reach waypoint 0
        assert out.status == STALE_POSE and out.twist.tolist() == [0.0, 0.0, 0.0]
        assert follower.reached == 0
    assert follower.compute((0.0, 0.0, 0.0), pose_age=0.5).advanced


def test_hold_is_a_zero_command_that_keeps_progress():
    follower = WaypointFollower([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    follower.compute((0.0, 0.0, 0.0))
    out = follower.hold('paused')
    assert out.status == HOLDING and out.reason == 'paused'
    assert out.twist.tolist() == [0.0, 0.0, 0.0] and out.reached == 1 and out.goal_index == 1


# --- closed loop on an ideal holonomic robot -----------------------------------------
# Along a side each goal is about 0.3 m away when the previous one is reached (0.2 m
# spacing + up to 0.1 m tolerance); a first-order P loop closes 0.3 m to 0.1 m in
# ln(3)/kp = 1.1 s, so a lap takes about 80 * 1.1 = 88 s. 100 s allows ~13 % more; the
# lower bound is the 16 m perimeter at 0.5 m/s (the speed limit).
LAP_TIME_BOUND = 100.0


def test_seed_lap_from_the_scene_start_reaches_all_80_in_order():
    waypoints = square_waypoints()
    follower = WaypointFollower(waypoints)
    poses, outputs, t = run_closed_loop(follower, SCENE_START, t_max=2 * LAP_TIME_BOUND)
    assert follower.done and follower.reached == 80
    assert 16.0 / 0.5 < t < LAP_TIME_BOUND
    reached_goals = [out.goal_index for out in outputs if out.advanced]
    # The goal reported in an advancing step is the next one (or the last, when done).
    assert reached_goals[:-1] == [(39 + k + 1) % 80 for k in range(79)]
    assert reached_goals[-1] == 38
    assert len(follower.reached_at) == 80 and follower.finished_at == pytest.approx(t)
    assert follower.started_at == 0.0 and np.all(np.diff(follower.reached_at) > 0)
    final_error = outputs[-1].error_map
    assert math.hypot(final_error[0], final_error[1]) < 0.1 and abs(final_error[2]) < 0.15
    twists = np.array([out.twist for out in outputs])
    assert np.all(np.hypot(twists[:, 0], twists[:, 1]) <= 0.5 + 1e-12)
    assert np.all(np.abs(twists[:, 2]) <= 1.0 + 1e-12)
    # The chase cuts corners by a few cm: path RMSE measured 0.010 m, max 0.064 m.
    distance = distance_to_square(poses[:, :2])
    assert math.sqrt(np.mean(distance ** 2)) < 0.02 and distance.max() < 0.1


def test_closed_loop_from_random_starts_and_both_directions():
    rng = np.random.default_rng(2015)
    for direction in ('ccw', 'cw'):
        waypoints = square_waypoints(direction=direction)
        for _ in range(3):
            start = (*rng.uniform(-3.0, 3.0, size=2), rng.uniform(-math.pi, math.pi))
            follower = WaypointFollower(waypoints)
            # Up to ~2.9 m to the first goal at 0.5 m/s, then a lap.
            _, outputs, t = run_closed_loop(follower, start, t_max=LAP_TIME_BOUND + 10.0)
            assert follower.done and follower.reached == 80, (direction, start)
            visited = [out.goal_index for out in outputs if out.advanced][:-1]
            assert visited == [(follower.start_index + k + 1) % 80 for k in range(79)]


def test_loops_repeat_the_lap():
    follower = WaypointFollower(square_waypoints(half_side=1.0, per_side=5), FollowerConfig(loops=2))
    _, outputs, t = run_closed_loop(follower, (1.0, -1.0, -math.pi / 4.0), t_max=200.0)
    assert follower.done and follower.reached == 40
    visited = [out.goal_index for out in outputs if out.advanced]
    start = follower.start_index
    assert start == 19
    assert visited[:-1] == [(start + k + 1) % 20 for k in range(39)]
    assert outputs[-1].total == 40
