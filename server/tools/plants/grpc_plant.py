"""Closed loop against a remote agent: a local MuJoCo plant that a server plans for.

:class:`RemotePlant` runs the task's model locally (the plant) and asks a remote agent for the
plan: at each control step it sends its state (``SetState``; the server runs the task's
transition on it), plans (``PlannerStep``, or lets the server plan continuously) and fetches the
policy (``GetPolicy``), which it evaluates itself at every physics step with the server's own
code (:mod:`recede.protocol.policy`): no network round trip sits inside the physics loop. With
``policy=False`` it asks ``GetAction`` at every physics step instead, as MJPC's clients do. It
offers what
:func:`recede.server.tools.demo.run_closed_loop` drives, so a remote run reports exactly like a
local ``recede demo``.

Who owns what (every mode: gRPC per control step, in the background, in real time, and the Zenoh
plant of :mod:`recede.server.tools.plants.zenoh_plant`):

* the plant owns its **physics**: ``time``, ``qpos``, ``qvel``, ``act``. It sends only these with
  every state;
* the server owns the **task state**: ``mocap_pos``, ``mocap_quat``, ``userdata`` (where tasks
  keep their goals and counters). The plant never sends its copy (a stale copy would undo what the
  transition did), and adopts the server's from every answer: the post-transition state that
  ``SetState`` returns, or that the server publishes on its ``state`` stream;
* a transition may also **reset** physics (e.g. put a dropped object back). The plant adopts the
  entries of ``qpos``/``qvel``/``act`` that the server's answer changed from the state it sent,
  and keeps the rest of its own (it may have stepped on while the answer travelled);
* the plant may set any part itself with :meth:`RemotePlant.set_state` (e.g. to move a goal):
  that is sent at once and the answers to states it sent before are ignored from then on.

Answers are matched to the states the plant sent by their time (the server echoes it) and taken
in the order the plant sent them (:class:`Answers`): an answer older than one already adopted, or
older than the plant's latest reset, never rolls the plant back.
"""

from __future__ import annotations

import collections
import math
import time as _time
from types import SimpleNamespace
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from recede.client.agent import RemoteAgent
from recede.protocol.home import reset_to_home
from recede.protocol.state import State
from recede.server.engine.cost import term_values
from recede.server.engine.parameters import CostConfig
from recede.server.engine.task import Rollout

if TYPE_CHECKING:
    from recede.server.engine.task import Task


#: The plant's own fields, sent with every state (with ``time``).
PHYSICS_FIELDS = ("qpos", "qvel", "act")
#: The server's task state, adopted from its answers and sent only when the plant sets it.
TASK_FIELDS = ("mocap_pos", "mocap_quat", "userdata")
# States remembered while their answers may still come (a Zenoh plant sends one per physics
# step and adopts answers within milliseconds; this bounds memory if the server never answers).
_MAX_PENDING = 4096


class Answers:
    """Matches the server's post-transition states to the states the plant sent, and adopts them.

    :meth:`sent` records each state before it goes out; :meth:`adopt` applies an answer (a
    :class:`~recede.protocol.state.State` the server returned or streamed) to the plant's data:
    the task state (:data:`TASK_FIELDS`) whole, and of the physics only what the transition
    changed from the state sent (a reset). Only an answer to a recorded state is adopted; it
    supersedes the answers to the states sent before it, and a reset (the plant's own, see
    :meth:`restart`, or one it adopted) every answer to a state sent before the reset: answers
    are never taken out of order, and the answers to states the plant sent before a reset
    reached it do not undo the reset.

    Attributes:
        adopted: answers adopted.
        resets: adopted answers whose transition changed the physics.
    """

    def __init__(self) -> None:
        # time -> physics sent, in the order sent: answers still awaited
        self._pending: collections.OrderedDict[float, tuple] = collections.OrderedDict()
        self.adopted = 0
        self.resets = 0

    def sent(self, data: mujoco.MjData) -> None:
        """Records the physics of a state about to be sent."""
        time = float(data.time)
        self._pending[time] = (data.qpos.copy(), data.qvel.copy(), data.act.copy())
        self._pending.move_to_end(time)
        while len(self._pending) > _MAX_PENDING:
            self._pending.popitem(last=False)

    def restart(self) -> None:
        """The plant set its own state: answers to the states sent so far are stale."""
        self._pending.clear()

    def adopt(self, answer: State, data: mujoco.MjData) -> bool:
        """Applies the server's answer to ``data`` if it is current; returns whether it did."""
        time = float(answer.time)
        if time not in self._pending:
            return False  # not an answer to a state sent since the last reset, or superseded
        while True:  # this answer supersedes those to the states sent before it
            sent_time, physics = self._pending.popitem(last=False)
            if sent_time == time:
                break
        for name in TASK_FIELDS:
            value, mine = getattr(answer, name), getattr(data, name)
            if value.size == mine.size:
                mine[:] = value.reshape(mine.shape)
        reset = False
        for name, before in zip(PHYSICS_FIELDS, physics):
            after = getattr(answer, name)
            if after.shape != before.shape:
                continue
            changed = after != before
            if changed.any():
                getattr(data, name)[changed] = after[changed]
                reset = True
        self.adopted += 1
        if reset:  # the states sent since were sent before the reset reached the plant
            self.resets += 1
            self._pending.clear()
        return True


class RemotePlant:
    """A local plant of ``task`` under a remote agent's control.

    Args:
        client: the remote agent (its task must match ``task``).
        task: the task, built locally (model, residual, success criterion).
        background: the server plans continuously; ``planner_step`` then only sends the state
            (and fetches the policy).
        realtime: pace the loop to wall-clock time (sleep when ahead).
        slowdown: with ``realtime``, run the plant at ``1 / slowdown`` of real time: the server
            gets ``slowdown`` times the wall time to plan each simulated second, as on a
            machine ``slowdown`` times faster (the speed a task needs; 1 is real time).
        policy: evaluate the server's policy locally (fetched once per control step); False:
            one ``GetAction`` per physics step.

    Attributes:
        calls: gRPC calls the plant made (each a round trip), for the run's summary.
        states_sent: states the plant sent.
        answers: what it adopted of the server's answers (:class:`Answers`).
    """

    transport = "grpc"

    def __init__(self, client: RemoteAgent, task: Task, background: bool = False,
                 realtime: bool = False, policy: bool = True, slowdown: float = 1.0):
        if not (math.isfinite(slowdown) and slowdown > 0):
            raise ValueError(f"slowdown must be a finite number > 0, got {slowdown}")
        self.client, self.task, self.model = client, task, task.model
        self.background, self.realtime, self.slowdown = background, realtime, float(slowdown)
        self.uses_policy = policy
        self._policy = None  # the server's policy, fetched after each control step's state
        self._applied_age: float | None = None  # its age when last evaluated (s)
        self.calls = self.states_sent = 0
        self.answers = Answers()
        self.data = mujoco.MjData(self.model)
        reset_to_home(self.model, self.data)
        settings = client.get_planner_settings()
        self.settings = SimpleNamespace(timestep=settings["settings"]["agent_timestep"][0])
        self.planner = SimpleNamespace(name=settings["planner"])
        # The local task's cost terms judge the plant, as a local demo does.
        defaults = CostConfig.defaults(task.spec)
        weights = client.get_cost_weights()
        config = defaults.with_weights(task.spec, weights)
        self.config = config.with_parameters(task.spec, client.get_task_parameters())
        self._push_state()  # the plant's physics; the server's task state comes back
        if background:
            client.start_planning()
        self._start_clock()

    def _start_clock(self) -> None:
        """Starts the plant's pacing clock (a subclass that waits on setup restarts it after)."""
        self._wall_start, self._sim_start = _time.perf_counter(), self.data.time

    @property
    def state(self) -> State:
        """The local plant's state."""
        return State.from_data(self.data)

    def _push_state(self, **task_state: np.ndarray) -> None:
        """Sends the physics (and ``task_state`` the plant sets) and adopts the answer."""
        d = self.data
        self.answers.sent(d)
        after = self.client.set_state(time=d.time, qpos=d.qpos, qvel=d.qvel, act=d.act,
                                      **task_state)
        self.calls += 1
        self.states_sent += 1
        # The server ran the task's transition: adopt what it changed (goals, or a reset).
        self.answers.adopt(after, d)

    def set_state(self, **fields: object) -> State:
        """Sets part of the plant's state here and on the server, at once (as ``SetState``).

        The way for the plant to change what the server owns (e.g. move a goal: ``mocap_pos``),
        or to move its own physics between steps. The server's transition runs on it, and the
        plant adopts the answer; answers to states sent before are ignored from then on.

        Args:
            **fields: any of ``time``, ``qpos``, ``qvel``, ``act``, ``mocap_pos``,
                ``mocap_quat``, ``userdata``.

        Returns:
            The plant's state afterwards.
        """
        unknown = set(fields) - {"time", *PHYSICS_FIELDS, *TASK_FIELDS}
        if unknown:
            raise TypeError(f"set_state: unknown field(s) {', '.join(sorted(unknown))}")
        d = self.data
        given = {k: np.asarray(v, dtype=float) for k, v in fields.items() if v is not None}
        for name, value in given.items():
            if name == "time":
                d.time = float(value)
            else:
                getattr(d, name)[:] = value.reshape(getattr(d, name).shape)
        mujoco.mj_forward(self.model, d)
        self.answers.restart()
        self._push_state(**{k: v for k, v in given.items() if k in TASK_FIELDS})
        return self.state

    def planner_step(self, iterations: int = 1) -> None:
        """Sends the state and plans (or, planning in the background, just sends the state).

        Then, evaluating the policy locally, fetches it (the plan for the state just sent, or
        the background planner's latest).
        """
        self._push_state()
        if not self.background:
            self.client.planner_step(iterations)
            self.calls += 1
        if self.uses_policy:
            self._fetch_policy()

    def _fetch_policy(self) -> None:
        self._policy = self.client.get_policy()
        self.calls += 1

    def get_action(self) -> np.ndarray:
        """The remote policy's action at the plant's time (and state, for feedback policies)."""
        if self.uses_policy:
            if self._policy is None:
                self._fetch_policy()
            return self._evaluate()
        action = self.client.get_action(time=self.data.time)
        self.calls += 1
        return action

    def _evaluate(self) -> np.ndarray:
        """The policy's action at the plant's time and state, noting the policy's age then."""
        policy = self._policy
        self._applied_age = policy.age() if policy.published else None
        return policy.action(self.data.time, self.data)

    def plan_age(self) -> tuple[float | None, int | None]:
        """How old the policy was when the plant last evaluated it for an action.

        Returns:
            Seconds since the server published it (wall clock), and None (the server's newer
            iterations are not known here); ``(None, None)`` asking ``GetAction`` per step, or
            before the first plan.
        """
        return self._applied_age, None

    def step(self) -> State:
        """One plant step with the remote action (paced to real time if asked)."""
        self.data.ctrl[:] = self.get_action()
        mujoco.mj_step(self.model, self.data)
        self._pace()
        return self.state

    def _pace(self) -> None:
        """With ``realtime``, sleeps while the plant is ahead of its (slowed) wall clock."""
        if self.realtime:
            ahead = ((self.data.time - self._sim_start) * self.slowdown
                     - (_time.perf_counter() - self._wall_start))
            if ahead > 0:
                _time.sleep(ahead)

    # -- what a run's summary reports ----------------------------------------------------------

    def server_iterations(self) -> int:
        """The planner iterations the server has run for this agent (its ``PlannerStats``)."""
        return int(self.client.planner_stats().iterations)

    def traffic(self) -> dict[str, int]:
        """What the plant has sent so far.

        Returns:
            ``round_trips``: requests it waited on an answer for (gRPC calls; for a Zenoh plant
            also the states whose action it awaited); ``states_sent``: states it sent.
        """
        return {"round_trips": self.calls, "states_sent": self.states_sent}

    def cost_term_values(self) -> dict[str, float]:
        """Each term's unweighted norm at the plant's state (computed locally)."""
        mujoco.mj_forward(self.model, self.data)
        r = self.task.residuals(Rollout.from_data(self.model, self.data), self.config.params)
        values = term_values(self.task.spec.terms, r[0, 0])
        return {t.name: float(v) for t, v in zip(self.task.spec.terms, values)}

    def close(self) -> None:
        """Stops background planning on the server."""
        if self.background:
            self.client.stop_planning()
