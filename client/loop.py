"""Closed loop against a remote agent: a local MuJoCo plant that a server plans for.

:class:`RemotePlant` runs the task's model locally (the plant) and asks a remote agent for the
plan: at each control step it sends its state (``SetState``; the server's transition may move
goals, which the plant adopts), plans (``PlannerStep``, or reads the background plan when the
server plans continuously) and then applies ``GetAction`` at every physics step. It offers what
:func:`recede.server.tools.demo.run_closed_loop` drives, so a remote run reports exactly like a
local ``recede demo``.
"""

from __future__ import annotations

import time as _time
from types import SimpleNamespace
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from recede.client.agent import Agent as RemoteAgent
from recede.protocol.state import State

if TYPE_CHECKING:
    from recede.server.engine.task import Task

HOME_KEYFRAME = "home"


class RemotePlant:
    """A local plant of ``task`` under a remote agent's control.

    Args:
        client: the remote agent (its task must match ``task``).
        task: the task, built locally (model, residual, success criterion).
        background: the server plans continuously; ``planner_step`` then only sends the state.
        realtime: pace the loop to wall-clock time (sleep when ahead).
    """

    def __init__(self, client: RemoteAgent, task: Task, background: bool = False,
                 realtime: bool = False):
        self.client, self.task, self.model = client, task, task.model
        self.background, self.realtime = background, realtime
        self.data = mujoco.MjData(self.model)
        key = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEYFRAME)
        if key >= 0:
            mujoco.mj_resetDataKeyframe(self.model, self.data, key)
        mujoco.mj_forward(self.model, self.data)
        settings = client.get_planner_settings()
        self.settings = SimpleNamespace(timestep=settings["settings"]["agent_timestep"][0])
        self.planner = SimpleNamespace(name=settings["planner"])
        # The local task's cost terms judge the plant (as a local demo does): the engine is
        # imported here, by the one helper that evaluates a residual, not by the client.
        from recede.server.engine.parameters import CostConfig

        defaults = CostConfig.defaults(task.spec)
        weights = client.get_cost_weights()
        config = defaults.with_weights(task.spec, weights)
        self.config = config.with_parameters(task.spec, client.get_task_parameters())
        self._push_state()
        if background:
            client.start_planning()
        self._wall_start, self._sim_start = _time.perf_counter(), self.data.time

    @property
    def state(self) -> State:
        """The local plant's state."""
        return State.from_data(self.data)

    def _push_state(self) -> None:
        d = self.data
        after = self.client.set_state(time=d.time, qpos=d.qpos, qvel=d.qvel, act=d.act,
                                      mocap_pos=d.mocap_pos, mocap_quat=d.mocap_quat,
                                      userdata=d.userdata)
        # The server ran the task's transition: adopt what it changed (goals, or a reset).
        after.to_data(d)

    def planner_step(self, iterations: int = 1) -> None:
        """Sends the state and plans (or, planning in the background, just sends the state)."""
        self._push_state()
        if not self.background:
            self.client.planner_step(iterations)

    def get_action(self) -> np.ndarray:
        """The remote policy's action at the plant's time."""
        return self.client.get_action(time=self.data.time)

    def step(self) -> State:
        """One plant step with the remote action (paced to real time if asked)."""
        self.data.ctrl[:] = self.get_action()
        mujoco.mj_step(self.model, self.data)
        self._pace()
        return self.state

    def _pace(self) -> None:
        """With ``realtime``, sleeps while the plant is ahead of the wall clock."""
        if self.realtime:
            ahead = (self.data.time - self._sim_start) - (_time.perf_counter() - self._wall_start)
            if ahead > 0:
                _time.sleep(ahead)

    def cost_term_values(self) -> dict[str, float]:
        """Each term's unweighted norm at the plant's state (computed locally)."""
        from recede.server.engine.cost import term_values
        from recede.server.engine.task import Rollout

        mujoco.mj_forward(self.model, self.data)
        r = self.task.residuals(Rollout.from_data(self.model, self.data), self.config.params)
        values = term_values(self.task.spec.terms, r[0, 0])
        return {t.name: float(v) for t, v in zip(self.task.spec.terms, values)}

    def close(self) -> None:
        """Stops background planning on the server."""
        if self.background:
            self.client.stop_planning()
