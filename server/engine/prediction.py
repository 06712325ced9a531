"""Planning from where the plant will be: the start state advanced by the plan's delay.

A live plant sends its state and applies the plan it gets back later: by the time a new plan
acts, the plant has moved on by the state's age (its trip and its wait for an iteration) plus
the iteration itself. With ``agent_predict`` on, background planning starts each iteration from
the state predicted for then: the latest state simulated forward under the current policy on
the planning model, for that long in the plant's time (:class:`PlantClock` measures how fast
the plant's simulated time runs against the wall clock: 1 for a real-time plant, 1/S for one
slowed S times).
"""

from __future__ import annotations

import collections

import mujoco

from recede.protocol.state import State

#: Wall seconds of state arrivals :class:`PlantClock` measures its rate over.
CLOCK_WINDOW_S = 0.5
#: The shortest span of arrivals that gives a rate (s): shorter, the rate stays as it was.
CLOCK_MIN_SPAN_S = 0.05


class PlantClock:
    """How fast the plant's simulated time runs, from the states it sends (sim s per wall s).

    Starts at 1 (real time). A state whose time goes back (a reset) starts the measure over.
    """

    def __init__(self) -> None:
        self.rate = 1.0
        self._arrivals: collections.deque[tuple[float, float]] = collections.deque()

    def observe(self, sim_time: float, wall: float) -> None:
        """Notes a state of simulated time ``sim_time`` arriving at wall time ``wall`` (s)."""
        arrivals = self._arrivals
        if arrivals and sim_time < arrivals[-1][0]:
            arrivals.clear()
        arrivals.append((sim_time, wall))
        while len(arrivals) > 2 and wall - arrivals[1][1] >= CLOCK_WINDOW_S:
            arrivals.popleft()
        (sim0, wall0), (sim1, wall1) = arrivals[0], arrivals[-1]
        if wall1 - wall0 >= CLOCK_MIN_SPAN_S:
            self.rate = max(0.0, (sim1 - sim0) / (wall1 - wall0))


def advance(model: mujoco.MjModel, data: mujoco.MjData, state: State, policy,
            seconds: float) -> State:
    """``state`` simulated forward for ``seconds`` under ``policy`` (whole physics steps).

    Args:
        model: the planning model.
        data: scratch data of ``model`` (overwritten).
        state: where to start.
        policy: the plan to follow (``action(time, state)``).
        seconds: simulated time to advance (rounded to ``model``'s timesteps; <= 0: none).

    Returns:
        The state reached (``state`` itself when no step is taken); the task's part of it
        (mocap poses, userdata) is carried over unchanged.
    """
    steps = round(seconds / model.opt.timestep) if seconds > 0 else 0
    if steps <= 0:
        return state
    state.to_data(data)
    mujoco.mj_forward(model, data)
    for _ in range(steps):
        current = State.from_data(data) if policy.uses_state else None
        data.ctrl[:] = policy.action(data.time, current)
        mujoco.mj_step(model, data)
    return State.from_data(data)
