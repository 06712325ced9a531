"""Conformance over every registered task: it loads, plans, steps and its costs add up."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recede.server.engine.registry import task_definitions
from recede.server.tools.conformance import ConformanceError, check_task

TASKS = sorted(task_definitions())
ROOT = Path(__file__).resolve().parents[1]


def test_the_first_tasks_are_registered():
    assert {"particle", "cartpole", "acrobot"} <= set(TASKS)


@pytest.mark.parametrize("name", TASKS)
def test_task_conformance(name):
    # Loads; names resolved; residual shapes and finiteness; costs add up; one iteration and
    # one step run; the default planner's settings parse (see recede.server.tools.conformance).
    report = check_task(name)
    assert report.task == name and report.terms >= 1


def test_conformance_reports_what_is_wrong(monkeypatch):
    from recede.tasks.particle.residual import Particle

    original = Particle.residual

    def broken(self, rollout, params):
        r = original(self, rollout, params)
        r[..., 0] = np.nan
        return r

    monkeypatch.setattr(Particle, "residual", broken)
    with pytest.raises(ConformanceError, match="task 'particle': term 'Position': non-finite"):
        check_task("particle")


def test_the_specification_task_suite_is_registered():
    assert {"humanoid_stand", "humanoid_walk", "quadruped_flat", "quadruped_hill", "hand",
            "quadrotor", "panda", "particle", "cartpole", "acrobot", "swimmer",
            "walker"} <= set(TASKS)
