"""Deprecated alias of :mod:`recede.server.streaming.server` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.server.streaming.server")
