"""One exception base for the package, so callers (nodes, the CLI) can turn every known
failure into one clear line."""


class OmniError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(OmniError, ValueError):
    """An invalid parameter, world file or map: the message says which value and why."""
