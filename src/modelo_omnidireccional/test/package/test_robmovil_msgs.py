"""Our robmovil_msgs is a drop-in for the course's: its six messages with the course's exact
field names and types, and so (Jazzy matches endpoints by it) the same RIHS01 type hashes,
computed here from the course's definitions with the rosidl tool chain that built ours."""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[4]
MSG_DIR = REPO / 'src' / 'robmovil_msgs' / 'msg'
PLATFORM_NOTES = REPO.parent / 'shared' / 'notes' / 'platform.md'
PACKAGE = 'robmovil_msgs'

# The course's robmovil_msgs, every message, fields only ((type, name), in order), as the course
# workspace defines them (shared/notes/platform.md has the same list, when it is at hand).
COURSE = {
    'EncoderTicks': (('std_msgs/Header', 'header'), ('std_msgs/Int32', 'ticks_left'),
                     ('std_msgs/Int32', 'ticks_right')),
    'Landmark': (('float32', 'range'), ('float32', 'bearing')),
    'LandmarkArray': (('std_msgs/Header', 'header'), ('robmovil_msgs/Landmark[]', 'landmarks')),
    'MultiEncoderTicks': (('std_msgs/Header', 'header'), ('int32[]', 'ticks')),
    'Trajectory': (('std_msgs/Header', 'header'),
                   ('robmovil_msgs/TrajectoryPoint[]', 'points')),
    'TrajectoryPoint': (('geometry_msgs/Transform', 'transform'),
                        ('geometry_msgs/Twist', 'velocity'),
                        ('geometry_msgs/Twist', 'acceleration'),
                        ('builtin_interfaces/Duration', 'time_from_start')),
}
# Ours beyond the course's (the simulator's lock-step protocol).
OURS = {'LockstepAck'}


def fields_of(name: str, text: str) -> tuple[tuple[str, str], ...]:
    from rosidl_adapter.parser import parse_message_string
    spec = parse_message_string(PACKAGE, name, text)
    return tuple((str(field.type), field.name) for field in spec.fields)


def msg_text(fields) -> str:
    return ''.join(f'{type_} {field}\n' for type_, field in fields)


def prefixes() -> list[str]:
    ament = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return ament + [sys.prefix]


def share_of(package: str) -> Path:
    """share/<package> of an installed package (the workspace's, or the registry's wheels')."""
    for prefix in prefixes():
        path = Path(prefix) / 'share' / package
        if (path / 'package.xml').is_file():
            return path
    raise AssertionError(f'{package} is not installed (was the workspace built?)')


def test_the_package_has_the_course_messages_and_ours_only():
    assert {p.stem for p in MSG_DIR.glob('*.msg')} == set(COURSE) | OURS
    cmake = (MSG_DIR.parent / 'CMakeLists.txt').read_text()
    listed = set(re.findall(r'"msg/(\w+)\.msg"', cmake))
    assert listed == set(COURSE) | OURS


@pytest.mark.parametrize('name', sorted(COURSE))
def test_each_course_message_has_the_course_fields(name):
    assert fields_of(name, (MSG_DIR / f'{name}.msg').read_text()) == COURSE[name]


def test_the_built_messages_have_the_course_fields():
    """What the build generated (the type description it hashed), field by field."""
    share = share_of(PACKAGE)
    for name, fields in COURSE.items():
        built = json.loads((share / 'msg' / f'{name}.json').read_text())
        description = built['type_description_msg']['type_description']
        assert description['type_name'] == f'{PACKAGE}/msg/{name}'
        assert [f['name'] for f in description['fields']] == [n for _, n in fields], name


def expected_type_hashes(tmp_path: Path, definitions=COURSE) -> dict[str, str]:
    """The RIHS01 hash of each course message, from the course's definitions: .msg -> .idl
    (rosidl_adapter) -> type description and hash (rosidl_generator_type_description), against
    the installed std_msgs, geometry_msgs and builtin_interfaces, as a colcon build does."""
    from rosidl_adapter.msg import convert_msg_to_idl
    from rosidl_generator_type_description import generate_type_hash
    package_dir = tmp_path / 'course' / PACKAGE
    (package_dir / 'msg').mkdir(parents=True)
    idl_tuples = []
    for name, fields in definitions.items():
        (package_dir / 'msg' / f'{name}.msg').write_text(msg_text(fields))
        idl = convert_msg_to_idl(package_dir, PACKAGE, Path('msg') / f'{name}.msg',
                                 tmp_path / 'idl')
        idl_tuples.append(f'{tmp_path / "idl"}:{idl.relative_to(tmp_path / "idl")}')
    arguments = tmp_path / 'type_description_args.json'
    arguments.write_text(json.dumps({
        'package_name': PACKAGE, 'output_dir': str(tmp_path / 'out'), 'idl_tuples': idl_tuples,
        'include_paths': [f'{dep}:{share_of(dep)}'
                          for dep in ('std_msgs', 'geometry_msgs', 'builtin_interfaces')]}))
    hashes = {}
    for path in generate_type_hash(str(arguments)):
        content = json.loads(Path(path).read_text())
        top = content['type_hashes'][0]
        hashes[top['type_name'].rsplit('/', 1)[1]] = top['hash_string']
    return hashes


def test_our_type_hashes_are_those_of_the_course_definitions(tmp_path):
    expected = expected_type_hashes(tmp_path)
    assert set(expected) == set(COURSE)
    share = share_of(PACKAGE)
    for name in COURSE:
        built = json.loads((share / 'msg' / f'{name}.json').read_text())['type_hashes'][0]
        assert built['type_name'] == f'{PACKAGE}/msg/{name}'
        assert built['hash_string'] == expected[name], name
        assert expected[name].startswith('RIHS01_')


def test_the_hash_follows_the_fields(tmp_path):
    """The comparison above can fail: one renamed field gives another hash."""
    renamed = {**COURSE, 'Landmark': (('float32', 'range'), ('float32', 'angle'))}
    changed = expected_type_hashes(tmp_path, renamed)
    built = json.loads((share_of(PACKAGE) / 'msg' / 'Landmark.json').read_text())
    assert changed['Landmark'] != built['type_hashes'][0]['hash_string']
    # LandmarkArray refers to Landmark: its hash changes with it.
    built_array = json.loads((share_of(PACKAGE) / 'msg' / 'LandmarkArray.json').read_text())
    assert changed['LandmarkArray'] != built_array['type_hashes'][0]['hash_string']


@pytest.mark.ros
def test_rclpy_announces_the_built_hashes(ros_domain_id):
    """The hash a publisher of ours announces in discovery, which Jazzy compares with the
    other side's, is the one the build wrote."""
    import importlib

    import rclpy
    from rclpy.context import Context
    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    try:
        node = rclpy.create_node('robmovil_msgs_hash_probe', context=context)
        module = importlib.import_module(f'{PACKAGE}.msg')
        for name in COURSE:
            topic = f'/robmovil_msgs_hash_probe/{name.lower()}'
            node.create_publisher(getattr(module, name), topic, 1)
            (info,) = node.get_publishers_info_by_topic(topic)
            built = json.loads((share_of(PACKAGE) / 'msg' / f'{name}.json').read_text())
            assert str(info.topic_type_hash) == built['type_hashes'][0]['hash_string'], name
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def parse_platform_notes(text: str) -> dict[str, tuple[tuple[str, str], ...]]:
    """The bullet list of the notes' section on the course's robmovil_msgs."""
    section = text.split("## The course's `robmovil_msgs` package", 1)[1].split('\n## ', 1)[0]
    bullets = re.split(r'\n- ', '\n' + section.split('\n- ', 1)[1])
    messages = {}
    for bullet in filter(None, (b.strip() for b in bullets)):
        match = re.match(r'`(\w+)`:\s*(.*)', ' '.join(bullet.split()), re.S)
        assert match, bullet
        fields = re.findall(r'`([^`]+)`', match.group(2))
        messages[match.group(1)] = tuple(tuple(f.split()) for f in fields)
    return messages


def test_the_definitions_here_are_those_of_the_platform_notes():
    if not PLATFORM_NOTES.is_file():
        pytest.skip(f'{PLATFORM_NOTES} is not at hand: the definitions above stand alone')
    assert parse_platform_notes(PLATFORM_NOTES.read_text()) == COURSE
