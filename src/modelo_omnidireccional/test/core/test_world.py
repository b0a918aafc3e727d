"""World files: defaults, the post layout's visibility guarantee, and validation errors."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.sim import (EncoderGlitch, Kick, LidarConfig, SimConfig,
                                                   World, cast_rays, config_from_dict,
                                                   default_world_path, load_world)

MIN_BEAMS = 3    # a post counts as seen when at least this many beams hit it
MIN_POSTS = 3    # the brief's "several"


def square_waypoints():
    """The seed's square, corners (±2, ±2): 80 waypoints 0.2 m apart, facing away from the
    centre (built here, independently of core/trajectory.py)."""
    s = np.linspace(-2.0, 2.0, 21)[1:]
    two = np.full(20, 2.0)
    xy = np.vstack([np.column_stack([two, s]), np.column_stack([-s, two]),
                    np.column_stack([-two, -s]), np.column_stack([s, -two])])
    return np.column_stack([xy, np.arctan2(xy[:, 1], xy[:, 0])])


def posts_seen(config: SimConfig, pose) -> int:
    """Posts hit by >= MIN_BEAMS beams of a noise-free scan from pose (walls, cylinders and
    other posts occlude)."""
    lidar, world = config.lidar, config.world
    x, y, yaw = compose(pose, lidar.mount)
    _, hits = cast_rays((x, y), yaw + lidar.beam_angles(), world.circles(), world.segments(),
                        lidar.range_max, return_hits=True)
    per_post = np.bincount(hits[(hits >= 0) & (hits < len(world.posts))],
                           minlength=len(world.posts))
    return int(np.sum(per_post >= MIN_BEAMS))


def test_default_world_file_is_the_default_config():
    config = load_world(default_world_path())
    assert config == SimConfig()
    assert len(config.world.posts) == 16 and set(config.world.post_diameters) == {0.1}
    assert config.initial_pose == pytest.approx((-2.0, 2.0, math.pi / 2.0), abs=1e-15)
    assert config.world.walls == () and config.world.cylinders == ()
    assert config.motors.max_speed == 10.4 and config.physics_rate >= 200.0
    assert (config.slip.scale_x, config.slip.scale_y, config.slip.scale_yaw) == (0.98, 0.9, 1.1)


@pytest.mark.parametrize('name', ['default.yaml', 'clutter.yaml'])
def test_several_posts_are_seen_on_and_around_the_square(name):
    config = load_world(default_world_path().parent / name)
    waypoints = square_waypoints()
    rng = np.random.default_rng(2015)
    around = waypoints[rng.integers(0, 80, 150)] + np.column_stack(
        [rng.uniform(-0.5, 0.5, (150, 2)), rng.uniform(-0.5, 0.5, 150)])
    poses = np.vstack([waypoints, [config.initial_pose], around])
    seen = np.array([posts_seen(config, pose) for pose in poses])
    assert seen.min() >= MIN_POSTS
    # Margin measured when the layout was chosen: >= 6 on the square, >= 4 around it.
    assert seen[:81].min() >= 6 and seen.min() >= 4


def test_posts_stay_clear_of_the_path_and_of_each_other():
    posts = World().post_array
    outside = np.maximum(np.abs(posts) - 2.0, 0.0)
    assert np.min(np.hypot(outside[:, 0], outside[:, 1])) >= 1.0   # no post on the path
    gaps = np.linalg.norm(posts[:, None] - posts[None], axis=2) + 1e9 * np.eye(len(posts))
    assert gaps.min() >= 0.9   # no two posts merge into one cluster


def test_the_layout_has_no_rotational_or_mirror_symmetry():
    posts = World().post_array
    def matches(transformed):
        gaps = np.linalg.norm(transformed[:, None] - posts[None], axis=2)
        return np.all(gaps.min(axis=1) < 0.3)
    for quarter in (1, 2, 3):
        c, s = math.cos(quarter * math.pi / 2), math.sin(quarter * math.pi / 2)
        assert not matches(posts @ np.array([[c, s], [-s, c]]))
    for mirror in ([1, -1], [-1, 1], None):
        flipped = posts[:, ::-1] if mirror is None else posts * mirror
        assert not matches(flipped)


def test_clutter_world_has_walls_corners_and_0_3_m_distractors_near_posts():
    config = load_world(default_world_path().parent / 'clutter.yaml')
    world = config.world
    assert world.posts == World().posts
    assert len(world.walls) >= 4
    cylinders = np.array(world.cylinders)
    near = np.min(np.linalg.norm(cylinders[:, None, :2] - world.post_array[None], axis=2),
                  axis=1)
    big = cylinders[:, 2] == 0.3
    assert np.sum(big) >= 3 and np.all(near[big] < 0.7)
    # Corners: some walls share an end point at a right angle.
    walls = np.array(world.walls)
    corners = sum(np.allclose(a[2:], b[:2]) and abs(np.dot(a[2:] - a[:2], b[2:] - b[:2])) < 1e-12
                  for a in walls for b in walls)
    assert corners >= 4


def test_angles_are_degrees_in_the_file(tmp_path):
    path = tmp_path / 'w.yaml'
    path.write_text('initial_pose: {x: 1.0, y: 0.5, yaw_deg: -45}\n'
                    'lidar: {angle_min_deg: -90, angle_max_deg: 90, num_beams: 181}\n'
                    'faults:\n'
                    '  kicks: [{time: 3.0, dx: 0.2, dyaw_deg: 10}]\n'
                    '  encoder_glitches: [{time: 1.0, wheel: 2, offset: 1000}]\n'
                    '  scan_dropouts: [[1.0, 2.0]]\n'
                    'posts: {diameter: 0.12, positions: [[1, 2], [3, 4, 0.2]]}\n'
                    'walls: [[0, 0, 1, 1]]\n')
    config = load_world(path)
    assert config.initial_pose == pytest.approx((1.0, 0.5, -math.pi / 4.0))
    assert config.lidar.angle_min == pytest.approx(-math.pi / 2.0)
    assert config.lidar.angle_increment == pytest.approx(math.radians(1.0))
    assert config.faults.kicks == (Kick(time=3.0, dx=0.2, dy=0.0, dyaw=math.radians(10.0)),)
    assert config.faults.encoder_glitches == (EncoderGlitch(1.0, 2, 1000, False),)
    assert config.faults.scan_dropouts == ((1.0, 2.0),)
    assert config.world.posts == ((1.0, 2.0), (3.0, 4.0))
    assert config.world.post_diameters == (0.12, 0.2)
    assert config.world.walls == ((0.0, 0.0, 1.0, 1.0),)
    assert config.motors == SimConfig().motors   # unspecified sections keep their defaults


def test_empty_file_is_all_defaults(tmp_path):
    path = tmp_path / 'empty.yaml'
    path.write_text('# nothing\n')
    assert load_world(path) == SimConfig()


@pytest.mark.parametrize('text, key', [
    ('lidar: {beams: 683}\n', 'lidar.beams'),                          # typo: unknown key
    ('colour: red\n', 'colour'),                                        # unknown top level
    ('faults: {kicks: [{time: 1, dz: 0.1}]}\n', 'faults.kicks[0].dz'),  # unknown nested key
    ('posts: {diameter: -0.1, positions: [[1, 2]]}\n', 'posts.diameter'),
    ('posts: {positions: [[1, 2, -0.1]]}\n', 'posts.positions[0]'),
    ('cylinders: [[1, 2, -0.3]]\n', 'cylinders[0]'),
    ('posts: {positions: [[1, 2, 3, 4]]}\n', 'posts.positions[0]'),      # wrong shape
    ('posts: {positions: [1, 2]}\n', 'posts.positions[0]'),
    ('walls: [[0, 0, 1]]\n', 'walls'),
    ('walls: [[1, 1, 1, 1]]\n', 'walls[0]'),                            # zero length
    ('cylinders: {x: 1}\n', 'cylinders'),
    ('lidar: {num_beams: 683.5}\n', 'lidar.num_beams'),
    ('lidar: {range_max: yes}\n', 'lidar.range_max'),                    # YAML bool
    ('lidar: {angle_min_deg: fast}\n', 'lidar.angle_min_deg'),
    ('motors: {max_speed: -10.4}\n', 'motors.max_speed'),
    ('platform: {wheel_radius: 0}\n', 'platform.wheel_radius'),
    ('slip: {sigma_x: -0.009}\n', 'slip.sigma_x'),
    ('physics_rate: 150\n', 'physics_rate'),                            # not a multiple of 20 Hz
    ('seed: -1\n', 'seed'),
    ('initial_pose: {x: 1, yaw: 90}\n', 'initial_pose.yaw'),
    ('initial_pose: {x: 1, y: 2}\n', 'initial_pose'),                   # missing yaw_deg
    ('initial_pose: {x: 1, y: .nan, yaw_deg: 0}\n', 'initial_pose.y'),
    ('faults: {nan_fraction: 1.5}\n', 'faults.nan_fraction'),
    ('faults: {scan_dropouts: [[2, 1]]}\n', 'faults.scan_dropouts[0]'),
    ('faults: {encoder_glitches: [{time: 1, wheel: 4, offset: 10}]}\n',
     'faults.encoder_glitches[0].wheel'),
    ('faults: {kicks: [{dx: 0.1}]}\n', 'faults.kicks[0]'),               # missing time
    ('faults: {spurious_fraction: 0.1, spurious_max_range: 9}\n', 'faults.spurious_max_range'),
    ('motors: 3\n', 'motors'),
    ('- a\n- b\n', '(top level)'),
])
def test_bad_world_files_name_the_file_and_the_key(tmp_path, text, key):
    path = tmp_path / 'bad_world.yaml'
    path.write_text(text)
    with pytest.raises(ConfigError) as error:
        load_world(path)
    message = str(error.value)
    assert message.startswith(f'{path}: {key}'), message
    assert '\n' not in message


def test_missing_file_and_bad_yaml(tmp_path):
    missing = tmp_path / 'nope.yaml'
    with pytest.raises(ConfigError, match=f'{missing}: cannot read world file'):
        load_world(missing)
    broken = tmp_path / 'broken.yaml'
    broken.write_text('lidar: {num_beams: 683\nposts: [\n')
    with pytest.raises(ConfigError, match=f'{broken}: invalid YAML at line'):
        load_world(broken)


def test_config_from_dict_and_direct_construction_errors():
    assert config_from_dict({}) == SimConfig()
    with pytest.raises(ConfigError, match='^lidar.nope'):
        config_from_dict({'lidar': {'nope': 1}})
    with pytest.raises(ConfigError, match='post_diameters'):
        World(posts=((0.0, 0.0),), post_diameters=(0.1, 0.1))
    with pytest.raises(ConfigError, match='physics_rate'):
        SimConfig(physics_rate=210.0)
    with pytest.raises(ConfigError, match='lidar'):
        SimConfig(lidar='fast')
    # A pose given with yaw outside (-pi, pi] is normalised; arrays become tuples.
    config = SimConfig(initial_pose=np.array([0.0, 0.0, 3.0 * math.pi / 2.0]),
                       world=World(posts=np.array([[1.0, 2.0]])))
    assert config.initial_pose[2] == pytest.approx(-math.pi / 2.0)
    assert config.world.posts == ((1.0, 2.0),)
    assert LidarConfig() == SimConfig().lidar
