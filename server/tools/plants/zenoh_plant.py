"""A closed-loop bridge over Zenoh: a local simulation that streams its state and applies actions.

:class:`ZenohPlant` is what a simulator or robot does without gRPC in the loop: at every physics
step it publishes its physics on ``recede/<server>/<agent>/in/state``, applies the action the
server publishes on ``.../action`` and adopts the task state (goals, resets) from the server's
post-transition state on ``.../state``. The server plans in the background all along. gRPC is
used once, to create the agent and start planning (and for :meth:`~RemotePlant.set_state`).

Ownership is :mod:`~.grpc_plant`'s: the plant sends only ``time``, ``qpos``, ``qvel`` and
``act``; the server's transition owns ``mocap_pos``, ``mocap_quat`` and ``userdata``, and the plant
adopts them, with any reset, from the ``state`` sample answering a state it sent (matched by
time, in the order sent: see :class:`~.grpc_plant.Answers`). Waiting (the default), each
step waits for both answers to its state; in real time the plant never waits and adopts the
newest answer that has arrived, a few steps late.

It offers what :func:`recede.server.tools.demo.run_closed_loop` drives (like
:class:`~.grpc_plant.RemotePlant`), so ``recede demo TASK --server ADDRESS --zenoh``
reports exactly like a local demo.
"""

from __future__ import annotations

import time as _time
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from recede.client.agent import RemoteAgent
from recede.client.stream import Streams
from recede.protocol.messages import state_fields_message
from recede.protocol.streams import agent_of
from recede.server.tools.plants.grpc_plant import RemotePlant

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
        realtime: pace the loop to wall-clock time, as a robot's control loop runs: the plant
            sends its state after every physics step, never waits, and evaluates the newest policy
            received on the ``policy`` stream at every physics step (with ``policy=False``: the
            latest action received, sending its state every physics step); the task state is
            the latest answer received.
        timeout: seconds a step waits for the action (and state) answering its state.
        policy: in real time, evaluate the streamed policy locally (see ``realtime``). Without
            ``realtime`` the plant runs in lockstep (each physics step's state answered by its
            action) either way.
        slowdown: with ``realtime``, run at ``1 / slowdown`` of real time (see
            :class:`~recede.server.tools.plants.grpc_plant.RemotePlant`).

    Attributes:
        round_trips: seconds from publishing a state to its action's arrival, per waited step.
        awaited: states whose answer the plant waited for (round trips over Zenoh).
    """

    transport = "zenoh"

    def __init__(self, client: RemoteAgent, task: Task, streams: Streams,
                 realtime: bool = False, timeout: float = ACTION_TIMEOUT, policy: bool = True,
                 slowdown: float = 1.0):
        self.streams = streams
        self.timeout = timeout
        self._agent_id = agent_of(client.stream_key)[1]
        streamed = policy and realtime
        self._actions = None if streamed else streams.subscribe(self._agent_id, "action",
                                                                latest=True)
        self._policies = streams.subscribe(self._agent_id, "policy") if streamed else None
        self._states = streams.subscribe(self._agent_id, "state", latest=True)
        self._action = np.zeros(task.model.nu)
        self.round_trips: list[float] = []
        self.awaited = 0
        streams.wait_for_input(self._agent_id, timeout)
        super().__init__(client, task, background=True, realtime=realtime, policy=streamed,
                         slowdown=slowdown)
        if streamed:  # the stream publishes after an iteration: start from the current one
            self._fetch_policy()
        self._start_clock()  # after the waits above: a paced plant must not start behind

    def planner_step(self, iterations: int = 1) -> None:
        """The server plans in the background: the plant adopts the newest answer it has.

        Its states go out with every physics step (:meth:`step`), in every mode.
        """
        if self.uses_policy:
            self._adopt_arrived()

    def get_action(self) -> np.ndarray:
        """The newest policy's action at the plant's time and state (or the last action)."""
        if self.uses_policy:
            self._take_newer_policy()
            return self._evaluate()
        return self._action

    def _take_newer_policy(self) -> None:
        """Takes the newest policy that has arrived on the stream (never waits)."""
        try:
            self._policy = self._policies.get(timeout=0.0)
        except TimeoutError:
            pass

    def _publish(self) -> float:
        """Publishes the plant's physics; returns when (``perf_counter``)."""
        d = self.data
        self.answers.sent(d)
        sent = _time.perf_counter()
        self.streams.publish_state(self._agent_id, state_fields_message(
            d.time, qpos=d.qpos, qvel=d.qvel, act=d.act))
        self.states_sent += 1
        return sent

    def _adopt_arrived(self) -> None:
        """Adopts the newest answer that has arrived, if it is current (never waits)."""
        try:
            answer = self._states.get(timeout=0.0)
        except TimeoutError:
            return
        self.answers.adopt(answer, self.data)

    def _exchange(self) -> np.ndarray:
        """Publishes the state and returns the action for it."""
        d = self.data
        if self.realtime:  # never wait: use whatever arrived last
            self._adopt_arrived()
            self._publish()
            try:
                return self._actions.get(timeout=0.0).action
            except TimeoutError:
                return self._action
        time = float(d.time)
        sent = self._publish()
        end = sent + self.timeout
        while True:
            sample = self._wait(self._actions, end, time, sent)
            if sample.time == time:
                self.round_trips.append(_time.perf_counter() - sent)
                self.awaited += 1
                break
        # The server publishes its post-transition state just before the action for it.
        while True:
            answer = self._wait(self._states, end, time, sent)
            self.answers.adopt(answer, d)
            if answer.time == time:
                return sample.action

    def _wait(self, subscription, end: float, time: float, sent: float):
        """The next sample received after ``sent``, by ``end``, or an error naming ``time``."""
        try:
            return subscription.get(timeout=max(end - _time.perf_counter(), 0.0),
                                    newer_than=sent)
        except TimeoutError:
            raise RuntimeError(
                f"no answer for t = {time:.4f} s on {subscription.key} within "
                f"{self.timeout:g} s (is the server planning, and its Zenoh reachable?)"
            ) from None

    def step(self):
        """One physics step with the server's action for the current state."""
        self._action = self.get_action() if self.uses_policy else np.asarray(self._exchange())
        self.data.ctrl[:] = self._action
        mujoco.mj_step(self.model, self.data)
        if self.uses_policy:  # the newest state for the next iteration, waiting for nothing
            self._publish()
        self._pace()
        return self.state

    def traffic(self) -> dict[str, int]:
        """What the plant has sent: gRPC calls and awaited Zenoh answers are round trips."""
        return {"round_trips": self.calls + self.awaited, "states_sent": self.states_sent}

    def close(self) -> None:
        """Stops background planning and the subscriptions."""
        for subscription in (self._actions, self._policies, self._states):
            if subscription is not None:
                subscription.close()
        super().close()
