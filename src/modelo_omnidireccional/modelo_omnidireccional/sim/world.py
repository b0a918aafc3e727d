"""World files: YAML descriptions of an experiment, loaded into a validated SimConfig.

Every section and key is optional (defaults: SimConfig()'s, the course scene); unknown
keys are errors so that typos are caught. Keys are the config classes' field names, in
the same units, except angles, which world files give in degrees with a ``_deg`` suffix
(``yaw_deg``, ``angle_min_deg``...). Layout (see worlds/default.yaml)::

    description: free text
    seed: 0
    physics_rate: 200.0                             # [Hz]
    initial_pose: {x: -2.0, y: 2.0, yaw_deg: 90.0}  # map -> odom = start pose
    platform: {wheel_radius, half_length, half_width, ticks_per_revolution}
    motors: {time_constant, max_speed, max_acceleration, command_timeout}
    slip: {enabled, scale_x, scale_y, scale_yaw, sigma_x, sigma_y, sigma_yaw, moving_threshold}
    encoders: {rate}
    lidar: {enabled, mount_x, mount_y, mount_yaw_deg, angle_min_deg, angle_max_deg,
            num_beams, range_min, range_max, rate, range_noise_std}
    landmark_sensor: {enabled, mount_x, mount_y, mount_yaw_deg, angle_min_deg, angle_max_deg,
                      range_min, range_max, rate, range_std, bearing_std_deg,
                      detection_probability, outlier_probability, false_per_scan, occlusion}
    faults: {scan_dropouts: [[t0, t1]], nan_fraction, spurious_fraction,
             spurious_max_range, lidar_latency, encoder_dropouts: [[t0, t1]],
             encoder_glitches: [{time, wheel, offset, permanent}],
             kicks: [{time, dx, dy, dyaw_deg}]}
    posts: {diameter: 0.1, positions: [[x, y] or [x, y, diameter], ...]}
    cylinders: [[x, y, diameter], ...]              # not in the map: the landmark sensor
                                                    # detects them like posts (truth -2)
    walls: [[x1, y1, x2, y2], ...]

Errors are ConfigError("<file>: <key>: <what is wrong>").
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import yaml

from ..core.errors import ConfigError
from ..core.kinematics import MecanumGeometry
from ..core import validation as chk
from .config import (DEFAULT_POST_DIAMETER, EncoderConfig, EncoderGlitch, FaultConfig, Kick,
                     SimConfig, World)
from .landmarks import LandmarkSensorConfig
from .lidar import LidarConfig
from .motors import MotorConfig
from .slip import SlipConfig

PACKAGE_NAME = 'modelo_omnidireccional'

# Plain sections: (class, fields given in degrees in the file).
_SECTIONS = {
    'platform': (MecanumGeometry, ()),
    'motors': (MotorConfig, ()),
    'slip': (SlipConfig, ()),
    'encoders': (EncoderConfig, ()),
    'lidar': (LidarConfig, ('mount_yaw', 'angle_min', 'angle_max')),
    'landmark_sensor': (LandmarkSensorConfig,
                        ('mount_yaw', 'angle_min', 'angle_max', 'bearing_std')),
}
_TOP_LEVEL = ('description', 'seed', 'physics_rate', 'initial_pose', *_SECTIONS, 'faults',
              'posts', 'cylinders', 'walls')


class _KeyError(Exception):
    """A problem at one key path of the file (wrapped into ConfigError with the file)."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


def worlds_directory() -> Path:
    """The directory of the bundled world files: <package>/worlds in the source tree,
    share/modelo_omnidireccional/worlds when installed."""
    here = Path(__file__).resolve()
    for ancestor in here.parents:
        candidates = [ancestor / 'share' / PACKAGE_NAME / 'worlds']
        if (ancestor / 'package.xml').is_file():   # the package root of a source tree
            candidates.insert(0, ancestor / 'worlds')
        for candidate in candidates:
            if (candidate / 'default.yaml').is_file():
                return candidate
    raise ConfigError(f'cannot find the {PACKAGE_NAME} worlds directory above {here}')


def default_world_path() -> Path:
    """Path of worlds/default.yaml (the course scene stand-in)."""
    return worlds_directory() / 'default.yaml'


def load_world(path) -> SimConfig:
    """Read and validate a world file. Raises ConfigError naming the file and the key."""
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as error:
        raise ConfigError(f'{path}: cannot read world file: {error.strerror or error}') \
            from None
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as error:
        where = getattr(error, 'problem_mark', None)
        line = f' at line {where.line + 1}' if where is not None else ''
        problem = getattr(error, 'problem', None) or str(error)
        raise ConfigError(f'{path}: invalid YAML{line}: {problem}') from None
    try:
        return _build({} if document is None else document)
    except _KeyError as error:
        raise ConfigError(f'{path}: {error.key}: {error}') from None


def config_from_dict(document) -> SimConfig:
    """Build a SimConfig from a parsed world document (same layout as the file).

    Raises ConfigError("<key>: <what is wrong>")."""
    try:
        return _build(document)
    except _KeyError as error:
        raise ConfigError(f'{error.key}: {error}') from None


def _build(document) -> SimConfig:
    mapping = _mapping('(top level)', document, _TOP_LEVEL)
    sections = {}
    for name, (kind, degree_fields) in _SECTIONS.items():
        if name in mapping:
            sections[name] = _plain_section(name, mapping[name], kind, degree_fields)
    if 'description' in mapping and not isinstance(mapping['description'], str):
        raise _KeyError('description', f'must be text, got {mapping["description"]!r}')
    kwargs = dict(sections)
    if 'platform' in kwargs:
        kwargs['geometry'] = kwargs.pop('platform')
    if 'faults' in mapping:
        kwargs['faults'] = _faults(mapping['faults'])
    kwargs['world'] = _world(mapping)
    if 'initial_pose' in mapping:
        keys = ('x', 'y', 'yaw_deg')
        pose = _mapping('initial_pose', mapping['initial_pose'], keys)
        missing = [key for key in keys if key not in pose]
        if missing:   # a half-given pose is more likely a mistake than a wish for defaults
            raise _KeyError('initial_pose', f'missing key(s): {", ".join(missing)}')
        x, y, yaw_deg = (_number(f'initial_pose.{key}', pose[key]) for key in keys)
        kwargs['initial_pose'] = (x, y, math.radians(yaw_deg))
    for key in ('seed', 'physics_rate'):
        if key in mapping:
            kwargs[key] = mapping[key]
    try:
        return SimConfig(**kwargs)
    except chk.FieldError as error:
        key = {'spurious_max_range': 'faults.spurious_max_range'}.get(error.field, error.field)
        raise _KeyError(key, error.detail) from None


def _mapping(key: str, value, allowed) -> dict:
    if not isinstance(value, dict):
        raise _KeyError(key, f'must be a mapping of keys, got {_describe(value)}')
    for name in value:
        if name not in allowed:
            raise _KeyError(name if key == '(top level)' else f'{key}.{name}',
                            f'unknown key (expected one of: {", ".join(allowed)})')
    return value


def _describe(value) -> str:
    return 'nothing' if value is None else f'{type(value).__name__} {value!r}'


def _number(key: str, value) -> float:
    try:
        return chk.number(key, value)
    except chk.FieldError as error:
        raise _KeyError(key, error.detail) from None


def _field_names(kind) -> tuple:
    return tuple(f.name for f in dataclasses.fields(kind))


def _plain_section(name: str, value, kind, degree_fields):
    keys = {(f'{field}_deg' if field in degree_fields else field): field
            for field in _field_names(kind)}
    section = _mapping(name, value, tuple(keys))
    kwargs = {}
    for key, item in section.items():
        field = keys[key]
        kwargs[field] = math.radians(_number(f'{name}.{key}', item)) \
            if field in degree_fields else item
    field_to_key = {field: key for key, field in keys.items()}
    try:
        return kind(**kwargs)
    except chk.FieldError as error:
        detail = error.detail
        if error.field in degree_fields:
            detail += f' (radians; the file gives {section[field_to_key[error.field]]!r} deg)'
        raise _KeyError(f'{name}.{field_to_key.get(error.field, error.field)}',
                        detail) from None
    except ConfigError as error:
        # MecanumGeometry's messages start with the field name.
        message = str(error)
        field = message.split(' ', 1)[0]
        raise _KeyError(f'{name}.{field_to_key.get(field, field)}',
                        message.split(' ', 1)[-1]) from None


def _event_list(key: str, value, kind, degree_fields=()):
    if not isinstance(value, list):
        raise _KeyError(key, f'must be a list of mappings, got {_describe(value)}')
    names = {(f'{field}_deg' if field in degree_fields else field): field
             for field in _field_names(kind)}
    field_to_key = {field: name for name, field in names.items()}
    events = []
    for index, item in enumerate(value):
        where = f'{key}[{index}]'
        item = _mapping(where, item, tuple(names))
        kwargs = {}
        for name, raw in item.items():
            field = names[name]
            kwargs[field] = math.radians(_number(f'{where}.{name}', raw)) \
                if field in degree_fields else raw
        try:
            events.append(kind(**kwargs))
        except chk.FieldError as error:
            raise _KeyError(f'{where}.{field_to_key.get(error.field, error.field)}',
                            error.detail) from None
        except TypeError as error:   # a required field (e.g. time) is missing
            missing = [f.name for f in dataclasses.fields(kind)
                       if f.default is dataclasses.MISSING and f.name not in kwargs]
            raise _KeyError(where, f'missing key(s): {", ".join(missing)}') from error
    return tuple(events)


def _faults(value) -> FaultConfig:
    allowed = _field_names(FaultConfig)
    section = _mapping('faults', value, allowed)
    kwargs = {key: item for key, item in section.items()
              if key not in ('encoder_glitches', 'kicks')}
    if 'encoder_glitches' in section:
        kwargs['encoder_glitches'] = _event_list('faults.encoder_glitches',
                                                 section['encoder_glitches'], EncoderGlitch)
    if 'kicks' in section:
        kwargs['kicks'] = _event_list('faults.kicks', section['kicks'], Kick, ('dyaw',))
    try:
        return FaultConfig(**kwargs)
    except chk.FieldError as error:
        raise _KeyError(f'faults.{error.field}', error.detail) from None


def _world(mapping: dict) -> World:
    kwargs = {}
    if 'posts' in mapping:
        posts = _mapping('posts', mapping['posts'], ('diameter', 'positions'))
        diameter = posts.get('diameter', DEFAULT_POST_DIAMETER)
        try:
            chk.number('diameter', diameter, minimum=0.0, strict=True)
        except chk.FieldError as error:
            raise _KeyError('posts.diameter', error.detail) from None
        positions = posts.get('positions', [])
        if not isinstance(positions, list):
            raise _KeyError('posts.positions', f'must be a list of [x, y] or [x, y, diameter], '
                                               f'got {_describe(positions)}')
        centres, diameters = [], []
        for index, row in enumerate(positions):
            if not isinstance(row, list) or len(row) not in (2, 3):
                raise _KeyError(f'posts.positions[{index}]',
                                f'must be [x, y] or [x, y, diameter], got {row!r}')
            centres.append(row[:2])
            diameters.append(row[2] if len(row) == 3 else diameter)
        kwargs['posts'], kwargs['post_diameters'] = centres, diameters
    for key in ('cylinders', 'walls'):
        if key in mapping:
            kwargs[key] = mapping[key]
    try:
        return World(**kwargs)
    except chk.FieldError as error:
        field = error.field
        if field.startswith('post_diameters'):
            key = 'posts.positions' + field[len('post_diameters'):] + ' (diameter)'
        elif field.startswith('posts'):
            key = 'posts.positions' + field[len('posts'):]
        else:
            key = field
        raise _KeyError(key, error.detail) from None
