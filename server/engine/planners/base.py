"""The planner seam: one small interface every planner implements.

A planner is one class in one file under ``planners/``. It is built from a
:class:`PlanningProblem` (what to plan: task, planning model, horizon, rollout engine), its
settings (a frozen dataclass parsed from the task's ``<prefix>_*`` numerics) and a seeded
``np.random.Generator``. It implements

* ``reset(initial_action=None)``: forget the plan;
* ``optimize(start, config) -> IterationStats``: one planning iteration from a start state under a
  cost snapshot, which publishes a new policy;
* ``best_trajectory() -> Trajectory | None``: the plan's predicted trajectory;
* ``candidate_traces() -> array``: the trace-sensor paths of the last iteration's candidates.

Policies are immutable: a new iteration publishes a new object, so reading an action never waits
for an iteration and the previous policy stays exactly as it was.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import mujoco
import numpy as np

if TYPE_CHECKING:
    from recede.server.engine.cost import Evaluation
    from recede.server.engine.parameters import CostConfig
    from recede.server.engine.rollout import RolloutEngine
    from recede.server.engine.state import State
    from recede.server.engine.spec import TraceSensor
    from recede.server.engine.task import Rollout, Task


@dataclass(frozen=True)
class PlanningProblem:
    """What a planner plans with. Immutable; rebuilt when the horizon or model changes.

    Attributes:
        task: the task (residual and cost terms).
        model: the planning model (``agent_timestep`` and ``agent_integrator`` applied).
        engine: the rollout engine over ``model``.
        horizon_steps: knots ``T`` per trajectory.
        ctrl_lower: ``(nu,)`` lower action bounds.
        ctrl_upper: ``(nu,)`` upper action bounds.
    """

    task: Task
    model: mujoco.MjModel
    engine: RolloutEngine
    horizon_steps: int
    ctrl_lower: np.ndarray
    ctrl_upper: np.ndarray

    @property
    def timestep(self) -> float:
        """Planning timestep (s)."""
        return float(self.model.opt.timestep)

    @property
    def duration(self) -> float:
        """Time spanned by the knots, ``(T - 1) * timestep`` (s)."""
        return (self.horizon_steps - 1) * self.timestep


class Policy(Protocol):
    """A published plan: actions as a function of time (and, for feedback policies, state)."""

    #: Whether :meth:`action` reads ``state`` (feedback); False for open-loop plans.
    uses_state: bool

    def action(self, time: float, state: State | None = None) -> np.ndarray:
        """``(nu,)`` the action at an absolute time, clamped to the control range."""

    def actions(self, times: np.ndarray) -> np.ndarray:
        """``(K, nu)`` open-loop (nominal) actions at ``(K,)`` times."""


@dataclass(frozen=True)
class Trajectory:
    """A planned trajectory: the plan's rollout from the start state. Arrays are copies.

    Attributes:
        times: ``(T,)`` knot times (s).
        states: ``(T, nq + nv + na)`` knot states.
        actions: ``(T - 1, nu)`` actions between knots.
        costs: ``(T,)`` risk-transformed stage costs.
        term_values: ``(T, M)`` unweighted term values.
        traces: ``(T, ntrace, 3)`` trace-sensor positions (m).
        total_return: mean of ``costs``.
    """

    times: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    costs: np.ndarray
    term_values: np.ndarray
    traces: np.ndarray
    total_return: float


@dataclass(frozen=True)
class IterationStats:
    """What one planning iteration did.

    Attributes:
        iteration: 1-based count of iterations since reset.
        best_return: total return of the published plan.
        nominal_return: total return of the previous plan resampled at the start time.
        improvement: ``max(nominal_return - best_return, 0)``.
        winner: index of the published candidate in the iteration's batch: for sampling, 0 is
            the nominal; for the line-search planners, the step index (0 the full step, the
            last alpha = 0); for iLQG keeping its nominal, the index of the nominal copy.
        failed: number of failed candidate rollouts.
        rollouts: candidate rollouts run.
        rollout_seconds: wall time in physics.
        total_seconds: wall time of the whole iteration.
        phases: wall time of each phase of the iteration (s), by name.
    """

    iteration: int
    best_return: float
    nominal_return: float
    improvement: float
    winner: int
    failed: int
    rollouts: int
    rollout_seconds: float
    total_seconds: float
    phases: Mapping[str, float] = field(default_factory=dict)


def line_search_steps(n: int, smallest: float) -> np.ndarray:
    """``n`` step sizes: ``n - 1`` log-spaced from 1 down to ``smallest``, then 0 (the nominal)."""
    if n == 1:
        return np.array([1.0])
    return np.append(np.logspace(0.0, np.log10(smallest), n - 1), 0.0)


def trace_columns(traces: Sequence[TraceSensor]) -> list[int]:
    """Sensordata columns of the trace sensors: x, y, z of each, in order."""
    return [tr.adr + k for tr in traces for k in range(3)]


def trajectory_of(
    rollout: Rollout, b: int, evaluation: Evaluation, traces: Sequence[TraceSensor]
) -> Trajectory:
    """Copies rollout ``b`` of a scored batch into a :class:`Trajectory`."""
    T = rollout.shape[1]
    columns = trace_columns(traces)
    return Trajectory(
        times=rollout.time[b].copy(),
        states=np.concatenate([rollout.qpos[b], rollout.qvel[b], rollout.act[b]], axis=-1),
        actions=rollout.ctrl[b, :-1].copy(),
        costs=evaluation.costs[b].copy(),
        term_values=evaluation.term_values[b].copy(),
        traces=rollout.sensordata[b][:, columns].reshape(T, len(traces), 3),
        total_return=float(evaluation.returns[b]),
    )


class Planner(abc.ABC):
    """Base class of planners.

    Class attributes:
        name: registry name (``"sampling"``).
        index: MJPC's ``agent_planner`` index.
        prefix: settings prefix in MJCF numerics.
        settings_type: the frozen settings dataclass.
        stochastic: whether iterations draw random numbers (from the seeded ``rng``).
        differentiable: whether planning needs a differentiable model (``agent_differentiable``
            then defaults on).
    """

    stochastic: ClassVar[bool] = False
    differentiable: ClassVar[bool] = False
    name: ClassVar[str]
    index: ClassVar[int]
    prefix: ClassVar[str]
    settings_type: ClassVar[type]

    def __init__(self, problem: PlanningProblem, settings: Any, rng: np.random.Generator):
        self.problem = problem
        self.settings = settings
        self.rng = rng

    @abc.abstractmethod
    def reset(self, initial_action: np.ndarray | None = None) -> None:
        """Forgets the plan; the next actions are ``initial_action`` (or zeros, clamped).

        Implementations end by calling :meth:`_restart` with their initial policy.
        """

    @abc.abstractmethod
    def optimize(self, start: State, config: CostConfig) -> IterationStats:
        """Runs one planning iteration from ``start`` and publishes the improved policy."""

    @property
    def policy(self) -> Policy:
        """The latest published policy."""
        return self._policy

    @property
    def previous_policy(self) -> Policy:
        """The policy published before the latest (for simulated planning delay)."""
        return self._previous

    def best_trajectory(self) -> Trajectory | None:
        """The published plan's trajectory (None before the first successful iteration)."""
        return self._best

    def candidate_traces(self) -> np.ndarray:
        """Trace-sensor paths of the candidates the last iteration rolled out.

        Valid until the next iteration starts (the rollout buffers are reused), so callers read
        it between iterations (the agent's iteration listeners run there).

        Returns:
            ``(K, T, ntrace, 3)`` positions (m), a copy; ``K = 0`` before the first iteration.
        """
        traces = self.problem.task.spec.traces
        T = self.problem.horizon_steps
        rollout = self._candidates
        if rollout is None:
            return np.zeros((0, T, len(traces), 3))
        K = rollout.shape[0]
        return rollout.sensordata[:, :, trace_columns(traces)].reshape(K, T, len(traces), 3)

    def close(self) -> None:
        """Releases threads and buffers."""
        self.problem.engine.close()

    # -- bookkeeping shared by the planners -----------------------------------------------------

    def _restart(self, policy: Policy) -> None:
        """Starts over from ``policy``: no previous policy, no trajectory, no iterations."""
        self._policy = self._previous = policy
        self._best: Trajectory | None = None
        self._candidates: Rollout | None = None
        self._iteration = 0

    def _publish(self, policy: Policy, best: Trajectory, candidates: Rollout) -> None:
        """Publishes a new policy (one reference swap, so readers never see half of it).

        Args:
            policy: the new policy.
            best: its trajectory.
            candidates: the batch the iteration chose from (for :meth:`candidate_traces`).
        """
        self._previous = self._policy
        self._best = best
        self._candidates = candidates
        self._policy = policy

    def _stats(
        self, t_begin: float, best: float, nominal: float, winner: int, failed: int,
        rollouts: int, rollout_seconds: float, phases: Mapping[str, float],
    ) -> IterationStats:
        """Counts the iteration and reports it."""
        self._iteration += 1
        return IterationStats(
            iteration=self._iteration,
            best_return=best,
            nominal_return=nominal,
            improvement=max(nominal - best, 0.0) if np.isfinite(nominal) else 0.0,
            winner=winner,
            failed=failed,
            rollouts=rollouts,
            rollout_seconds=rollout_seconds,
            total_seconds=time.perf_counter() - t_begin,
            phases=dict(phases),
        )
