"""Names in a namespace (nodelogic.names): which topics are relative, namespaces and frame
prefixes checked with a reason, and every node table's frame_prefix."""
import pytest

from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.nodelogic import detector, ekf, follower, names, odometry, sim
from modelo_omnidireccional.nodelogic.params import defaults


def test_topics_are_relative_but_the_graph_wide_ones():
    assert names.relative('/robot/odometry') == 'robot/odometry'
    assert names.relative('/posts') == 'posts'
    for topic in ('/tf', '/tf_static', '/clock', '/lockstep/ack', '/lockstep/instant'):
        assert names.relative(topic) == topic
    # At the root a relative name is the course's name again; in /r2 it moves.
    assert names.in_namespace('/robot/odometry', '/') == '/robot/odometry'
    assert names.in_namespace('/robot/odometry', '/r2') == '/r2/robot/odometry'
    assert names.in_namespace('/tf', '/r2') == '/tf'


@pytest.mark.parametrize('text, ns', [('', '/'), ('/', '/'), ('r2', '/r2'), ('/r2', '/r2'),
                                      (' fleet/r_2 ', '/fleet/r_2'), ('_a', '/_a')])
def test_namespaces_are_written_as_ros_writes_them(text, ns):
    assert names.namespace(text) == ns


@pytest.mark.parametrize('text', ['2r', 'r2/', '//r2', 'r 2', 'r-2', 'fleet//r2', 'r2/3'])
def test_namespaces_rcl_would_refuse_are_refused_with_the_reason(text):
    with pytest.raises(ConfigError, match='namespace must be names of letters') as error:
        names.namespace(text)
    assert repr(text) in str(error.value)


def test_a_namespace_gives_its_frame_prefix():
    assert names.frame_prefix_for('/') == ''
    assert names.frame_prefix_for('r2') == 'r2/'
    assert names.frame_prefix_for('/fleet/r2') == 'fleet/r2/'


@pytest.mark.parametrize('prefix', ['', 'r2/', 'fleet/r2/', '_x/'])
def test_valid_frame_prefixes(prefix):
    assert names.check_frame_prefix(prefix) == prefix


@pytest.mark.parametrize('prefix, words', [('r2', "end with '/'"), ('/r2/', "end with '/'"),
                                           ('r 2/', 'letters, digits'), ('2r/', 'letters'),
                                           ('r2//', 'letters'), ('/', "end with '/'")])
def test_invalid_frame_prefixes_are_refused_with_the_reason(prefix, words):
    with pytest.raises(ConfigError, match='frame_prefix') as error:
        names.check_frame_prefix(prefix)
    assert words in str(error.value) and repr(prefix) in str(error.value)


def test_node_names_resolve_in_a_namespace():
    assert names.resolve_node('omni_odometry') == '/omni_odometry'
    assert names.resolve_node('omni_odometry', '/r2') == '/r2/omni_odometry'
    assert names.resolve_node('/omni_odometry', '/r2') == '/omni_odometry'


# Each node table's frames (config field -> default frame), map shared by every robot.
FRAMES = {
    sim: {'map_frame': 'map', 'odom_frame': 'odom', 'base_frame': 'base_link',
          'ground_truth_frame': 'base_link_gt', 'laser_frame': 'front_laser'},
    odometry: {'odom_frame': 'odom', 'base_frame': 'base_link'},
    detector: {'base_frame': 'base_link'},
    ekf: {'map_frame': 'map', 'odom_frame': 'odom', 'base_frame': 'base_link',
          'ekf_frame': 'base_link_ekf'},
    follower: {'map_frame': 'map', 'base_frame': 'base_link', 'ekf_frame': 'base_link_ekf'},
}


def frames_of(module, config) -> dict:
    if module is sim:
        return dict(config.frames)
    return {name: getattr(config, name) for name in FRAMES[module]}


@pytest.mark.parametrize('module', list(FRAMES), ids=lambda m: m.NODE_NAME)
def test_every_node_that_names_frames_prefixes_them_all_but_map(module):
    spec = next(p for p in module.PARAMS if p.name == 'frame_prefix')
    assert spec.default == '' and spec.read_only
    assert frames_of(module, module.build_config(defaults(module.PARAMS))) == FRAMES[module]
    prefixed = module.build_config({**defaults(module.PARAMS), 'frame_prefix': 'r2/'})
    assert frames_of(module, prefixed) == {
        name: frame if name == 'map_frame' else 'r2/' + frame
        for name, frame in FRAMES[module].items()}


@pytest.mark.parametrize('module', list(FRAMES), ids=lambda m: m.NODE_NAME)
def test_every_node_refuses_an_invalid_frame_prefix(module):
    for bad in ('r2', '/r2/'):
        with pytest.raises(ConfigError, match='frame_prefix must be empty or end with'):
            module.build_config({**defaults(module.PARAMS), 'frame_prefix': bad})
