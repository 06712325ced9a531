"""recede's version, as ``recede --version`` prints it and ``GetServerInfo`` reports it."""

from __future__ import annotations

#: The version of a source tree that was never installed (no package metadata).
UNKNOWN = "unknown"


def package_version() -> str:
    """The installed distribution's version, or :data:`UNKNOWN`."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("recede")
    except PackageNotFoundError:
        return UNKNOWN
