"""A local plant on one gRPC ``Control`` call: its state every physics step, no round trips.

:class:`ControlPlant` is :class:`~recede.server.tools.plants.grpc_plant.RemotePlant` with the
server planning in the background and one bidirectional stream instead of a SetState and a
GetPolicy per control step: after every physics step it sends its state on the stream (never
waiting), and before every step it evaluates the newest policy the server has streamed back, and
adopts the task state that came with it (the same ownership rules, :class:`Answers`). Only a
state the plant sets itself (:meth:`set_state`, e.g. a goal it moves) goes out as a SetState.
"""

from __future__ import annotations

import mujoco

from recede.client.agent import RemoteAgent
from recede.protocol.state import State
from recede.server.engine.task import Task
from recede.server.tools.plants.grpc_plant import RemotePlant

#: Seconds to wait for the first policy on a new Control call.
FIRST_POLICY_TIMEOUT_S = 10.0


class ControlPlant(RemotePlant):
    """A local plant of ``task`` under a remote agent, on a Control call.

    Args:
        client: the remote agent (its task must match ``task``).
        task: the task, built locally.
        realtime: pace the loop to wall-clock time.
        slowdown: with ``realtime``, run at ``1 / slowdown`` of real time.
        timeout: seconds to wait for the first policy.
    """

    transport = "grpc"

    def __init__(self, client: RemoteAgent, task: Task, realtime: bool = False,
                 slowdown: float = 1.0, timeout: float = FIRST_POLICY_TIMEOUT_S):
        self._control = None  # until it opens, states go out as SetState (the first one)
        super().__init__(client, task, background=True, realtime=realtime, policy=True,
                         slowdown=slowdown)
        self._control = client.control()
        try:
            self._policy, _ = self._control.wait(timeout)
        except BaseException:
            self._control.close()
            raise
        # The plant's clock starts now that it can run: counted from before the wait, a paced
        # plant would run unpaced until it caught up with the time the wait took.
        self._start_clock()

    def _push_state(self, **task_state) -> None:
        """Sends the physics on the stream (a SetState when the plant sets task state)."""
        if self._control is None or task_state:
            super()._push_state(**task_state)
            return
        d = self.data
        self.answers.sent(d)
        self._control.send(time=d.time, qpos=d.qpos, qvel=d.qvel, act=d.act)
        self.states_sent += 1

    def _take_newest(self) -> None:
        """Takes the newest policy and task state the stream brought (never waits)."""
        newest = self._control.newest()
        if newest is not None:
            self._policy, state = newest
            self.answers.adopt(state, self.data)

    def planner_step(self, iterations: int = 1) -> None:
        """Nothing to ask: the server plans in the background and the stream brings its plans."""
        self._take_newest()

    def get_action(self):
        """The newest policy's action at the plant's time and state."""
        self._take_newest()
        return self._evaluate()

    def step(self) -> State:
        """One physics step under the newest policy; then its state goes out on the stream."""
        self.data.ctrl[:] = self.get_action()
        mujoco.mj_step(self.model, self.data)
        self._push_state()
        self._pace()
        return self.state

    def close(self) -> None:
        """Ends the Control call and background planning."""
        if self._control is not None:
            self._control.close()
        super().close()
