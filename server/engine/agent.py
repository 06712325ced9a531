"""The in-process agent: one task, one planner and one plant state.

This is the object the gRPC servicer and the Zenoh publisher adapt; it knows nothing of either.
It mirrors MJPC's agent service:

* the plant is the task's model with its own timestep; planning uses a copy with
  ``agent_timestep`` and ``agent_integrator``;
* ``set_state`` writes the state, runs ``mj_forward`` and the task's transition;
* ``planner_step`` runs planner iterations from the latest state under the latest cost snapshot;
* ``get_action`` reads the last published policy without waiting for a running iteration;
* ``step`` advances the plant one physics step with the policy (after the transition);
* weights, parameters and mode are swapped in as a whole new :class:`CostConfig` between
  iterations, so an iteration never sees half of a change.

Thread safety: every method may be called from any thread. State and configuration changes are
serialised by one lock; planner iterations by another, so actions and state stay readable while
an iteration runs.

Listeners (:class:`AgentListener`, e.g. the Zenoh publisher) hear of every state change and every
planner iteration, in order, on the thread that caused it.

The agent composes smaller parts: :mod:`~recede.server.engine.planning` builds the planning model
and planner, :mod:`~recede.server.engine.background` runs background planning,
:mod:`~recede.server.engine.listeners` holds the listeners, and
:func:`~recede.server.engine.state.check_state_fields` validates incoming states.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import threading
import time
from collections.abc import Mapping, Sequence

import mujoco
import numpy as np

from recede.protocol.home import reset_to_home
from recede.server.engine.background import (
    BACKGROUND_RESERVED_CPUS,
    BackgroundPlanner,
    PlanningScheduler,
    shared_scheduler,
)
from recede.server.engine.cost import term_values
from recede.server.engine.errors import CancelledError, InvalidArgumentError, OutOfRangeError
from recede.server.engine.limits import (
    MAX_AVERAGING_STEPS,
    MAX_ITERATIONS_PER_CALL,
    MAX_STEPS_PER_CALL,
    MAX_TIME,
)
from recede.server.engine.listeners import AgentListener, Listeners
from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners import (
    IterationStats,
    Planner,
    StampedPolicy,
    Trajectory,
    settings_numerics,
)
from recede.server.engine.planning import build_planning
from recede.server.engine.prediction import PlantClock, advance
from recede.server.engine.registry import load_task
from recede.server.engine.settings import AgentSettings, to_numerics
from recede.server.engine.spec import SelectionParameter
from recede.server.engine.state import State, check_mocap_poses, check_state_fields
from recede.server.engine.task import Rollout, Task

__all__ = ["Agent", "AgentListener"]

# Simulated steps between two checks of an averaged GetAction's cancellation (about 30 ms).
_CANCEL_CHECK_STEPS = 1000


def _count(name: str, value: object, most: int) -> int:
    """``value`` as a whole number in ``[1, most]``.

    Raises:
        InvalidArgumentError: not a whole number >= 1.
        OutOfRangeError: above ``most``.
    """
    whole = isinstance(value, numbers.Real) and not isinstance(value, bool) and (
        math.isfinite(value) and int(value) == value)
    if not whole or value < 1:
        raise InvalidArgumentError(f"{name}: expected an integer >= 1, got {value}")
    if value > most:
        raise OutOfRangeError(f"{name}: at most {most} in one call, got {int(value)}")
    return int(value)


class Agent:
    """A task, a planner and a plant state.

    Args:
        task: a :class:`Task` or a registered task name.
        planner: planner name or MJPC index; defaults to the task's ``agent_planner``.
        settings: overrides of the task's settings by full numeric name
            (``{"sampling_trajectories": 32, "agent_horizon": 1.0, "task_risk": 0.5}``).
        seed: seeds the planner's and the transition's random generators.
        nthread: rollout threads (None chooses by timing; see :class:`RolloutEngine`).
        reserve_cpus: CPUs background planning leaves free for requests (see
            :meth:`start_planning`); ignored when ``scheduler`` is given.
        scheduler: the threads that run background planning; by default the process's
            scheduler for ``reserve_cpus``, shared with every agent that leaves as many.

    Raises:
        NotFoundError: unknown task or planner.
        InvalidArgumentError: an unknown or invalid setting.
    """

    def __init__(
        self,
        task: Task | str,
        *,
        planner: str | int | None = None,
        settings: Mapping[str, float | Sequence[float]] | None = None,
        seed: int = 0,
        nthread: int | None = None,
        reserve_cpus: int = BACKGROUND_RESERVED_CPUS,
        scheduler: PlanningScheduler | None = None,
    ):
        self.task = load_task(task) if isinstance(task, str) else task
        self.model = self.task.model
        self._data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)
        self._seed = np.random.SeedSequence(seed)
        planner_seed, task_seed = self._seed.spawn(2)
        self._task_rng = np.random.default_rng(task_seed)
        self._nthread = nthread
        if not (isinstance(reserve_cpus, int) and reserve_cpus >= 0):
            raise InvalidArgumentError(
                f"reserve_cpus: expected an integer >= 0, got {reserve_cpus}")
        self._scheduler = scheduler if scheduler is not None else shared_scheduler(reserve_cpus)
        self.reserve_cpus = self._scheduler.reserve_cpus
        self._reserved = 0  # CPUs the planner's rollouts leave to others now
        self._lock = threading.RLock()  # plant data, state and config
        self._plan_lock = threading.Lock()  # planner iterations
        self._stats: IterationStats | None = None
        self._background: BackgroundPlanner | None = None
        self._planning_error: str = ""  # why background planning last stopped, if it failed
        self._closed = False
        self._listeners = Listeners()
        self._sequence = 0  # state changes so far
        self._state_arrived = time.monotonic()  # when the latest state came (for its age)
        self._clock = PlantClock()  # how fast the plant's time runs (agent_predict)
        self.planner: Planner | None = None
        self._build_planner(planner, settings, planner_seed)
        self._config = self._defaults
        self.reset()

    def _build_planner(self, planner, settings, seed: np.random.SeedSequence) -> None:
        """Builds the planning model and planner, then swaps them in (holding no lock)."""
        built = build_planning(self.task, planner, settings, seed, self._nthread)
        old, self.planner = self.planner, built.planner
        self.settings: AgentSettings = built.settings
        self.planning_model = built.model
        self._predicting = mujoco.MjData(built.model)  # scratch for agent_predict
        self._defaults = built.defaults
        if old is not None:
            old.close()

    def set_planner(
        self,
        planner: str | int,
        settings: Mapping[str, float | Sequence[float]] | None = None,
    ) -> None:
        """Switches planner (and settings) at run time; the plan starts over, state is kept.

        Raises:
            NotFoundError, InvalidArgumentError: nothing changes.
        """
        background = self._background is not None
        self.stop_planning()
        with self._plan_lock, self._lock:
            self._build_planner(planner, settings, self._seed.spawn(1)[0])
            self._reserved = 0
            self.planner.reset(self._data.ctrl.copy() if self.model.nu else None)
            self._stats = None
        if background:
            self.start_planning()

    def planner_settings(self) -> dict[str, tuple[float, ...]]:
        """The active planner's and the agent's settings, by full numeric name."""
        out = to_numerics(self.settings, "agent")
        out.update(settings_numerics(type(self.planner), self.planner.settings,
                                     getattr(self.planner.problem, "robust", None)))
        out["task_risk"] = (self._config.risk,)
        return out

    # -- listeners ------------------------------------------------------------------------------

    def add_listener(self, listener: AgentListener) -> None:
        """Adds a listener of state changes and planner iterations."""
        with self._plan_lock, self._lock:
            self._listeners.add(listener)

    def remove_listener(self, listener: AgentListener) -> None:
        """Removes a listener (no error if absent); no call to it starts after this returns."""
        with self._plan_lock, self._lock:
            self._listeners.remove(listener)

    @property
    def sequence(self) -> int:
        """How many state changes the agent has had (reset and every set, update and step)."""
        return self._sequence

    @property
    def versioned_state(self) -> tuple[State, int]:
        """The latest state and its :attr:`sequence`, read together."""
        return self._versioned

    def _state_changed(self, state: State) -> State:
        """Records a new state snapshot and tells the listeners (holding the state lock)."""
        self._state = state
        self._state_arrived = time.monotonic()
        self._clock.observe(state.time, self._state_arrived)
        self._sequence += 1
        self._versioned = (state, self._sequence)
        if self._listeners:
            self._listeners.notify(self, "on_state", state, self._sequence)
        return state

    # -- background planning ---------------------------------------------------------------------

    @property
    def planning(self) -> bool:
        """Whether background planning is running (False once an iteration failed)."""
        return self._background is not None and self._background.alive

    def start_planning(self) -> str:
        """Plans continuously in the background from the latest state (idempotent).

        The iterations run on the agent's :class:`PlanningScheduler`, in turn with those of
        every other agent planning on it, so at most its ``threads`` iterations run at once
        however many agents plan. Its rollouts leave :attr:`reserve_cpus` CPUs free (on machines
        with more), so requests are answered promptly. Keeping one on the project's 2-core
        machine (cartpole, BENCHMARKS.md) moved a SetState + GetAction round trip over gRPC from
        p50 3.0-4.4 / p99 11-14 ms to p50 1.7-2.1 / p99 8.6-9.5 ms, for 25-35 % fewer iterations
        per second. With plants that evaluate the streamed policy (one call per control step),
        keeping none still ran fewer iterations per second on most tasks live, the plant
        sharing the machine (see ``BACKGROUND_RESERVED_CPUS``).

        The rule on failure: an iteration that raises stops background planning (it is logged
        once and listeners hear ``on_planning_failed``); :attr:`planning_error` says why until
        planning starts again. Nothing restarts by itself, since a residual that raised once
        would most likely raise at once again.

        Returns:
            The error that stopped the previous background run ("" if none did); starting
            clears it.
        """
        previous = self._planning_error
        if self._background is not None and not self._background.alive:
            self.stop_planning()  # an iteration failed: start over
        if self._background is None:
            self._planning_error = ""
            self._background = self._scheduler.submit(self._background_iteration)
        return previous

    @property
    def planning_error(self) -> str:
        """Why background planning stopped, if an iteration failed ("" otherwise)."""
        return self._planning_error

    def _background_iteration(self, reserve: int) -> None:
        """One background iteration whose rollouts leave ``reserve`` CPUs to others."""
        if reserve != self._reserved:
            with self._plan_lock:
                self.planner.problem.engine.reserve_cpus(reserve)
                self._reserved = reserve
        try:
            self.planner_step()
        except CancelledError:
            if not self._closed:
                raise
        except BaseException as e:
            self._planning_error = f"{type(e).__name__}: {e}"
            if self._listeners:
                self._listeners.notify(self, "on_planning_failed", self._planning_error)
            raise

    def stop_planning(self) -> None:
        """Stops background planning and waits for the running iteration (idempotent)."""
        background, self._background = self._background, None
        if background is not None:
            background.stop()
            if self._reserved:
                with self._plan_lock:
                    self.planner.problem.engine.reserve_cpus(0)
                    self._reserved = 0

    @property
    def iterations_per_second(self) -> float:
        """Background planning rate over the last second (0 when not planning)."""
        return 0.0 if self._background is None else self._background.rate()

    # -- lifecycle ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Resets the plant to the ``home`` keyframe (if any) and clears the plan.

        Weights, parameters and mode are kept (as MJPC's Reset).
        """
        with self._plan_lock, self._lock:
            home = reset_to_home(self.model, self._data)
            initial = self._data.ctrl.copy() if home and self.model.nu else None
            self.planner.reset(initial)
            self._stats = None
            self._state_changed(State.from_data(self._data))

    def close(self) -> None:
        """Stops background planning and releases the planner's threads.

        Long calls in flight (``planner_step``, ``step``) end at their next iteration or step
        with :class:`CancelledError`; this waits for a running iteration, no longer.
        """
        self._closed = True
        self.stop_planning()
        with self._plan_lock:
            self.planner.close()

    def _check_open(self, done: int, cancel) -> None:
        """Raises CancelledError when the agent closes or ``cancel`` gives a reason."""
        if self._closed:
            raise CancelledError("closed", "the agent was closed", done)
        reason = cancel() if cancel is not None else None
        if reason is not None:
            raise CancelledError(reason, f"stopped after {done}: {reason}", done)

    def __enter__(self) -> Agent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state ----------------------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The latest state snapshot."""
        return self._state

    def set_state(
        self,
        *,
        time: float | None = None,
        qpos: object = None,
        qvel: object = None,
        act: object = None,
        mocap_pos: object = None,
        mocap_quat: object = None,
        userdata: object = None,
    ) -> State:
        """Sets any part of the state; then ``mj_forward`` and the task's transition run.

        Every given field is validated before anything changes: a rejected call leaves the state
        as it was. Mocap quaternions are normalised.

        Returns:
            The new state.

        Raises:
            InvalidArgumentError: naming the field, the expected and the received size, or a
                non-finite value.
        """
        checked = check_state_fields(self.model, time, qpos, qvel, act, mocap_pos, mocap_quat,
                                     userdata)
        with self._lock:
            self._write_state(checked)
            return self._finish_state_change()

    def _write_state(self, checked: dict) -> None:
        d = self._data
        for name, value in checked.items():
            if name == "time":
                d.time = value
            else:
                getattr(d, name)[:] = value

    def _finish_state_change(self) -> State:
        mujoco.mj_forward(self.model, self._data)
        self._transition()
        return self._state_changed(State.from_data(self._data))

    def update(
        self,
        state: Mapping[str, object] | None = None,
        cost_weights: Mapping[str, float] | None = None,
        parameters: Mapping[str, float | int | str] | None = None,
        mode: str | None = None,
        mocap: Mapping[str, tuple[object, object]] | None = None,
    ) -> State:
        """Applies state, weights, parameters, mode and mocap poses together, or nothing.

        Everything is validated first; then all changes land under one lock, so no planner
        iteration or reader sees part of them.

        Args:
            state: ``set_state`` keyword arguments.
            cost_weights: term name to weight.
            parameters: task parameter name to value.
            mode: mode name.
            mocap: mocap body name to ``(pos or None, quat or None)``, applied after ``state``.

        Returns:
            The new state.
        """
        state = dict(state or {})
        checked = check_state_fields(self.model, *(state.pop(k, None) for k in (
            "time", "qpos", "qvel", "act", "mocap_pos", "mocap_quat", "userdata")))
        if state:
            raise InvalidArgumentError(f"state: unknown field(s) {', '.join(state)}")
        poses = check_mocap_poses(self.model, mocap)
        with self._lock:
            config = self._config
            if cost_weights:
                config = config.with_weights(self.task.spec, cost_weights)
            if parameters:
                config = config.with_parameters(self.task.spec, parameters)
            if mode is not None:
                config = config.with_mode(self.task.spec, mode)
            self._write_state(checked)
            for index, pos, quat in poses:
                if pos is not None:
                    self._data.mocap_pos[index] = pos
                if quat is not None:
                    self._data.mocap_quat[index] = quat
            self._config = config
            return self._finish_state_change()

    def _transition(self) -> None:
        """Runs the task's transition on the forwarded plant data (holding the lock)."""
        params = self._config.params
        mode = self.task.transition(self.model, self._data, params, self._task_rng)
        if mode != params.mode_index:
            self._config = self._config.with_mode(self.task.spec, int(mode))

    # -- planning and actions -------------------------------------------------------------------

    def planner_step(self, iterations: int = 1, cancel=None) -> IterationStats:
        """Runs planner iterations from the latest state and cost snapshot.

        Args:
            iterations: how many (1 to ``limits.MAX_ITERATIONS_PER_CALL``).
            cancel: called before each iteration after the first; a string it returns (the
                reason, e.g. ``"deadline"``) stops the call with :class:`CancelledError`.

        Returns:
            The last iteration's statistics.

        Raises:
            CancelledError: ``cancel`` said so, or the agent closed; iterations done so far
                stay published.
        """
        count = _count("iterations", iterations, MAX_ITERATIONS_PER_CALL)
        with self._plan_lock:
            for done in range(count):
                self._check_open(done, cancel if done else None)
                # The start state's age: how stale the plan's start is when planning begins.
                age = time.monotonic() - self._state_arrived
                start = self._predicted_start(age)
                stats = dataclasses.replace(self.planner.optimize(start, self._config),
                                            state_age=age, predicted=start.time - self._state.time)
                self._stats = stats
                if self._listeners:
                    self._listeners.notify(self, "on_iteration", stats)
            return stats

    def _predicted_start(self, age: float) -> State:
        """The state to plan from: the latest, or the one predicted for when the plan will act.

        The prediction (``agent_predict``, background planning only) is
        :func:`~recede.server.engine.prediction.advance` of the latest state.
        """
        if not (self.settings.predict and self._background is not None):
            return self._state
        took = self._stats.total_seconds if self._stats is not None else 0.0
        # At most half the horizon ahead: a plan must still cover the plant's present.
        lead = min(self._clock.rate * (age + took), 0.5 * self.settings.horizon)
        return advance(self.planning_model, self._predicting, self._state, self.planner.policy,
                       lead)

    @property
    def stats(self) -> IterationStats | None:
        """Statistics of the last planning iteration (None before the first)."""
        return self._stats

    def stamped_policy(self, previous: bool = False) -> StampedPolicy:
        """The published policy with the iteration and wall time that published it.

        Args:
            previous: the policy published before it instead (``use_previous_policy``).
        """
        planner = self.planner
        return planner.previous_stamped_policy if previous else planner.stamped_policy

    @property
    def planner_name(self) -> str:
        """The active planner's registry name."""
        return self.planner.name

    def candidate_traces(self) -> np.ndarray:
        """The last iteration's candidates' trace paths (see ``Planner.candidate_traces``)."""
        return self.planner.candidate_traces()

    def get_action(
        self,
        time: float | None = None,
        averaging_duration: float = 0.0,
        nominal_action: bool = False,
        use_previous_policy: bool = False,
        cancel=None,
    ) -> np.ndarray:
        """The policy's action; never waits for a running planner iteration.

        Args:
            time: absolute time (s); defaults to the state's time.
            averaging_duration: if > 0, the mean action over ``[time, time + duration)`` at the
                plant's timestep, simulating the plant from the current state for feedback
                policies (the state is not changed).
            nominal_action: ignore state feedback (the open-loop plan).
            use_previous_policy: use the policy from before the last iteration.
            cancel: asked during a long averaging simulation whether to stop (see
                :meth:`planner_step`).

        Returns:
            ``(nu,)`` the action, within the control range.
        """
        state = self._state
        t = state.time if time is None else float(time)
        duration = float(averaging_duration)
        if not math.isfinite(t):
            raise InvalidArgumentError(f"time: must be finite, got {t}")
        if abs(t) > MAX_TIME:
            raise OutOfRangeError(f"time: must lie within +-{MAX_TIME:g} s, got {t:g}")
        if not (math.isfinite(duration) and duration >= 0.0):
            raise InvalidArgumentError(
                f"averaging_duration: must be finite and >= 0, got {duration}"
            )
        policy = self.planner.previous_policy if use_previous_policy else self.planner.policy
        if duration == 0.0:
            return policy.action(t, None if nominal_action else state)
        dt = self.model.opt.timestep
        if duration / dt - 1e-9 > MAX_AVERAGING_STEPS:  # before ceil, which overflows on inf
            raise OutOfRangeError(
                f"averaging_duration: at most {MAX_AVERAGING_STEPS * dt:g} s "
                f"({MAX_AVERAGING_STEPS} plant steps), got {duration}"
            )
        steps = max(1, math.ceil(duration / dt - 1e-9))
        if nominal_action or not policy.uses_state:
            return policy.actions(t + np.arange(steps) * dt).mean(axis=0)
        return self._averaged_feedback_action(policy, state, t, steps, cancel)

    def _averaged_feedback_action(self, policy, state: State, t: float, steps: int,
                                  cancel=None) -> np.ndarray:
        # Closed-loop simulation of a feedback policy on scratch data (an API call, not a
        # planner's inner loop). Transitions are not run, as in MJPC.
        with self._lock:
            d = self._scratch
            mujoco.mj_resetData(self.model, d)
            state.to_data(d)
            d.time = t
            total = np.zeros(self.model.nu)
            for k in range(steps):
                if k and k % _CANCEL_CHECK_STEPS == 0:
                    self._check_open(k, cancel)
                a = policy.action(d.time, State.from_data(d))
                total += a
                d.ctrl[:] = a
                mujoco.mj_step(self.model, d)
            return total / steps

    def step(self, use_previous_policy: bool = False, steps: int = 1, cancel=None) -> State:
        """Advances the plant by physics steps: transition, action from the policy, ``mj_step``.

        Args:
            use_previous_policy: act with the policy from before the last iteration (to simulate
                planning delay).
            steps: how many (1 to ``limits.MAX_STEPS_PER_CALL``).
            cancel: called between steps; a reason it returns stops the call (see
                :meth:`planner_step`), the steps done so far kept.

        Returns:
            The new state.
        """
        count = _count("steps", steps, MAX_STEPS_PER_CALL)
        for done in range(count):
            if done:
                self._check_open(done, cancel)
            state = self._step_once(use_previous_policy)
        return state

    def _step_once(self, use_previous_policy: bool) -> State:
        with self._lock:
            m, d = self.model, self._data
            mujoco.mj_forward(m, d)
            self._transition()
            policy = self.planner.previous_policy if use_previous_policy else self.planner.policy
            state = State.from_data(d) if policy.uses_state else None
            d.ctrl[:] = policy.action(d.time, state)
            mujoco.mj_step(m, d)
            return self._state_changed(State.from_data(d))

    def best_trajectory(self) -> Trajectory | None:
        """The latest plan's predicted trajectory (None before the first iteration)."""
        return self.planner.best_trajectory()

    # -- costs ----------------------------------------------------------------------------------

    def residuals(self) -> dict[str, np.ndarray]:
        """Each cost term's residual at the current state and last action."""
        with self._lock:
            mujoco.mj_forward(self.model, self._data)
            rollout = Rollout.from_data(self.model, self._data)
            config = self._config
        r = self.task.residuals(rollout, config.params)[0, 0]
        return {t.name: r[t.slice].copy() for t in self.task.spec.terms}

    def cost_term_values(self) -> dict[str, float]:
        """Each term's unweighted norm at the current state (as MJPC's GetCostValuesAndWeights)."""
        r = np.concatenate(list(self.residuals().values()))
        values = term_values(self.task.spec.terms, r)
        return {t.name: float(v) for t, v in zip(self.task.spec.terms, values)}

    def total_cost(self) -> float:
        """``sum_i w_i n_i`` at the current state (no risk transform)."""
        values = self.cost_term_values()
        return float(sum(w * values[n] for n, w in self.cost_weights.items()))

    @property
    def cost_weights(self) -> dict[str, float]:
        """Current weight of each term."""
        return {t.name: float(w) for t, w in zip(self.task.spec.terms, self._config.weights)}

    def set_cost_weights(
        self, weights: Mapping[str, float], reset_to_defaults: bool = False
    ) -> None:
        """Changes weights; with ``reset_to_defaults`` the others return to the task's defaults.

        Raises:
            NotFoundError: an unknown term (nothing changes).
            InvalidArgumentError: a negative or non-finite weight (nothing changes).
        """
        with self._lock:
            base = self._config
            if reset_to_defaults:
                base = CostConfig(self._defaults.weights, base.risk, base.params)
            self._config = base.with_weights(self.task.spec, weights)

    @property
    def config(self) -> CostConfig:
        """The current cost snapshot."""
        return self._config

    def task_parameters(self) -> dict[str, float | str]:
        """Current task parameters: numbers, or the chosen option's name for selections."""
        out: dict[str, float | str] = {}
        params = self._config.params
        for p in self.task.spec.parameters:
            out[p.name] = p.options[params[p.name]] if isinstance(p, SelectionParameter) else (
                float(params[p.name])
            )
        return out

    def set_task_parameters(self, parameters: Mapping[str, float | int | str]) -> None:
        """Changes task parameters (numbers, or option names/indices for selections).

        Raises:
            NotFoundError, InvalidArgumentError, OutOfRangeError: nothing changes.
        """
        with self._lock:
            self._config = self._config.with_parameters(self.task.spec, parameters)

    @property
    def mode(self) -> str:
        """The current mode's name."""
        return self._config.params.mode

    @property
    def modes(self) -> tuple[str, ...]:
        """All mode names."""
        return self.task.spec.modes

    def set_mode(self, mode: str | int) -> None:
        """Switches mode by exact name or index.

        Raises:
            NotFoundError: listing the modes.
        """
        with self._lock:
            self._config = self._config.with_mode(self.task.spec, mode)


