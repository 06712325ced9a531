"""Clients of the recede agent server.

:class:`Agent` mirrors MJPC's Python ``Agent``: it starts a private server when given no address,
or attaches to a running one. :class:`Streams` follows what a server streams over Zenoh (and
pushes states to it).

The client is thin: importing it loads gRPC, protobuf and the shared :mod:`recede.protocol`, never
the planning engine or MuJoCo. The local plants under a remote agent (``RemotePlant``,
``ZenohPlant``), which simulate and judge costs with the engine, moved to
:mod:`recede.server.tools.plants`; their old names here still work for one release, with a
DeprecationWarning.
"""

from __future__ import annotations

import importlib
import warnings

from recede.client.agent import (
    Agent,
    AgentError,
    BestTrajectory,
    PlannerStats,
    Policy,
    start_server,
)
from recede.client.stream import Streams, Subscription

# Deprecated names (moved in 0.2): name -> the module that holds it now.
_MOVED = {"RemotePlant": "recede.server.tools.plants.grpc_plant",
          "ZenohPlant": "recede.server.tools.plants.zenoh_plant"}

__all__ = ["Agent", "AgentError", "BestTrajectory", "PlannerStats", "Policy", "Streams",
           "Subscription", "start_server"]


def __getattr__(name: str) -> object:
    """The moved plant classes, with a DeprecationWarning naming their new home (PEP 562)."""
    if name in _MOVED:
        warnings.warn(f"recede.client.{name} is deprecated and will be removed in the next "
                      f"release; import it from {_MOVED[name]}", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module 'recede.client' has no attribute '{name}'")
