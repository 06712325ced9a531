"""Bring your own simulator: recede plans, your code simulates.

The plant here is a few lines of numpy standing in for your simulator (the particle task's point
mass: 0.3 kg, damping 1 N s/m per axis, force = action, 10 ms steps); the server only plans.
Each control step: send the state (``set_state``), adopt the state the server returns (the task's
transition runs there: it may move the goal, here once the particle reaches it, or reset the
state), plan (``planner_step``), read the action (``get_action``) and step your simulator.

    python examples/own_simulator.py                  # starts a private server
    python examples/own_simulator.py 127.0.0.1:50051  # or uses a running `recede serve`
"""

from __future__ import annotations

import sys

import numpy as np

from recede.client import Agent

MASS, DAMPING, DT, WALL = 0.3, 1.0, 0.01, 0.29  # kg, N s/m, s, m (tasks/particle/model.xml)


def simulate(qpos: np.ndarray, qvel: np.ndarray, force: np.ndarray):
    """Your simulator: one semi-implicit Euler step of a damped point mass in a walled square."""
    qvel = qvel + DT * (force - DAMPING * qvel) / MASS
    qpos = np.clip(qpos + DT * qvel, -WALL, WALL)
    return qpos, qvel


def run(agent: Agent, seconds: float = 3.0) -> dict:
    """Closes the loop for ``seconds`` of simulated time; returns what happened."""
    time, qpos, qvel = 0.0, np.array([-0.2, -0.15]), np.zeros(2)
    goals, closest = [], np.inf
    for _ in range(round(seconds / DT)):
        state = agent.set_state(time=time, qpos=qpos, qvel=qvel)
        qpos, qvel = state.qpos, state.qvel      # adopt the server's state ...
        goal = state.mocap_pos[0, :2]            # ... and its goal, which the transition moves
        if not goals or not np.array_equal(goal, goals[-1]):
            goals.append(goal)
        closest = min(closest, float(np.linalg.norm(qpos - goal)))
        agent.planner_step()                     # one planner iteration from this state
        force = agent.get_action(time=time)      # the policy's action now
        qpos, qvel = simulate(qpos, qvel, force)
        time += DT
    return {"time": time, "qpos": qpos, "goals": goals, "closest": closest}


def main(address: str | None = None) -> None:
    """Runs the loop on the particle task and prints the goals the particle was sent to."""
    with Agent("particle", server_address=address) as agent:
        result = run(agent)
    print(f"{result['time']:.2f} s: particle at {np.round(result['qpos'], 3)}; "
          f"{len(result['goals']) - 1} goal(s) reached, closest approach "
          f"{result['closest']:.3f} m; goals {[g.round(3).tolist() for g in result['goals']]}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
