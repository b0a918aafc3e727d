"""Every ROS package the code imports is declared in package.xml, and every other library it
imports is declared where the project declares such libraries: read from the source (every
import statement, at any depth, of the package's modules, its launch file and its tests)."""
from __future__ import annotations

import ast
import importlib.metadata
import os
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[2]
PACKAGE = PACKAGE_DIR.name
REPO = PACKAGE_DIR.parents[1]
# ROS packages the code imports that have no wheel, so that this environment may lack them
# (no share/<name>/package.xml to recognise them by): the launch file's.
ROS_WITHOUT_WHEELS = {'launch', 'launch_ros'}
# The layers the nodes run (README, "Architecture") and the launch file: what they import
# beyond ROS must have a rosdep key in package.xml, so that rosdep installs it on a full ROS 2
# install.
NODE_RUNTIME = ('core', 'sim', 'nodelogic', 'ros', 'nodes', 'launching.py')
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'yaml': 'python3-yaml'}
# Imported there, but only by code a node never runs (in a function): library -> where, why.
NOT_RUN_BY_NODES = {
    'rosbags': "nodelogic/messages.py's rosbags message factory, for replay and the pipeline",
}
# Libraries of the optional extras that may be absent here: import name -> distribution.
OPTIONAL = {'rerun': 'rerun-sdk'}
REQUIREMENTS = ('project.in', 'rerun.in')


def imports(paths) -> dict[str, set[str]]:
    """Top-level module name -> the files that import it (absolute imports only)."""
    found: dict[str, set[str]] = {}
    for path in paths:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            else:
                continue
            for name in names:
                found.setdefault(name.split('.')[0], set()).add(
                    str(path.relative_to(PACKAGE_DIR)))
    return found


def third_party(found: dict[str, set[str]]) -> dict[str, set[str]]:
    return {name: files for name, files in found.items()
            if name not in sys.stdlib_module_names and name not in (PACKAGE, '__future__')}


def package_modules() -> list[Path]:
    return sorted((PACKAGE_DIR / PACKAGE).rglob('*.py')) + sorted(
        (PACKAGE_DIR / 'launch').glob('*.py'))


def the_tests_sources() -> list[Path]:
    return sorted((PACKAGE_DIR / 'test').rglob('*.py'))


def prefixes() -> list[str]:
    """Where ROS packages are installed: the ament index's prefixes and the Python prefix (the
    registry's wheels install share/<name>/package.xml there)."""
    ament = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return ament + [sys.prefix]


def is_ros_package(name: str) -> bool:
    return name in ROS_WITHOUT_WHEELS or any(
        os.path.isfile(os.path.join(prefix, 'share', name, 'package.xml'))
        for prefix in prefixes())


def declared(*tags: str) -> set[str]:
    root = ET.parse(PACKAGE_DIR / 'package.xml').getroot()
    return {element.text.strip() for tag in tags for element in root.findall(tag)}


RUN = ('depend', 'exec_depend')


def requirement_names() -> set[str]:
    names = set()
    for name in REQUIREMENTS:
        for line in (REPO / 'requirements' / name).read_text().splitlines():
            match = re.match(r'\s*([A-Za-z0-9][A-Za-z0-9_.\-]*)', line.split('#')[0])
            if match:
                names.add(normalise(match.group(1)))
    return names


def normalise(distribution: str) -> str:
    return re.sub(r'[-_.]+', '-', distribution).lower()


def distributions_of(module: str) -> set[str]:
    if module in OPTIONAL:
        return {normalise(OPTIONAL[module])}
    return {normalise(d) for d in importlib.metadata.packages_distributions().get(module, ())}


def test_every_ros_package_the_package_imports_is_a_run_dependency():
    ros = {name: files for name, files in third_party(imports(package_modules())).items()
           if is_ros_package(name)}
    assert {'rclpy', 'std_msgs', 'robmovil_msgs', 'launch', 'launch_ros'} <= set(ros)
    missing = {name: sorted(files) for name, files in ros.items() if name not in declared(*RUN)}
    assert not missing, f'add <exec_depend> to package.xml for: {missing}'


def test_every_ros_package_the_tests_import_is_declared():
    ros = {name: files for name, files in third_party(imports(the_tests_sources())).items()
           if is_ros_package(name)}
    missing = {name: sorted(files) for name, files in ros.items()
               if name not in declared(*RUN, 'test_depend')}
    assert not missing, f'add <test_depend> to package.xml for: {missing}'


def test_a_package_with_a_launch_file_runs_with_ros2_launch():
    assert list((PACKAGE_DIR / 'launch').glob('*.launch.py'))
    assert 'ros2launch' in declared(*RUN)


def test_every_other_library_the_package_imports_is_a_requirement():
    """Not a ROS package: a Python library from requirements/*.in (the lock's inputs)."""
    other = {name: files for name, files in third_party(imports(package_modules())).items()
             if not is_ros_package(name)}
    assert {'numpy', 'yaml'} <= set(other)
    wanted = requirement_names()
    unknown = {name: sorted(files) for name, files in other.items()
               if not distributions_of(name) & wanted}
    assert not unknown, ('neither a ROS package nor in requirements/'
                         f'{{{",".join(REQUIREMENTS)}}}: {unknown}')


def test_what_the_nodes_import_beyond_ros_has_a_rosdep_key():
    runtime = [p for p in sorted((PACKAGE_DIR / PACKAGE).rglob('*.py'))
               if p.relative_to(PACKAGE_DIR / PACKAGE).parts[0] in NODE_RUNTIME] + sorted(
        (PACKAGE_DIR / 'launch').glob('*.py'))
    found = third_party(imports(runtime))
    for name in NOT_RUN_BY_NODES:     # still imported where the table says, and only there
        assert found.pop(name, None) == {'modelo_omnidireccional/nodelogic/messages.py'}, name
    other = {name for name in found if not is_ros_package(name)}
    assert other, 'the nodes import numpy'
    unmapped = other - set(ROSDEP_KEYS)
    assert not unmapped, f'give these a rosdep key in ROSDEP_KEYS and package.xml: {unmapped}'
    missing = {ROSDEP_KEYS[name] for name in other} - declared(*RUN)
    assert not missing, f'add <exec_depend> to package.xml for: {sorted(missing)}'
    # setup.py installs the same for pip (install_requires), as declared today.
    setup = (PACKAGE_DIR / 'setup.py').read_text()
    assert "install_requires=['setuptools', 'numpy', 'pyyaml']" in setup


def test_the_package_xml_names_each_dependency_once():
    root = ET.parse(PACKAGE_DIR / 'package.xml').getroot()
    names = [e.text.strip() for tag in (*RUN, 'test_depend', 'build_depend')
             for e in root.findall(tag)]
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)
