"""Deprecated alias of :mod:`recede.protocol.quat` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.protocol.quat")
