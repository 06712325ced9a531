"""recede's planning engine: tasks, costs, rollouts, planners and the in-process agent.

The engine knows nothing about networking: the gRPC adapter (``service``, ``serve``, ``wire``)
and the Zenoh adapter (``stream``, ``zenoh_config``) sit on top of :class:`Agent` and nothing
below imports them. Start with :class:`Agent` (one task,
planner and plant state) and, to add a task, :class:`Task`.
"""

from recede.server.agent import Agent
from recede.server.errors import (
    FailedPreconditionError,
    InvalidArgumentError,
    NotFoundError,
    OutOfRangeError,
    RecedeError,
)
from recede.server.registry import load_task, task_definitions
from recede.server.spec import TaskSpec, TaskSpecError
from recede.server.state import State
from recede.server.task import ClosedLoopLog, Rollout, Success, Task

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
    "task_definitions",
]
