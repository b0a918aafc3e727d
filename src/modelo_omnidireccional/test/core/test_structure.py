"""The structure's rules, checked on the source: each layer imports only what it may, and the
parameters files are the node tables' defaults."""
import ast
from pathlib import Path

import pytest

from modelo_omnidireccional.nodelogic.__main__ import rendered

PACKAGE = Path(__file__).resolve().parents[2] / 'modelo_omnidireccional'
CONFIG = Path(__file__).resolve().parents[2] / 'config'
ROS_MODULES = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'geometry_msgs',
               'nav_msgs', 'sensor_msgs', 'tf2_msgs', 'robmovil_msgs', 'rosgraph_msgs',
               'visualization_msgs', 'diagnostic_msgs', 'std_srvs')


def imports_of(path: Path) -> list[str]:
    """Absolute names of every module `path` imports (relative imports resolved)."""
    module = path.relative_to(PACKAGE.parent).with_suffix('')
    parts = list(module.parts)
    if parts[-1] == '__init__':
        parts = parts[:-1]
    else:
        parts = parts[:-1]    # the package a relative import starts from
    names = []
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                prefix = parts[:len(parts) - node.level + 1]
                base = '.'.join(prefix + ([base] if base else []))
            names.append(base)
            names += [f'{base}.{alias.name}' for alias in node.names]
    return names


def files(folder: str):
    return sorted((PACKAGE / folder).rglob('*.py'))


@pytest.mark.parametrize('folder', ['core', 'sim'])
def test_the_core_and_the_simulator_import_no_ros_and_no_node_logic(folder):
    for path in files(folder):
        for name in imports_of(path):
            assert name.split('.')[0] not in ROS_MODULES, (path, name)
            assert not name.startswith('modelo_omnidireccional.nodelogic'), (path, name)
            assert not name.startswith('modelo_omnidireccional.ros'), (path, name)


def test_the_node_logic_imports_no_rclpy_and_no_message_package():
    for path in files('nodelogic'):
        for name in imports_of(path):
            assert name.split('.')[0] not in ROS_MODULES, (path, name)


def test_nothing_outside_cli_imports_cli():
    for path in sorted(PACKAGE.rglob('*.py')):
        if 'cli' in path.relative_to(PACKAGE).parts:
            continue
        for name in imports_of(path):
            assert not name.startswith('modelo_omnidireccional.cli'), (path, name)


# The package's layers, lowest first: each imports only layers before it (and nothing imports
# nodes/, the executables), as the package docstring says.
LAYERS = ('core', 'sim', 'nodelogic', 'ros', 'nodes', 'launching', 'offline', 'viewer',
          'experiments', 'bench', 'cli')


def test_each_layer_imports_only_the_layers_below_it():
    assert {p.name.removesuffix('.py') for p in PACKAGE.iterdir()
            if p.name != '__init__.py' and (p.suffix == '.py' or p.is_dir())
            and p.name != '__pycache__'} == set(LAYERS)
    for path in sorted(PACKAGE.rglob('*.py')):
        own = path.relative_to(PACKAGE).parts[0].removesuffix('.py')
        if own == '__init__':
            continue
        for name in imports_of(path):
            parts = name.split('.')
            if parts[0] != 'modelo_omnidireccional' or len(parts) < 2 or parts[1] == own:
                continue
            assert parts[1] in LAYERS[:LAYERS.index(own)] and parts[1] != 'nodes', (path, name)


def test_the_replay_imports_no_node_module():
    for name in imports_of(PACKAGE / 'offline' / 'replay.py'):
        assert not name.startswith('modelo_omnidireccional.nodes'), name


def test_the_parameters_files_are_the_tables_defaults():
    for name, text in rendered().items():
        assert (CONFIG / name).read_text(encoding='utf-8') == text, \
            f'config/{name} differs from its table: ./omni exec python -m ' \
            'modelo_omnidireccional.nodelogic'
