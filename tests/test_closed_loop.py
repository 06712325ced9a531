"""Closed loop: the planner drives the plant to success on the shipped tasks (slow).

Each case holds for several seeds: a seed varies the planner's randomness and, beyond seed 0,
the start (``seeded_start``: a small random velocity, standing for the rounding another
processor or MuJoCo release makes), so a case that passes on one lucky trajectory fails here.
"""

from __future__ import annotations

import numpy as np
import pytest

from recede.server.engine.agent import Agent
from recede.server.tools.demo import run_closed_loop, seeded_start

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("seed", [0, 1])
def test_particle_reaches_its_goal(seed):
    # From rest at (-0.2, -0.15) to the goal at (0.2, 0.15): 0.5 m in well under 3 s.
    agent = Agent("particle", seed=seed)
    seeded_start(agent, seed)
    goal = agent.state.mocap_pos[0, :2].copy()
    result = run_closed_loop(agent, duration=3.0)
    assert result.success is not None and result.success.success, result.success
    # The particle got within the 0.02 m goal tolerance of the first goal (then it moved).
    distances = np.linalg.norm(result.log.qpos - goal, axis=1)
    assert distances.min() < 0.02
    assert result.realtime_factor > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cartpole_swings_up_and_balances(seed):
    # The task's criterion: the last second within 0.2 rad of upright and 0.3 m of the goal.
    agent = Agent("cartpole", seed=seed)
    seeded_start(agent, seed)
    result = run_closed_loop(agent, duration=6.0)
    assert result.success.success, result.success.reason
    assert result.final_cost < 0.1 * result.log.cost[0]


@pytest.mark.parametrize("seed", [0, 1])
def test_swimmer_reaches_successive_targets(seed):
    # The nose starts 0.34 m from the target; the transition moves the target on arrival.
    # iLQG, one iteration per 0.01 s step: 2 to 3 targets in 6 s (seeds 0-2) when this test was
    # written, the first at 2.5 s.
    agent = Agent("swimmer", seed=seed)
    seeded_start(agent, seed)
    result = run_closed_loop(agent, duration=6.0)
    moved = np.any(np.diff(result.log.mocap_pos[:, 0, :2], axis=0) != 0, axis=1)
    assert moved.sum() >= 2, result.success.reason


@pytest.mark.parametrize(("speed", "seed"), [(0.0, 0), (0.0, 1), (1.0, 0), (1.0, 1), (1.0, 2)])
def test_walker_stands_and_walks(speed, seed):
    # Standing (speed 0) and walking at 1 m/s, judged by the task's criterion over the last
    # second: torso above 1 m, within 30 degrees of upright, speed within 0.3 m/s of the goal.
    agent = Agent("walker", seed=seed)
    agent.set_task_parameters({"Speed Goal": speed})
    seeded_start(agent, seed)
    result = run_closed_loop(agent, duration=2.5)
    assert result.success.success, result.success.reason
