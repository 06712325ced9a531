"""Deprecated alias of :mod:`recede.server.rpc.service` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.server.rpc.service")
