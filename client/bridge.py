"""A closed-loop bridge over Zenoh: a local simulation that streams its state and applies actions.

:class:`ZenohPlant` is what a simulator or robot does without gRPC in the loop: at every physics
step it publishes its state on ``recede/<server>/<agent>/in/state``, waits for the action the
server publishes for that state on ``.../action`` and applies it. The server plans in the
background all along. gRPC is used once, to create the agent and start planning.

It offers what :func:`recede.server.tools.demo.run_closed_loop` drives (like
:class:`recede.client.loop.RemotePlant`), so ``recede demo TASK --server ADDRESS --zenoh``
reports exactly like a local demo.
"""

from __future__ import annotations

import time as _time
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from recede.client.agent import Agent as RemoteAgent
from recede.client.loop import RemotePlant
from recede.client.stream import Streams, state_message

if TYPE_CHECKING:
    from recede.server.engine.task import Task

# How long a step waits for the action answering its state before giving up (s).
ACTION_TIMEOUT = 5.0


class ZenohPlant(RemotePlant):
    """A local plant of ``task`` that exchanges states and actions with its agent over Zenoh.

    Args:
        client: the remote agent (creates and configures it over gRPC).
        task: the task, built locally.
        streams: a Zenoh session on the agent's server (``client.open_streams()``).
        realtime: pace the loop to wall-clock time; the action is then the latest one received
            rather than waited for, as a robot's control loop would use it.
        timeout: seconds a step waits for the action answering its state.
    """

    def __init__(self, client: RemoteAgent, task: Task, streams: Streams,
                 realtime: bool = False, timeout: float = ACTION_TIMEOUT):
        self.streams = streams
        self.timeout = timeout
        self._agent_id = client.stream_key.split("/")[2]
        self._actions = streams.subscribe(self._agent_id, "action", latest=True)
        self._states = streams.subscribe(self._agent_id, "state", latest=True)
        self._action = np.zeros(task.model.nu)
        self.round_trips: list[float] = []
        streams.wait_for_input(self._agent_id, timeout)
        super().__init__(client, task, background=True, realtime=realtime)

    def planner_step(self, iterations: int = 1) -> None:
        """The server plans in the background: nothing to ask for."""

    def get_action(self) -> np.ndarray:
        """The last action received."""
        return self._action

    def _exchange(self) -> np.ndarray:
        """Publishes the state and returns the action for it."""
        d = self.data
        sent = _time.perf_counter()
        self.streams.publish_state(self._agent_id, state_message(
            d.time, qpos=d.qpos, qvel=d.qvel, act=d.act, mocap_pos=d.mocap_pos,
            mocap_quat=d.mocap_quat, userdata=d.userdata))
        if self.realtime:  # never wait: use whatever arrived last
            try:
                return self._actions.get(timeout=0.0).action
            except TimeoutError:
                return self._action
        end = sent + self.timeout
        while True:
            left = end - _time.perf_counter()
            try:
                sample = self._actions.get(timeout=max(left, 0.0), newer_than=sent)
            except TimeoutError:
                raise RuntimeError(
                    f"no action for t = {d.time:.4f} s on {self._actions.key} within "
                    f"{self.timeout:g} s (is the server planning, and its Zenoh reachable?)"
                ) from None
            if sample.time == d.time:
                self.round_trips.append(_time.perf_counter() - sent)
                self._adopt_goals(d.time)
                return sample.action

    def _adopt_goals(self, time: float) -> None:
        # The server's transition may have moved goals (mocap, userdata) or reset the state.
        try:
            state = self._states.get(timeout=0.0)
        except TimeoutError:
            return
        if state.time == time and state.qpos.size == self.data.qpos.size:
            state.to_data(self.data)

    def step(self):
        """One physics step with the action the server sent for the current state."""
        self._action = np.asarray(self._exchange())
        self.data.ctrl[:] = self._action
        mujoco.mj_step(self.model, self.data)
        self._pace()
        return self.state

    def close(self) -> None:
        """Stops background planning and the subscriptions."""
        self._actions.close()
        self._states.close()
        super().close()
