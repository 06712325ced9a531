"""Deprecated alias of :mod:`recede.server.engine.planners.ilqg` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.server.engine.planners.ilqg")
