"""Conformance over every registered task: it loads, plans, steps and its costs add up."""

from __future__ import annotations

import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from recede.server.agent import Agent
from recede.server.planners import planner_class
from recede.server.registry import task_definitions
from recede.server.task import Task

TASKS = sorted(task_definitions())
ROOT = Path(__file__).resolve().parents[1]


def test_the_first_tasks_are_registered():
    assert {"particle", "cartpole", "acrobot"} <= set(TASKS)


@pytest.mark.parametrize("name", TASKS)
def test_task_conformance(name):
    agent = Agent(name, nthread=0)
    task, model = agent.task, agent.model
    # Its default planner exists and its settings parse (the Agent built it).
    assert planner_class(task.spec.agent.planner) is type(agent.planner)
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home") >= 0, "needs a home keyframe"
    # Residuals: right shape and finite, at the current state.
    residuals = agent.residuals()
    assert list(residuals) == list(task.spec.term_names)
    for term in task.spec.terms:
        assert residuals[term.name].shape == (term.dim,)
        assert np.all(np.isfinite(residuals[term.name]))
    # Total cost is the weighted sum of its terms.
    values = agent.cost_term_values()
    assert agent.total_cost() == pytest.approx(
        sum(agent.cost_weights[n] * v for n, v in values.items()), rel=1e-12)
    # One planning iteration and one step run.
    stats = agent.planner_step()
    assert np.isfinite(stats.best_return) and stats.failed == 0
    state = agent.step()
    assert state.time == pytest.approx(model.opt.timestep)
    # It implements its residual and documents itself.
    assert type(task).residual is not Task.residual and type(task).__doc__
    agent.close()


@pytest.mark.parametrize("name", TASKS)
def test_model_components_are_named(name):
    model = task_definitions()[name].load().model
    for obj, count in [(mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
                       (mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu),
                       (mujoco.mjtObj.mjOBJ_SENSOR, model.nsensor)]:
        for i in range(count):
            assert mujoco.mj_id2name(model, obj, i), f"{name}: unnamed {obj.name} {i}"


def test_every_task_folder_is_packaged():
    # Each task folder must be listed in pyproject.toml, or `pip install .` would drop it.
    text = (ROOT / "pyproject.toml").read_text()
    listed = set(re.findall(r'"recede\.tasks\.(\w+)"', text))
    folders = {p.parent.name for p in (ROOT / "tasks").glob("*/task.xml")}
    assert folders == listed
