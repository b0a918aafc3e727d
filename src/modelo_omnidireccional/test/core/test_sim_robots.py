"""The simulator node's robots (nodelogic.sim): its `robots` parameter read and refused with
its reason, each robot's topics under its namespace and frames under its prefix, and the
schedule of instants for several robots in one world: the steps a Fleet takes, each robot's
LiDAR seeing the others' bodies; one robot: the schedule of before."""
import dataclasses
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.nodelogic import sim as logic
from modelo_omnidireccional.nodelogic.params import checked_value, defaults
from modelo_omnidireccional.nodelogic.sim import (ENCODERS, INNER_START, TWO_ROBOTS, InstantStepper,
                                                  Robot, build_config, check_apart, parse_robots,
                                                  robots_text)
from modelo_omnidireccional.sim import SimConfig, Simulator, load_world
from modelo_omnidireccional.sim.fleet import Fleet
from modelo_omnidireccional.sim.world import default_world_path


def config(**values):
    v = defaults(logic.PARAMS)
    specs = {p.name: p for p in logic.PARAMS}
    v.update({k: checked_value(specs[k], value) for k, value in values.items()})
    return build_config(v)


def test_robots_default_to_one_in_the_nodes_own_namespace():
    assert config().robots == (Robot(''),)
    assert parse_robots('  ') == (Robot(''),)
    assert config().robot_frames(Robot('')) == config().frames


def test_robots_entries_are_namespaces_with_optional_start_poses():
    robots = parse_robots('r1; r2={x: 1.0, y: -1, yaw_deg: -90}; fleet/r3')
    assert robots == (Robot('r1'), Robot('r2', (1.0, -1.0, -0.5 * math.pi)), Robot('fleet/r3'))
    assert parse_robots(robots_text(robots)) == robots
    assert parse_robots(robots_text(TWO_ROBOTS)) == TWO_ROBOTS
    assert TWO_ROBOTS[1].pose == INNER_START


@pytest.mark.parametrize('text, words', [
    ('r1;;r2', 'an empty entry'),
    ('/r1', 'must be relative'),
    ('2r', "'2r' is not a namespace"),
    ('r1; r1', 'r1 named twice'),
    ('r2={x: 1.0, y: 2.0}', 'the pose of r2 must be {x: X, y: Y, yaw_deg: YAW}'),
    ('r2={x: 1.0, y: 2.0, yaw_deg: .nan}', 'finite numbers'),
    ('r2={x: true, y: 2.0, yaw_deg: 0}', 'finite numbers'),
    ('r2={x: 1.0, y: 2.0, yaw: 0}', 'the pose of r2'),
    ('r2={x: [', 'the pose of r2'),
])
def test_a_bad_robots_entry_is_refused_with_its_reason(text, words):
    with pytest.raises(ConfigError, match='robots: ') as refused:
        config(robots=text)
    assert words in str(refused.value) and '\n' not in str(refused.value)


def test_each_robots_topics_are_under_its_namespace_and_frames_under_its_prefix():
    r1 = Robot('r1')
    assert r1.topic(ENCODERS) == 'r1/robot/encoders'
    assert Robot('').topic(ENCODERS) == 'robot/encoders'
    assert r1.topic('/tf') == '/tf' and r1.topic('/clock') == '/clock'
    frames = config(frame_prefix='fleet/').robot_frames(r1)
    assert frames == {'map_frame': 'map', 'odom_frame': 'fleet/r1/odom',
                      'base_frame': 'fleet/r1/base_link',
                      'ground_truth_frame': 'fleet/r1/base_link_gt',
                      'laser_frame': 'fleet/r1/front_laser'}


def test_robots_that_would_start_inside_each_other_are_refused():
    world = load_world(default_world_path())
    configs = [world, dataclasses.replace(world, initial_pose=INNER_START)]
    check_apart(TWO_ROBOTS, configs)      # the shipped layout: about 4.2 m apart
    close = dataclasses.replace(world, initial_pose=(world.initial_pose[0] + 0.3,
                                                     *world.initial_pose[1:]))
    with pytest.raises(ConfigError, match=r'r1 and r2 start 0\.30 m apart'):
        check_apart(TWO_ROBOTS, [world, close])


def _commanded(sims):
    for k, s in enumerate(sims):
        s.set_wheel_commands((3.0 + k, -2.0, 2.5, -1.5 - k))


def test_two_robots_step_as_a_fleet_and_read_at_the_same_instants():
    """advance_all: each instant is a step where a robot has a reading, every robot's reading
    of that step is in its Instant, and the physics (each LiDAR seeing the other's body) is
    the Fleet's, step for step."""
    configs = [SimConfig(), dataclasses.replace(SimConfig(), initial_pose=(-1.0, 2.0, 0.0))]
    fleet = Fleet(configs, [3, 4])
    sims = [Simulator(c, seed) for c, seed in zip(configs, (3, 4))]
    _commanded(fleet.robots)
    _commanded(sims)
    stepper = InstantStepper(sims, 4, 10)
    reference = {}
    for _ in range(600):    # 3 s
        outs = fleet.step()
        reference[fleet.robots[0].step_count] = outs
    seen_body = False
    while sims[0].step_count < 590:
        instants = stepper.advance_all()
        assert len(instants) == 2 and len({i.step for i in instants}) == 1
        outs = reference[instants[0].step]
        assert any(o.encoders is not None or o.scan is not None for o in outs)
        for instant, out, s in zip(instants, outs, sims):
            assert np.array_equal(s.pose, out.ground_truth.pose_map)
            assert (instant.encoders is None) == (out.encoders is None)
            if out.encoders is not None:
                assert np.array_equal(instant.encoders.ticks, out.encoders.ticks)
            assert (instant.scan is None) == (out.scan is None)
            if out.scan is not None:
                assert np.array_equal(instant.scan.ranges, out.scan.ranges, equal_nan=True)
            assert all(t.step <= instant.step for t in instant.truth)
        if instants[0].scan is not None:
            seen_body = seen_body or not np.array_equal(sims[0].true_ranges(),
                                                        _world_only(sims[0]))
    assert seen_body    # robot 0's LiDAR had robot 1's body in view in some scan


def _world_only(sim):
    """The true ranges of sim's LiDAR now without any other body (the stepper gives it the
    others' bodies again before its next step)."""
    sim.set_obstacles(np.empty((0, 4)))
    return sim.true_ranges()


def test_one_robot_advances_as_before():
    a, b = Simulator(SimConfig(), 5), Simulator(SimConfig(), 5)
    _commanded([a])
    _commanded([b])
    alone, listed = InstantStepper(a, 4, 10), InstantStepper([b], 4, 10)
    for _ in range(40):
        x, (y,) = alone.advance(), listed.advance_all()
        assert (x.step, x.clock_ns) == (y.step, y.clock_ns)
        assert (x.encoders is None) == (y.encoders is None)
        if x.encoders is not None:
            assert np.array_equal(x.encoders.ticks, y.encoders.ticks)
        assert [t.step for t in x.truth] == [t.step for t in y.truth]


def test_a_stepper_refuses_robots_of_different_worlds():
    other = dataclasses.replace(SimConfig(), physics_rate=100.0)
    with pytest.raises(ConfigError, match='physics_rate'):
        InstantStepper([Simulator(SimConfig(), 0), Simulator(other, 1)])


def test_floats_are_written_as_yaml_reads_them_back():
    """config/*.yaml and the -p overrides write floats as YAML 1.1 (PyYAML's, the replay's
    reader) reads numbers: 1e-06 would come back as the text '1e-06'."""
    import yaml

    from modelo_omnidireccional.launching import ros_value
    from modelo_omnidireccional.nodelogic.params import yaml_float
    for value in (1e-6, 1e-12, 2.5e10, 1e22, 0.1, -3.0, 1.5e-07, 123456.789, 1e16):
        for text in (yaml_float(value), ros_value(value)):
            back = yaml.safe_load(text)
            assert isinstance(back, float) and back == value, (value, text)
    assert yaml_float(1e-6) == '1.0e-06'
