"""Deprecated alias of :mod:`recede.server.engine.agent` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.server.engine.agent", "recede.protocol.home")
