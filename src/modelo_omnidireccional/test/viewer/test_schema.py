"""The ros2msg schema text, built as foxglove_bridge builds it (no DDS)."""
import pytest

from modelo_omnidireccional.viewer.schema import (DELIMITER, DefinitionNotFound, build_schema,
                                                  dependencies, ros2msg_schema)

TEXTS = {
    ('pkg', 'Scan'): '# one scan\nstd_msgs/Header header\nfloat32[] ranges\nBeam[<=4] beams\n',
    ('pkg', 'Beam'): 'uint8 KIND=1  # a constant\ngeometry_msgs/Point point\nstd_msgs/Header h\n',
    ('std_msgs', 'Header'): 'builtin_interfaces/Time stamp\nstring frame_id\n',
    ('builtin_interfaces', 'Time'): 'int32 sec\nuint32 nanosec\n',
    ('geometry_msgs', 'Point'): 'float64 x\nfloat64 y\nfloat64 z\n',
}


def source(package, name):
    try:
        return TEXTS[(package, name)]
    except KeyError:
        raise DefinitionNotFound(f'{package}/{name}') from None


def section(name):
    return f'\n{DELIMITER}\nMSG: {name}\n'


def test_dependencies_are_qualified_sorted_and_skip_primitives_and_comments():
    assert dependencies(TEXTS[('pkg', 'Scan')], 'pkg') == ['pkg/Beam', 'std_msgs/Header']
    assert dependencies('# geometry_msgs/Pose is not a field\nint8 a\n', 'pkg') == []


def test_each_type_once_depth_first_in_sorted_order():
    text = build_schema('pkg/msg/Scan', source)
    expected = (TEXTS[('pkg', 'Scan')]
                + section('pkg/Beam') + TEXTS[('pkg', 'Beam')]
                + section('geometry_msgs/Point') + TEXTS[('geometry_msgs', 'Point')]
                + section('std_msgs/Header') + TEXTS[('std_msgs', 'Header')]
                + section('builtin_interfaces/Time') + TEXTS[('builtin_interfaces', 'Time')])
    assert text == expected
    assert text.count('MSG: std_msgs/Header') == 1


def test_type_names_with_and_without_msg_part_resolve_alike():
    assert build_schema('pkg/Scan', source) == build_schema('pkg/msg/Scan', source)


@pytest.mark.parametrize('name', ['pkg/srv/Trigger', 'not a type', 'pkg/msg/Missing'])
def test_services_bad_names_and_missing_files_have_no_schema(name):
    with pytest.raises(DefinitionNotFound):
        build_schema(name, source)


def test_an_installed_type_starts_with_its_own_msg_file_and_carries_its_dependencies():
    text = ros2msg_schema('nav_msgs/msg/Odometry')
    assert text.lstrip().startswith('#')          # the file as installed, comments included
    names = [line[5:] for line in text.splitlines() if line.startswith('MSG: ')]
    assert names[0] == 'geometry_msgs/PoseWithCovariance'
    assert len(names) == len(set(names))
    assert {'std_msgs/Header', 'builtin_interfaces/Time', 'geometry_msgs/Vector3'} <= set(names)


def test_the_project_interfaces_are_found_in_the_workspace():
    text = ros2msg_schema('robmovil_msgs/msg/LandmarkArray')
    assert section('robmovil_msgs/Landmark') in text
