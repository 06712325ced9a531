"""Clients of the recede agent server.

:class:`RemoteAgent` (also under MJPC's name, ``Agent``) mirrors MJPC's Python ``Agent``: it starts
a private server when given no address, or attaches to a running one. :class:`PublishedPolicy` is
what it and the ``policy`` stream return: the server's policy with its stamp, evaluable here.
:class:`Streams` follows what a server streams over Zenoh (and pushes states to it).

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
    RemoteAgent,
    start_server,
)
from recede.client.stream import Streams, Subscription
from recede.protocol.policy import PublishedPolicy

# Deprecated names (0.2): name -> (the module that holds it now, its name there).
_MOVED = {"RemotePlant": ("recede.server.tools.plants.grpc_plant", "RemotePlant"),
          "ZenohPlant": ("recede.server.tools.plants.zenoh_plant", "ZenohPlant"),
          # One name, one thing: the engine's Policy is the planner's protocol.
          "Policy": ("recede.client", "PublishedPolicy")}

__all__ = ["Agent", "AgentError", "BestTrajectory", "PlannerStats", "PublishedPolicy",
           "RemoteAgent", "Streams", "Subscription", "start_server"]


def __getattr__(name: str) -> object:
    """The moved and renamed names, with a DeprecationWarning naming their new home (PEP 562)."""
    if name in _MOVED:
        module, new = _MOVED[name]
        warnings.warn(f"recede.client.{name} is deprecated and will be removed in the next "
                      f"release; use {module}.{new}", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(module), new)
    raise AttributeError(f"module 'recede.client' has no attribute '{name}'")
