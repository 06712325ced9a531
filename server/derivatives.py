"""Deprecated alias of :mod:`recede.server.engine.derivatives` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.server.engine.derivatives")
