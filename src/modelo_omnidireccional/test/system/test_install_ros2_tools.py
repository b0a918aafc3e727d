"""tools/install_ros2_tools.sh refuses, in one line and before installing or building anything,
a source directory it cannot build the Jazzy tools from. (Building them needs their sources,
which the repository never holds: that part is checked where they are at hand, by the real
`ros2 launch` tests of test_launch.py.)"""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.system

REPO = Path(__file__).resolve().parents[4]
SCRIPT = REPO / 'tools' / 'install_ros2_tools.sh'
TOOLS = REPO / '.ros2-tools'
# The packages it builds, each with a version of its Jazzy series.
JAZZY = {'launch': '3.4.3', 'launch_xml': '3.4.3', 'launch_yaml': '3.4.3',
         'launch_ros': '0.26.6', 'ros2launch': '0.26.6', 'ros2cli': '0.32.2',
         'ros2pkg': '0.32.2', 'ros2run': '0.32.2', 'ros2service': '0.32.2',
         'ros2param': '0.32.2', 'ros2topic': '0.32.2', 'ros2node': '0.32.2',
         'rosidl_runtime_py': '0.13.1', 'composition_interfaces': '2.0.2'}


def fake_sources(root: Path, versions: dict[str, str], where=lambda name: name) -> Path:
    for name, version in versions.items():
        folder = root / where(name)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / 'package.xml').write_text(
            f'<package format="3">\n  <name>{name}</name>\n  <version>{version}</version>\n'
            '</package>\n')
    return root


def run(*args: str, env=None) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k != 'ROS_DISTRO'}
    return subprocess.run(['bash', str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=60, env={**environment, **(env or {})})


def refused(result: subprocess.CompletedProcess, words: str) -> bool:
    lines = result.stderr.splitlines()
    return (result.returncode == 1 and len(lines) == 1 and words in lines[0]
            and lines[0].startswith('install_ros2_tools: error: ') and not result.stdout)


@pytest.fixture
def untouched():
    """What a refusal must leave as it was: the built tools, if any."""
    before = sorted(p.name for p in TOOLS.iterdir()) if TOOLS.is_dir() else None
    yield
    assert (sorted(p.name for p in TOOLS.iterdir()) if TOOLS.is_dir() else None) == before


def test_refuses_no_directory(untouched, tmp_path):
    assert refused(run(), 'usage: tools/install_ros2_tools.sh SRC_DIR')
    assert refused(run(''), 'usage')
    assert refused(run(str(tmp_path / 'none')), 'is not a directory')


def test_names_every_package_it_cannot_find(untouched, tmp_path):
    partial = {k: v for k, v in JAZZY.items() if k not in ('ros2param', 'rosidl_runtime_py')}
    result = run(str(fake_sources(tmp_path, partial)))
    assert refused(result, 'not found in'), result.stderr
    assert f'not found in {tmp_path}: ros2param rosidl_runtime_py (it needs the Jazzy ' \
        'sources of launch, launch_ros, ros2cli, rosidl_runtime_py and rcl_interfaces)' \
        in result.stderr


def test_refuses_sources_of_another_distribution(untouched, tmp_path):
    result = run(str(fake_sources(tmp_path, {**JAZZY, 'ros2cli': '0.40.1'},
                                  where=lambda name: f'repos/x/{name}')))
    assert refused(result, "ros2cli in "), result.stderr
    assert "is version 0.40.1, not Jazzy's 0.32.x (check out the jazzy branch)" in result.stderr


def test_refuses_two_packages_of_one_name(untouched, tmp_path):
    fake_sources(tmp_path / 'a', JAZZY)
    fake_sources(tmp_path / 'b', {'launch_ros': '0.26.6'})
    assert refused(run(str(tmp_path)), 'two packages named launch_ros')


def test_has_nothing_to_do_on_a_full_install(untouched, tmp_path):
    result = run(str(fake_sources(tmp_path, JAZZY)), env={'ROS_DISTRO': 'jazzy'})
    assert refused(result, 'ROS_DISTRO=jazzy is sourced'), result.stderr
