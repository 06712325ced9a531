"""Deprecated: this module was split (see CHANGELOG.md).

Its names are now in :mod:`recede.protocol.messages` (what clients share),
:mod:`recede.server.rpc.convert` (the gRPC adapter's conversions) and
:mod:`recede.server.streaming.payloads` (the Zenoh stream payloads).
"""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.protocol.messages", "recede.server.rpc.convert",
                  "recede.server.streaming.payloads")
