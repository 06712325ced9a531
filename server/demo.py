"""Deprecated alias of :mod:`recede.server.tools.demo` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.server.tools.demo")
