"""Clients of the recede agent server.

:class:`Agent` mirrors MJPC's Python ``Agent``: it starts a private server when given no address,
or attaches to a running one. :class:`Streams` follows what a server streams over Zenoh (and
pushes states to it); :class:`ZenohPlant` closes the loop over Zenoh with a local simulation.

The client is thin: importing it loads gRPC, protobuf and the shared :mod:`recede.protocol`, never
the planning engine or MuJoCo. The local-plant helpers (:class:`RemotePlant`,
:class:`ZenohPlant`), which simulate with MuJoCo, are imported when first used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from recede.client.agent import (
    Agent,
    AgentError,
    BestTrajectory,
    PlannerStats,
    Policy,
    start_server,
)
from recede.client.stream import Streams, Subscription

if TYPE_CHECKING:
    from recede.client.bridge import ZenohPlant
    from recede.client.loop import RemotePlant

# Names loaded on first use (they import MuJoCo): name -> module.
_LAZY = {"RemotePlant": "recede.client.loop", "ZenohPlant": "recede.client.bridge"}

__all__ = ["Agent", "AgentError", "BestTrajectory", "PlannerStats", "Policy", "RemotePlant",
           "Streams", "Subscription", "ZenohPlant", "start_server"]


def __getattr__(name: str) -> object:
    """Imports the local-plant helpers on first use (PEP 562)."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'recede.client' has no attribute '{name}'")
