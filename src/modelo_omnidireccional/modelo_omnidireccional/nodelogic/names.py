"""Names in a namespace, without rclpy: which topics are relative, namespaces, frame prefixes.

Topics. The nodes' topic constants (nodelogic/*.py) are the course's names at the root
namespace (`/robot/odometry`, `/posts`, ...): bags, the replay and the in-process pipeline key
by them. A node creates its publishers and subscriptions with `relative(constant)`:
`robot/odometry`, which rcl resolves in the node's namespace (`/robot/odometry` at the root,
`/r2/robot/odometry` under `/r2`). Global, whatever the namespace, are the topics that belong to
the whole graph rather than to one robot:
- `/tf` and `/tf_static`: one TF tree, as tf2 and every TF tool expect (tf2_ros listens to
  these absolute names); robots share it by prefixing their frames (`r2/base_link`), not by
  moving the topic;
- `/clock`: one clock per graph;
- `/lockstep/ack` and `/lockstep/instant`: the lock-step protocol of that clock: one simulator
  waits for every participant it drives, in whatever namespace each one is.

Frames. `frame_prefix` (a parameter of every node that names frames) is prepended to each
frame of the robot (odom, base_link, the laser, base_link_ekf, base_link_gt), never to the
shared `map`: `r2/odom`, `r2/base_link`. Empty (the default) leaves the course's frames.
"""
from __future__ import annotations

import re

from ..core.errors import ConfigError
from .lockstep import ACK_TOPIC, CLOCK, INSTANT_TOPIC

TF, TF_STATIC = '/tf', '/tf_static'
GLOBAL_TOPICS = frozenset({TF, TF_STATIC, CLOCK, ACK_TOPIC, INSTANT_TOPIC})

# A ROS name token: letters, digits and underscores, not starting with a digit (rmw's rule).
_TOKEN = re.compile(r'[A-Za-z_][A-Za-z0-9_]*\Z')


def relative(topic: str) -> str:
    """The name a node uses for a root-namespace topic constant: relative (resolved in the
    node's namespace), except the graph-wide GLOBAL_TOPICS, which stay absolute."""
    return topic if topic in GLOBAL_TOPICS else topic.lstrip('/')


def in_namespace(topic: str, namespace: str) -> str:
    """Where a root-namespace topic constant lands for a node in `namespace` ('/' or '/r2')."""
    if topic in GLOBAL_TOPICS or namespace in ('', '/'):
        return topic
    return namespace.rstrip('/') + '/' + topic.lstrip('/')


def _tokens(text: str, what: str, example: str, original: str) -> None:
    for token in text.split('/'):
        if not _TOKEN.match(token):
            raise ConfigError(f'{what} must be names of letters, digits and underscores, not '
                              f'starting with a digit, separated by single slashes (e.g. '
                              f'{example}), got {original!r}')


def namespace(text: str | None) -> str:
    """A namespace as ROS writes it, '/' for the root: 'r2' and '/r2' give '/r2'; '' and '/'
    give '/'. ConfigError for anything rcl would refuse, with the reason."""
    original = text or ''
    body = original.strip()
    if body in ('', '/'):
        return '/'
    body = body[1:] if body.startswith('/') else body
    _tokens(body, 'namespace', "'r2' or '/fleet/r2'", original)
    return '/' + body


def frame_prefix_for(ns: str) -> str:
    """The frame prefix that goes with a namespace: '/r2' -> 'r2/', '/fleet/r2' -> 'fleet/r2/',
    the root -> ''."""
    ns = namespace(ns)
    return '' if ns == '/' else ns[1:] + '/'


def check_frame_prefix(prefix: str) -> str:
    """The prefix if valid: empty, or names ending in '/' without a leading one ('r2/')."""
    if prefix == '':
        return prefix
    if prefix.startswith('/') or not prefix.endswith('/'):
        raise ConfigError("frame_prefix must be empty or end with '/' and not start with one "
                          f"(tf2 frame names have no leading slash), e.g. 'r2/', got {prefix!r}")
    _tokens(prefix[:-1], 'frame_prefix', "'r2/'", prefix)
    return prefix


def prefixed(frames: dict, prefix: str, shared: tuple = ('map_frame',)) -> dict:
    """Frame parameters with the (checked) prefix prepended to each, but the shared ones."""
    check_frame_prefix(prefix)
    return {name: frame if name in shared else prefix + frame for name, frame in frames.items()}


def resolve_node(name: str, ns: str = '/') -> str:
    """A node's fully qualified name: absolute names stay, relative ones ('omni_odometry') are
    resolved in `ns` (the namespace of the node that names them)."""
    name = name.strip()
    if name.startswith('/'):
        return name
    ns = namespace(ns)
    return ('' if ns == '/' else ns) + '/' + name


def frame_prefix_param():
    """The `frame_prefix` parameter, the same in every node table that names frames."""
    from .params import Param
    return Param('frame_prefix', '',
                 "Prepended to each of this node's frames but map_frame, so that robots share "
                 "one TF tree (e.g. 'r2/': r2/odom, r2/base_link); empty: the frames as named",
                 read_only=True)
