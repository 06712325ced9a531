"""recede's server: the planning engine, its two network adapters and the command-line tools.

Subpackages, with imports pointing one way (tools -> adapters -> engine)::

    recede.server.engine     tasks, costs, rollouts, derivatives, planners and the in-process
                             Agent; imports neither gRPC, Zenoh nor protobuf
    recede.server.rpc        the gRPC adapter: the AgentService servicer and the server process
    recede.server.streaming  the Zenoh adapter: each agent's streams and state input
    recede.server.tools      the ``recede`` command: demo, bench, task checks, serve

What clients share with the server (message conversions, the stream key scheme, the State
record, plan evaluation) is :mod:`recede.protocol`.

The public names below are the engine's (``from recede.server import Agent, Task``); they are
imported on first use, so importing one subpackage does not load the others.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from recede.protocol import quat
    from recede.server.engine.agent import Agent
    from recede.server.engine.errors import (
        FailedPreconditionError,
        InvalidArgumentError,
        NotFoundError,
        OutOfRangeError,
        RecedeError,
    )
    from recede.server.engine.registry import load_task, task_definition, task_definitions
    from recede.server.engine.spec import TaskSpec, TaskSpecError
    from recede.server.engine.state import State
    from recede.server.engine.task import ClosedLoopLog, Rollout, Success, Task

# Public name -> the engine module that defines it.
_EXPORTS = {
    "Agent": "agent",
    "ClosedLoopLog": "task",
    "FailedPreconditionError": "errors",
    "InvalidArgumentError": "errors",
    "NotFoundError": "errors",
    "OutOfRangeError": "errors",
    "RecedeError": "errors",
    "Rollout": "task",
    "State": "state",
    "Success": "task",
    "Task": "task",
    "TaskSpec": "spec",
    "TaskSpecError": "spec",
    "load_task": "registry",
    "task_definition": "registry",
    "task_definitions": "registry",
}

__all__ = [
    "Agent",
    "ClosedLoopLog",
    "FailedPreconditionError",
    "InvalidArgumentError",
    "NotFoundError",
    "OutOfRangeError",
    "RecedeError",
    "Rollout",
    "State",
    "Success",
    "Task",
    "TaskSpec",
    "TaskSpecError",
    "load_task",
    "quat",
    "task_definition",
    "task_definitions",
]


def __getattr__(name: str) -> object:
    """Imports an engine name on first use (PEP 562)."""
    if name == "quat":
        return importlib.import_module("recede.protocol.quat")
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"recede.server.engine.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'recede.server' has no attribute '{name}'")
