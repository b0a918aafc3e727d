"""The scene in rerun's web viewer, served on this machine (optional extra)."""
from __future__ import annotations

import importlib.util

from .server import ViewerError

INSTALL_HINT = ("the rerun viewer is an optional extra (about 700 MB): run 'make setup-viewer', "
                'then ./omni view --rerun again')


def available() -> bool:
    return importlib.util.find_spec('rerun') is not None


def require() -> None:
    if not available():
        raise ViewerError(INSTALL_HINT)


def run(host, port, stop, bag=None, rate=1.0, say=print) -> None:
    require()
    raise ViewerError('the rerun viewer is not part of this version yet')
