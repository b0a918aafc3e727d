"""The `ros2msg` schema of a message type, built as foxglove_bridge builds it, so Foxglove's
panels parse our channels exactly as they parse the bridge's (no rclpy here).

foxglove_bridge (message_definition_cache.cpp): the type's `.msg` text as installed, comments
included, then for every type it refers to (depth first, in sorted order, each once in the whole
text) a line of 80 '=', 'MSG: ' and the name as written in the .msg (a bare `Landmark` becomes
`robmovil_msgs/Landmark`), and that type's own text.
"""
from __future__ import annotations

import functools
import importlib.util
import os
import re
import sys
from pathlib import Path
from typing import Callable, Iterable

from ..core.errors import OmniError

DELIMITER = '=' * 80
# The bridge's own patterns: a type name, and the type of each field of a .msg.
_TYPE_RE = re.compile(r'^([a-zA-Z0-9_]+)/(?:(msg|srv|action)/)?([a-zA-Z0-9_]+)$')
_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
PRIMITIVES = frozenset({'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
                        'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'})

# (package, type name) -> .msg text
MsgSource = Callable[[str, str], str]


class DefinitionNotFound(OmniError, LookupError):
    """No .msg file for a type (an .idl-only or service type): it is relayed without a schema."""


def split_type(name: str) -> tuple[str, str]:
    """'pkg/msg/Name' or 'pkg/Name' -> (pkg, Name); services and actions are not messages."""
    match = _TYPE_RE.match(name)
    if not match:
        raise DefinitionNotFound(f'{name!r} is not a message type name')
    if match.group(2) not in (None, 'msg'):
        raise DefinitionNotFound(f'{name}: only messages have a ros2msg schema')
    return match.group(1), match.group(3)


def dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text, qualified, in the bridge's (byte) order."""
    found = set()
    for match in _FIELD_TYPE_RE.finditer(text):
        name = match.group(1)
        if name not in PRIMITIVES:
            found.add(name if '/' in name else f'{package}/{name}')
    return sorted(found)


def build_schema(root: str, source: MsgSource) -> str:
    """The schema text of `root` (e.g. 'sensor_msgs/msg/LaserScan'), reading each .msg text
    from `source`."""
    seen: set[str] = set()

    def text_of(name: str) -> str:
        package, type_name = split_type(name)
        text = source(package, type_name)
        for dep in dependencies(text, package):
            if dep not in seen:
                seen.add(dep)
                text += f'\n{DELIMITER}\nMSG: {dep}\n' + text_of(dep)
        return text

    return text_of(root)


def share_prefixes() -> list[Path]:
    """Where installed packages keep share/<pkg>/msg: the ament prefixes (colcon's install/),
    then this interpreter's prefix (the registry's wheels live in the venv, which is not in
    AMENT_PREFIX_PATH)."""
    prefixes = [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return prefixes + [Path(sys.prefix)]


def msg_file(package: str, type_name: str, prefixes: Iterable[Path] | None = None) -> Path:
    """The installed .msg file of a type; else the share/ above its generated Python package."""
    for prefix in share_prefixes() if prefixes is None else prefixes:
        path = prefix / 'share' / package / 'msg' / f'{type_name}.msg'
        if path.is_file():
            return path
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        for parent in Path(spec.origin).resolve().parents:
            path = parent / 'share' / package / 'msg' / f'{type_name}.msg'
            if path.is_file():
                return path
    raise DefinitionNotFound(f'no {package}/msg/{type_name}.msg installed')


@functools.lru_cache(maxsize=None)
def _installed_text(package: str, type_name: str) -> str:
    return msg_file(package, type_name).read_text(encoding='utf-8')


@functools.lru_cache(maxsize=None)
def ros2msg_schema(msgtype: str) -> str:
    """The schema of an installed type, as the bridge would advertise it."""
    return build_schema(msgtype, _installed_text)
