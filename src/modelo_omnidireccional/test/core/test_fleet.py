"""Several robots in one world (sim/fleet.py): one robot alone is exactly a Simulator; each
robot's LiDAR sees the others' bodies where the geometry puts them, never its own; the post
detector does not take a body for a post."""
import dataclasses
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.detector import PostDetector
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.sim import SimConfig, Simulator, World
from modelo_omnidireccional.sim.fleet import Fleet, body_half_extents, body_segments

CONFIG = SimConfig()


def at(pose, config=CONFIG):
    return dataclasses.replace(config, initial_pose=tuple(pose))


def test_one_robot_alone_is_exactly_a_simulator():
    fleet, alone = Fleet([CONFIG], [7]), Simulator(CONFIG, 7)
    for sim in (fleet.robots[0], alone):
        sim.set_wheel_commands((3.0, -2.0, 2.5, -1.5))
    for _ in range(400):          # 2 s: 40 encoder readings, 20 scans
        a, = fleet.step()
        b = alone.step()
        assert np.array_equal(a.ground_truth.pose_map, b.ground_truth.pose_map)
        assert (a.encoders is None) == (b.encoders is None)
        if a.encoders is not None:
            assert np.array_equal(a.encoders.ticks, b.encoders.ticks)
        assert (a.scan is None) == (b.scan is None)
        if a.scan is not None:
            assert np.array_equal(a.scan.ranges, b.scan.ranges)


def test_a_lidar_sees_the_other_robot_where_its_body_is_and_never_its_own():
    """Robot B 1.5 m ahead of robot A, turned 90 deg: A's forward beam ends on B's near side
    at 1.5 - half_y from A's centre (closed form, from the laser's mount); in an empty world
    each robot's returns all lie on the other's outline, none on its own."""
    empty = dataclasses.replace(CONFIG, world=World(posts=((20.0, 20.0),), walls=()))
    fleet = Fleet([at((0.0, 0.0, 0.0), empty), at((1.5, 0.0, 0.5 * math.pi), empty)])
    fleet.step()
    a, b = fleet.robots
    half_x, half_y = body_half_extents(empty)
    lidar = empty.lidar
    angles = lidar.beam_angles()
    centre = int(np.argmin(np.abs(angles)))
    ranges = a.true_ranges()
    expected = (1.5 - half_y) - lidar.mount_x     # B turned 90 deg: its side faces A
    assert ranges[centre] == pytest.approx(expected / math.cos(angles[centre]), abs=1e-9)
    # In this empty world every beam of either robot that hits anything ends on the other's
    # body (on its outline), none on its own.
    for me, other in ((a, b), (b, a)):
        ranges = me.true_ranges()
        lx, ly, lyaw = compose(me.pose, lidar.mount)
        hit = np.isfinite(ranges)
        assert hit.any()
        points = np.column_stack((lx + ranges[hit] * np.cos(lyaw + angles[hit]),
                                  ly + ranges[hit] * np.sin(lyaw + angles[hit])))
        d = points - other.pose[:2]
        c, s = math.cos(other.pose[2]), math.sin(other.pose[2])
        along, across = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        assert np.all(np.abs(along) <= half_x + 1e-9)
        assert np.all(np.abs(across) <= half_y + 1e-9)
        on_outline = np.minimum(half_x - np.abs(along), half_y - np.abs(across))
        assert np.all(on_outline <= 1e-9)


def test_the_detector_does_not_take_another_robot_for_a_post():
    """In the course world, robot B parked 1.2 m in front of robot A's LiDAR: over 20 scans
    A's detector reports posts only where the world's posts are (within 5 cm), none on B."""
    a_pose, b_pose = (-0.5, 0.0, 0.0), (0.9, 0.1, 0.3)
    fleet = Fleet([at(a_pose), at(b_pose)], [1, 2])
    detector, lidar = PostDetector(), CONFIG.lidar
    posts = CONFIG.world.post_array
    scans = 0
    while scans < 20:
        out = fleet.step()[0]
        if out.scan is None:
            continue
        scans += 1
        result = detector.detect(out.scan.ranges, lidar.angle_min, lidar.angle_increment,
                                 lidar.range_min, lidar.range_max, tuple(lidar.mount))
        for d in result.detections:
            x = a_pose[0] + d.range * math.cos(a_pose[2] + d.bearing)
            y = a_pose[1] + d.range * math.sin(a_pose[2] + d.bearing)
            assert np.min(np.hypot(posts[:, 0] - x, posts[:, 1] - y)) <= 0.05, (x, y)
            assert math.hypot(x - b_pose[0], y - b_pose[1]) > 0.3
    # B is really in A's view: some beam ends on its body.
    ranges = fleet.robots[0].true_ranges()
    lx, ly, lyaw = compose(a_pose, lidar.mount)
    angles = lyaw + lidar.beam_angles()
    ends = np.column_stack((lx + ranges * np.cos(angles), ly + ranges * np.sin(angles)))
    assert np.any(np.hypot(*(ends - b_pose[:2]).T) < 0.35)


def test_body_segments_are_the_rotated_rectangle():
    segments = body_segments((1.0, 2.0, 0.5 * math.pi), 0.3, 0.2)
    corners = segments[:, :2]
    expected = [(1.0 - 0.2, 2.0 + 0.3), (1.0 - 0.2, 2.0 - 0.3), (1.0 + 0.2, 2.0 - 0.3),
                (1.0 + 0.2, 2.0 + 0.3)]
    assert np.allclose(corners, expected)
    assert np.allclose(segments[:, 2:], np.roll(corners, -1, axis=0))


def test_a_fleet_refuses_what_it_cannot_step_together():
    with pytest.raises(ConfigError, match='another world'):
        Fleet([CONFIG, dataclasses.replace(CONFIG, world=World(posts=((0.0, 0.0),)))])
    with pytest.raises(ConfigError, match='physics_rate'):
        Fleet([CONFIG, dataclasses.replace(CONFIG, physics_rate=400.0)])
    with pytest.raises(ConfigError, match='seeds'):
        Fleet([CONFIG, CONFIG], [1])
    with pytest.raises(ConfigError, match='finite'):
        Simulator(CONFIG).set_obstacles([(0.0, 0.0, math.nan, 1.0)])


# --- two robots lapping their squares, in process ---------------------------------------------
_TWO: dict = {}


def two_robots(seed):
    """(traces, scans in which each robot's LiDAR had the other's body in view): the run of
    offline.fleet.two_robot_square step by step (FleetPipeline.run's loop), looking between
    steps, once a scan period, at each robot's true ranges with and without the other body."""
    if seed not in _TWO:
        from modelo_omnidireccional.offline.fleet import FleetPipeline, inner_square
        from modelo_omnidireccional.offline.pipeline import PipelineConfig
        from modelo_omnidireccional.sim.fleet import show_each_other
        first = PipelineConfig(seed=seed)
        fleet = FleetPipeline([first, inner_square(first, seed + 1)])
        sims = [p.sim for p in fleet.pipelines]
        seen = [0, 0]
        while not fleet.finished:
            if sims[0].step_count % sims[0].config.steps_per_scan == 0:
                show_each_other(sims)
                for k, sim in enumerate(sims):
                    with_body = sim.true_ranges()
                    sim.set_obstacles(np.zeros((0, 4)))
                    seen[k] += int(np.any(with_body != sim.true_ranges()))
            fleet.step()
        _TWO[seed] = ([p.trace() for p in fleet.pipelines], seen)
    return _TWO[seed]


def _ate(trace):
    e = trace.ekf
    published = np.asarray(e.published, dtype=bool)
    error = np.hypot(*(e.pose[:, :2] - trace.truth[:, :2]).T)[published]
    return float(np.sqrt(np.mean(error ** 2)))


@pytest.mark.parametrize('seed', [0, 3])
def test_two_robots_lap_their_squares_each_ekf_as_good_as_alone(seed):
    """The seed's 4 m square and the 2 m square inside it, one robot each (offline/fleet.py):
    both complete their laps (80 waypoints), each EKF's ATE <= 1 cm (alone, the 4 m
    square's is about 3 mm), the inner robot's LiDAR has the outer robot in view in many
    scans, and no detection that is not a post (the other robot's body) is taken for one."""
    traces, seen = two_robots(seed)
    for trace in traces:
        assert trace.done and int(trace.reached[-1]) == 79
        assert _ate(trace) <= 0.01, _ate(trace)
        taken = sum(int(np.sum((status == 'accepted') & (truth < 0)))
                    for truth, status in zip(trace.landmark_truth, trace.landmark_status))
        assert taken == 0
    assert seen[1] >= 100, seen
