"""What every task must satisfy: the checks of ``recede tasks --check`` and of the test suite.

:func:`check_task` builds the task's agent with its default planner and checks, in order: a
``home`` keyframe; named joints, actuators and sensors; residuals of the declared sizes (first on
a batch of copies of the home state, :func:`recede.server.engine.checks.check_residual`) and
finite at the home state; the total cost equal to the weighted sum of the terms; one planning
iteration (finite return, no failed rollouts) and one plant step. Each failure says what is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from recede.protocol.home import HOME_KEYFRAME, home_key
from recede.server.engine.agent import Agent
from recede.server.engine.checks import ResidualError, check_residual
from recede.server.engine.planners import planner_class
from recede.server.engine.task import Task

# Relative tolerance of "the total cost is the weighted sum of its terms".
COST_SUM_RTOL = 1e-12


class ConformanceError(AssertionError):
    """A task breaks the task contract."""


@dataclass(frozen=True)
class Report:
    """A passed check: what ran and how long one planning iteration took."""

    task: str
    planner: str
    terms: int
    iteration_seconds: float


def _require(ok: bool, task: str, message: str) -> None:
    if not ok:
        raise ConformanceError(f"task '{task}': {message}")


def check_task(name: str, nthread: int | None = 0) -> Report:
    """Checks one registered task.

    Args:
        name: the task's name.
        nthread: rollout threads (0: single-threaded, as in tests).

    Raises:
        ConformanceError: naming the task and what failed.
        TaskSpecError, NotFoundError: the task does not even load.
    """
    with Agent(name, nthread=nthread) as agent:
        task, model = agent.task, agent.model
        _require(type(task).residual is not Task.residual, name, "does not implement residual()")
        _require(bool(type(task).__doc__), name, "its Task subclass needs a docstring")
        _require(planner_class(task.spec.agent.planner) is type(agent.planner), name,
                 "the default planner was not built")
        _require(home_key(model) >= 0, name, f"needs a keyframe named '{HOME_KEYFRAME}'")
        for obj, count in [(mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
                           (mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu),
                           (mujoco.mjtObj.mjOBJ_SENSOR, model.nsensor)]:
            for i in range(count):
                _require(bool(mujoco.mj_id2name(model, obj, i)), name,
                         f"{obj.name.removeprefix('mjOBJ_').lower()} {i} has no name")
        try:  # the shape first: a wrong one fails every later check with a traceback
            check_residual(task)
        except ResidualError as e:
            raise ConformanceError(str(e)) from None
        residuals = agent.residuals()
        _require(list(residuals) == list(task.spec.term_names), name,
                 f"residual terms {list(residuals)} differ from {list(task.spec.term_names)}")
        for term in task.spec.terms:
            r = residuals[term.name]
            _require(r.shape == (term.dim,), name,
                     f"term '{term.name}': residual shape {r.shape}, declared ({term.dim},)")
            _require(bool(np.all(np.isfinite(r))), name,
                     f"term '{term.name}': non-finite residual {r} at the home state")
        values = agent.cost_term_values()
        total = agent.total_cost()
        weighted = sum(agent.cost_weights[n] * v for n, v in values.items())
        _require(math.isclose(total, weighted, rel_tol=COST_SUM_RTOL, abs_tol=1e-300), name,
                 f"total cost {total} is not the weighted sum of its terms {weighted}")
        stats = agent.planner_step()
        _require(math.isfinite(stats.best_return), name,
                 f"one planning iteration gave a non-finite return {stats.best_return}")
        _require(stats.failed == 0, name, f"{stats.failed} rollouts failed in one iteration")
        state = agent.step()
        _require(math.isclose(state.time, model.opt.timestep, rel_tol=1e-9), name,
                 f"one step advanced time to {state.time}, expected {model.opt.timestep}")
        return Report(name, agent.planner.name, len(task.spec.terms), stats.total_seconds)
