"""Deprecated alias of :mod:`recede.server.tools.plants.grpc_plant` (see CHANGELOG.md)."""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.server.tools.plants.grpc_plant")
