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

A sampling planner need not write ``optimize`` at all: :class:`SamplingBasedPlanner` owns the
iteration (nominal, rollouts, scoring, publishing, statistics) and asks the planner only how to
draw candidates and, optionally, how to form the new nominal from them.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import mujoco
import numpy as np

from recede.server.engine.cost import evaluate
from recede.server.engine.planners.robust import RandomisedModels, RobustSettings, risk_scores
from recede.server.engine.spline import KnotSchedule, SplinePolicy, interpolation_matrix

if TYPE_CHECKING:
    from recede.server.engine.cost import Evaluation
    from recede.server.engine.parameters import CostConfig
    from recede.server.engine.rollout import RolloutEngine
    from recede.server.engine.spec import TraceSensor
    from recede.server.engine.state import State
    from recede.server.engine.task import Rollout, Task

#: :attr:`Planner.index` of a planner that MJPC's ``agent_planner`` cannot select: it is chosen
#: by name only (the default of plugins; see :mod:`recede.server.engine.planners`).
NO_INDEX = -1


@dataclass(frozen=True)
class PlanningProblem:
    """What a planner plans with. Immutable; rebuilt when the horizon or model changes.

    Attributes:
        task: the task (residual and cost terms).
        model: the planning model (``agent_timestep``, ``agent_integrator`` and the solver's
            ``agent_solver_iterations`` and ``agent_ls_iterations`` applied).
        engine: the rollout engine over ``model``.
        horizon_steps: knots ``T`` per trajectory.
        ctrl_lower: ``(nu,)`` lower action bounds.
        ctrl_upper: ``(nu,)`` upper action bounds.
        robust: the ``robust_*`` settings (what is uncertain, how candidates are scored on
            randomised copies); read by the sampling-based planners, off by default.
    """

    task: Task
    model: mujoco.MjModel
    engine: RolloutEngine
    horizon_steps: int
    ctrl_lower: np.ndarray
    ctrl_upper: np.ndarray
    robust: RobustSettings = field(default_factory=RobustSettings)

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
class StampedPolicy:
    """A published policy with its provenance: one immutable record, swapped in whole.

    Every reader (``GetPolicy``, the Zenoh ``policy`` stream) gets the policy and its stamp
    together, so none has to match a policy to the iteration that made it.

    Attributes:
        policy: the policy.
        iteration: the planner iteration that published it (1-based since the plan started
            over); 0 for a policy no iteration published (the initial one after a reset or a
            planner change).
        published: wall-clock time of publication (``time.time()``, s); 0 with iteration 0.
    """

    policy: Policy
    iteration: int
    published: float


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
        state_age: wall time from the start state's arrival (a set, an update or a step of the
            agent's plant) to the iteration's start (s); 0 for a planner called directly.
        predicted: simulated time the start state was advanced before planning (s;
            ``agent_predict``), 0 when it was not.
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
    state_age: float = 0.0
    predicted: float = 0.0


def line_search_steps(n: int, smallest: float) -> np.ndarray:
    """``n`` step sizes: ``n - 1`` log-spaced from 1 down to ``smallest``, then 0 (the nominal)."""
    if n == 1:
        return np.array([1.0])
    return np.append(np.logspace(0.0, np.log10(smallest), n - 1), 0.0)


def trace_columns(traces: Sequence[TraceSensor]) -> list[int]:
    """Sensordata columns of the trace sensors: x, y, z of each, in order."""
    return [tr.adr + k for tr in traces for k in range(3)]


def stack_rollouts(first: Rollout, second: Rollout) -> Rollout:
    """Two batches from the same start as one ``(B1 + B2, T)`` batch (copies)."""
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(first, name), getattr(second, name)])

    return type(first)(
        time=cat("time"), qpos=cat("qpos"), qvel=cat("qvel"), act=cat("act"), ctrl=cat("ctrl"),
        sensordata=cat("sensordata"), mocap_pos=first.mocap_pos[0, 0].copy(),
        mocap_quat=first.mocap_quat[0, 0].copy(), userdata=first.userdata[0, 0].copy(),
        sensor_slices=first._sensor_slices)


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
        name: registry name (``"sampling"``), lower case.
        index: MJPC's ``agent_planner`` index, or :data:`NO_INDEX` (chosen by name only); the
            rule for who takes which index is in :mod:`recede.server.engine.planners`.
        prefix: settings prefix in MJCF numerics.
        shared_prefixes: the prefixes of other planners whose settings this planner reads too,
            as MJPC's planners share them (iLQS reads ``sampling_*`` and ``ilqg_*``). Its
            ``settings_type`` then takes each one's settings as a keyword argument named by the
            prefix, and overrides under these prefixes are accepted.
        settings_type: the frozen settings dataclass.
        stochastic: whether iterations draw random numbers (from the seeded ``rng``).
        differentiable: whether planning needs a differentiable model (``agent_differentiable``
            then defaults on).
    """

    stochastic: ClassVar[bool] = False
    differentiable: ClassVar[bool] = False
    name: ClassVar[str]
    index: ClassVar[int] = NO_INDEX
    prefix: ClassVar[str]
    shared_prefixes: ClassVar[tuple[str, ...]] = ()
    settings_type: ClassVar[type]

    def __init__(self, problem: PlanningProblem, settings: Any, rng: np.random.Generator):
        self.problem = problem
        self.settings = settings
        self.rng = rng

    @classmethod
    def candidates(cls, settings: Any, robust: RobustSettings | None = None) -> int:
        """Rollouts over the whole horizon that one iteration simulates, at most.

        It bounds an iteration's work (``limits.MAX_ROLLOUT_STEPS``). By default the settings'
        ``trajectories`` or ``num_rollouts`` (one rollout if neither); a planner that simulates
        more says so here.

        Args:
            settings: the planner's settings.
            robust: the problem's ``robust_*`` settings (read by the sampling-based planners).
        """
        for name in ("trajectories", "num_rollouts"):
            if hasattr(settings, name):
                return int(getattr(settings, name))
        return 1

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
        return self._stamped.policy

    @property
    def previous_policy(self) -> Policy:
        """The policy published before the latest (for simulated planning delay)."""
        return self._previous_stamped.policy

    @property
    def stamped_policy(self) -> StampedPolicy:
        """The latest published policy with the iteration and time that published it."""
        return self._stamped

    @property
    def previous_stamped_policy(self) -> StampedPolicy:
        """The policy published before the latest, with its stamp."""
        return self._previous_stamped

    @property
    def _policy(self) -> Policy:
        """The current plan, as the planners' iterations read it."""
        return self._stamped.policy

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
        self._stamped = self._previous_stamped = StampedPolicy(policy, 0, 0.0)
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
        self._previous_stamped = self._stamped
        self._best = best
        self._candidates = candidates
        # Stamped with the iteration it ends (counted by _stats, after this call).
        self._stamped = StampedPolicy(policy, self._iteration + 1, time.time())

    def _adopt(self, policy: Policy) -> None:
        """Replaces the current plan without publishing it; its stamp says no iteration made it.

        For a composite planner seeding its parts (iLQS sets its sampling and iLQG plans).
        """
        self._stamped = StampedPolicy(policy, 0, 0.0)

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


class SamplingBasedPlanner(Planner):
    """Template of the sampling planners: candidate plans on a spline, rolled out in one batch.

    The base owns the iteration; a sampling planner supplies how candidates are drawn
    (:meth:`draw_candidates`) and, unless the best candidate simply wins, how the new nominal is
    formed from the scored candidates (:meth:`update_nominal`). One iteration:

    1. **Nominal**: :meth:`nominal`, by default the published plan resampled onto ``S`` fresh
       spline nodes from the start time.
    2. **Candidates**: ``draw_candidates(rng, nominal)``, clamped to the control range. The base
       makes candidate 0 the nominal itself, so under a fixed cost and state the plan never gets
       worse, and ``nominal_return`` is the resampled plan's return.
    3. **Rollouts** of all candidates in one batch, scored by the task. A failed rollout returns
       ``inf``: diverged, a non-finite cost, or non-finite controls (MuJoCo stops the rollout).
    4. **Update**: ``update_nominal(candidates, returns)`` gives the new node values and the
       candidate whose rollout stands for them (by default the best candidate, itself), or
       ``None`` for a plan that is none of the candidates (an elite or weighted mean; such a
       planner sets :attr:`averages`).
    5. **Publish** only if that candidate did not fail and the new values are finite. Otherwise
       the plan is kept (every candidate failed, say) and reported as the nominal, candidate 0.
       A new plan (``None``) is rolled out once more on its own: it is published with that
       rollout unless it failed or is worse than the nominal, and then the best candidate is
       published instead. So at a fixed state and cost no planner's plan gets worse.

    Statistics: ``rollouts`` counts the candidates (and a new plan's rollout), ``winner`` is the
    reported candidate (``K``, one past the candidates, for a new plan's own rollout, which
    :meth:`candidate_traces` then lists last), ``best_return`` its return, and the phases are
    ``"rollout"``, the batch's physics, and for a new plan ``"plan_rollout"``.

    The settings must have the fields ``spline_points`` (``S``) and ``representation`` (0 zero,
    1 linear, 2 cubic). Random numbers come only from the ``rng`` passed to
    :meth:`draw_candidates` (the planner's seeded generator), so a seed fixes the plans. A
    subclass that keeps state of its own sets it before calling ``super().__init__``, which
    resets the plan.
    """

    stochastic = True
    #: Whether :meth:`update_nominal` forms plans that are none of the candidates (returns the
    #: index ``None``): each iteration then rolls the new plan out once more.
    averages: ClassVar[bool] = False

    def __init__(self, problem: PlanningProblem, settings: Any, rng: np.random.Generator):
        super().__init__(problem, settings, rng)
        self._robust = self.robustness(settings, problem.robust)
        self._copies = (RandomisedModels(problem.model, self._robust) if self._robust.enabled
                        else None)
        self._knots = KnotSchedule(problem.duration, problem.horizon_steps, problem.timestep,
                                   settings.spline_points, settings.representation,
                                   problem.ctrl_lower, problem.ctrl_upper)
        self.reset()

    @abc.abstractmethod
    def draw_candidates(self, rng: np.random.Generator, nominal: np.ndarray) -> np.ndarray:
        """Draws this iteration's candidate plans around the nominal.

        Args:
            rng: the planner's seeded generator; draw from nothing else.
            nominal: ``(S, nu)`` node values of the resampled plan, within the control range.

        Returns:
            ``(K, S, nu)`` node values, ``K >= 1``. The base clamps them to the control range and
            replaces row 0 with the nominal.
        """

    @classmethod
    def candidates(cls, settings: Any, robust: RobustSettings | None = None) -> int:
        """The settings' ``trajectories``, plus a new plan's own rollout if it :attr:`averages`.

        In robust mode every one of them runs on each of the ``K`` copies.
        """
        n = super().candidates(settings) + int(cls.averages)
        robust = cls.robustness(settings, robust)
        return n * robust.repetitions if robust.enabled else n

    @classmethod
    def robustness(cls, settings: Any, robust: RobustSettings | None) -> RobustSettings:
        """The ``robust_*`` settings this planner plans with: by default the problem's.

        Args:
            settings: the planner's settings.
            robust: the problem's ``robust_*`` settings (None: off).
        """
        return robust if robust is not None else RobustSettings()

    def _score(
        self, start: State, config: CostConfig, offsets: np.ndarray, values: np.ndarray
    ) -> tuple[Rollout, Evaluation, np.ndarray, np.ndarray, int, int]:
        """Rolls candidates out and scores them: on the model, or in robust mode on the copies.

        Args:
            start: the start state.
            config: the cost snapshot.
            offsets: ``(S,)`` node times relative to the start time.
            values: ``(B, S, nu)`` node values.

        Returns:
            ``(rollout, evaluation, scores, rows, rollouts, failed)``: the batch (``B``
            rollouts, or ``B K`` candidate-major in robust mode) and its evaluation, ``(B,)``
            scores (the returns, or their risk aggregates), ``(B,)`` the row of the batch that
            stands for each candidate (in robust mode the copy whose return is nearest the
            score), and the numbers of rollouts run and failed.
        """
        p = self.problem
        actions = self.knot_actions(offsets, values)
        copies = self._copies
        if copies is None:
            rollout, failed = p.engine.rollout(start, actions)
        else:
            B, K = len(values), len(copies.copies)
            models, xfrc = copies.batch(B)
            rollout, failed = p.engine.rollout(start, np.repeat(actions, K, axis=0), models, xfrc)
        ev = evaluate(p.task.spec.terms, config.weights, config.risk,
                      p.task.residuals(rollout, config.params), failed)
        if copies is None:
            return rollout, ev, ev.returns, np.arange(len(values)), len(values), int(
                ev.failed.sum())
        returns = ev.returns.reshape(B, K)
        r = self._robust
        scores = risk_scores(returns, r.risk, r.alpha)
        with np.errstate(invalid="ignore"):
            gap = np.where(np.isfinite(scores)[:, None], np.abs(returns - scores[:, None]),
                           np.where(np.isinf(returns), 0.0, np.inf))
        rows = np.arange(B) * K + np.argmin(gap, axis=1)
        return rollout, ev, scores, rows, B * K, int(ev.failed.sum())

    def _draw_copies(self) -> None:
        """Draws the randomised copies on the schedule (first iteration, then every redraw)."""
        copies, r = self._copies, self._robust
        if copies is not None and (copies.draws == 0 or (
                r.redraw > 0 and self._iteration % r.redraw == 0 and self._iteration > 0)):
            copies.draw(self.rng, self.problem.horizon_steps)

    def update_nominal(
        self, candidates: np.ndarray, returns: np.ndarray
    ) -> tuple[np.ndarray, int | None]:
        """Forms the new plan from the scored candidates; by default the best candidate wins.

        Args:
            candidates: ``(K, S, nu)`` node values (clamped); row 0 is the nominal.
            returns: ``(K,)`` total returns (lower is better); ``inf`` for failed rollouts.

        Returns:
            ``(S, nu)`` node values of the new plan (the base clamps them), and the index of the
            candidate whose rollout is published as the plan's trajectory and whose return is
            reported as ``best_return``. A planner whose new plan is none of the candidates (an
            elite or weighted mean) names the candidate that stands for it, or returns ``None``
            to have the base roll the plan out on its own (see the class docstring).
        """
        winner = int(np.argmin(returns))
        return candidates[winner], winner

    def reset(self, initial_action: np.ndarray | None = None) -> None:
        """Forgets the plan: ``initial_action`` (or zeros, clamped) is held until the first plan."""
        p = self.problem
        self._restart(SplinePolicy.initial(initial_action, self.settings.representation,
                                           p.ctrl_lower, p.ctrl_upper))
        if self._copies is not None:
            self._copies.draws = 0  # drawn again at the next iteration

    def nominal(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """This iteration's nominal plan: the published plan resampled onto fresh nodes.

        A planner that keeps its nodes (predictive sampling's sliding plan) overrides this.

        Args:
            time: the start time (s).

        Returns:
            ``(S,)`` strictly increasing node times relative to ``time`` (s), and ``(S, nu)``
            node values within the control range.
        """
        offsets = self._knots.node_offsets
        return offsets, self._policy.actions(time + offsets)

    def knot_actions(self, offsets: np.ndarray, values: np.ndarray) -> np.ndarray:
        """``(K, T, nu)`` clamped knot actions of ``(K, S, nu)`` node values.

        Args:
            offsets: ``(S,)`` node times relative to the start time, from :meth:`nominal`: the
                fresh nodes use the interpolation matrix built once, others get theirs here.
            values: ``(K, S, nu)`` node values.
        """
        if offsets is self._knots.node_offsets:
            return self._knots.actions(values)
        p = self.problem
        matrix = interpolation_matrix(offsets, np.arange(p.horizon_steps - 1) * p.timestep,
                                      self._knots.kind)  # (T-1, S)
        out = np.empty((values.shape[0], p.horizon_steps, values.shape[2]))
        out[:, :-1] = np.clip(np.matmul(matrix, values), p.ctrl_lower, p.ctrl_upper)
        out[:, -1] = out[:, -2]
        return out

    def sample_candidates(self, nominal: np.ndarray) -> np.ndarray:
        """Draws the candidates around a nominal plan, as an iteration does.

        Args:
            nominal: ``(S, nu)`` node values.

        Returns:
            ``(K, S, nu)`` candidates, clamped to the control range; candidate 0 is ``nominal``.

        Raises:
            ValueError: :meth:`draw_candidates` returned an array of the wrong shape.
        """
        drawn = np.asarray(self.draw_candidates(self.rng, nominal), dtype=float)
        if drawn.ndim != 3 or drawn.shape[1:] != nominal.shape or len(drawn) == 0:
            raise ValueError(f"{type(self).__name__}.draw_candidates: expected (K, "
                             f"{', '.join(map(str, nominal.shape))}) node values with K >= 1, "
                             f"got shape {drawn.shape}")
        values = np.clip(drawn, self.problem.ctrl_lower, self.problem.ctrl_upper)
        values[0] = nominal
        return values

    def optimize(self, start: State, config: CostConfig) -> IterationStats:
        """Runs one iteration of the template (see the class docstring) and publishes its plan."""
        t_begin = time.perf_counter()
        p = self.problem
        lo, hi = p.ctrl_lower, p.ctrl_upper
        self._draw_copies()
        offsets, nominal_values = self.nominal(start.time)
        nodes = start.time + offsets
        values = self.sample_candidates(nominal_values)

        t_roll = time.perf_counter()
        rollout, ev, returns, rows, rollouts, failures = self._score(start, config, offsets,
                                                                     values)
        rollout_seconds = time.perf_counter() - t_roll
        phases = {"rollout": rollout_seconds}
        nominal = float(returns[0])

        plan, winner = self.update_nominal(values, returns)
        plan = np.clip(plan, lo, hi)
        best_index = int(np.argmin(returns))
        if winner is None and len(values) == 1:
            winner = 0  # the plan of one candidate is the nominal: nothing new to roll out
        if winner is None and np.isfinite(plan).all():
            # A new plan: its own rollout decides, and it must not be worse than the nominal.
            t_plan = time.perf_counter()
            own, own_ev, own_returns, own_rows, own_ran, own_failed = self._score(
                start, config, offsets, plan[None])
            phases["plan_rollout"] = time.perf_counter() - t_plan
            rollout_seconds += phases["plan_rollout"]
            rollouts, failures = rollouts + own_ran, failures + own_failed
            if np.isfinite(own_returns[0]) and own_returns[0] <= nominal:
                self._publish(SplinePolicy(nodes, plan, self.settings.representation, lo, hi),
                              trajectory_of(own, int(own_rows[0]), own_ev, p.task.spec.traces),
                              stack_rollouts(rollout, own))
                return self._stats(t_begin, float(own_returns[0]), nominal, len(values),
                                   failures, rollouts, rollout_seconds, phases)
        if winner is None:  # the new plan failed, is worse, or is not finite: the best candidate
            winner, plan = best_index, values[best_index]
        winner = int(winner)
        if not np.isfinite(returns[winner]) or not np.isfinite(plan).all():
            winner = 0  # the plan is kept: reported as the nominal (every candidate failed, say)
        else:  # not failed: a finite return, and so a finite trajectory
            self._publish(SplinePolicy(nodes, plan, self.settings.representation, lo, hi),
                          trajectory_of(rollout, int(rows[winner]), ev, p.task.spec.traces),
                          rollout)
        return self._stats(t_begin, float(returns[winner]), nominal, winner, failures,
                           rollouts, rollout_seconds, phases)
