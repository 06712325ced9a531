"""Closed loop: the planner drives the plant to success on the shipped tasks (slow)."""

from __future__ import annotations

import numpy as np
import pytest

from recede.server.agent import Agent
from recede.server.demo import run_closed_loop

pytestmark = pytest.mark.slow


def test_particle_reaches_its_goal():
    # From rest at (-0.2, -0.15) to the goal at (0.2, 0.15): 0.5 m in well under 3 s.
    agent = Agent("particle", seed=0)
    goal = agent.state.mocap_pos[0, :2].copy()
    result = run_closed_loop(agent, duration=3.0)
    assert result.success is not None and result.success.success, result.success
    # The particle got within the 0.02 m goal tolerance of the first goal (then it moved).
    distances = np.linalg.norm(result.log.qpos - goal, axis=1)
    assert distances.min() < 0.02
    assert result.realtime_factor > 0


@pytest.mark.parametrize("seed", [0, 1])
def test_cartpole_swings_up_and_balances(seed):
    # The task's criterion: the last second within 0.2 rad of upright and 0.3 m of the goal.
    agent = Agent("cartpole", seed=seed)
    result = run_closed_loop(agent, duration=6.0)
    assert result.success.success, result.success.reason
    assert result.final_cost < 0.1 * result.log.cost[0]
