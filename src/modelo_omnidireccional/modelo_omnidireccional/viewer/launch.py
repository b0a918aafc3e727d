"""The viewer as a process of its own next to a run (`./omni up --view`, the experiments' and
the demo's `--view`): started before the nodes, so it advertises their topics as they appear,
and stopped after them. It is not one of the run's processes: if it fails (a port in use), the
run goes on and says so in one line; the nodes never wait for it."""
from __future__ import annotations

import contextlib
import sys

from .server import DEFAULT_HOST, DEFAULT_PORT

NAME = 'omni_view'


def viewer_spec(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
    """`./omni view --host H --port P` as a ProcessSpec."""
    from ..launching import ProcessSpec
    return ProcessSpec(NAME, (sys.executable, '-m', 'modelo_omnidireccional.cli', 'view',
                              '--host', host, '--port', str(port)))


@contextlib.contextmanager
def attached(enabled: bool = True, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
    """Runs the viewer while the block runs (nothing when not enabled)."""
    if not enabled:
        yield None
        return
    from ..launching import NodeSet
    viewer = NodeSet([viewer_spec(host, port)], stop_timeout=5.0, term_timeout=2.0)
    with viewer:
        yield viewer
