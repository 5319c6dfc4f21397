"""The package version, in one place: ``pyproject.toml`` reads it, and the cache keys on it."""

__version__ = "0.1.3"
