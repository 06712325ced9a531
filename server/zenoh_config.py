"""Deprecated: this module was split (see CHANGELOG.md).

Its names are now in :mod:`recede.protocol.zenoh_config` (sessions and configs) and
:mod:`recede.protocol.streams` (the stream key scheme).
"""

from recede.server import _deprecated

_deprecated.moved(globals(), "recede.protocol.zenoh_config", "recede.protocol.streams")
