"""Robust sampling: predictive sampling's best candidates re-ranked under random wrenches (MJPC's).

Each iteration is predictive sampling's (``sampling_*`` settings), then MJPC's re-ranking: the
``n = robust_candidates`` best candidates on the planning model (``sampling_trajectories //
robust_repetitions`` by default, MJPC's) are rolled out again on ``robust_repetitions`` copies
with Ornstein-Uhlenbeck random wrenches (``robust_xfrc`` std, ``robust_xfrc_rate``; redrawn every
iteration by default, as MJPC draws new noise for every rollout) and the best score wins. The
score is the **mean** return over the copies, as MJPC's code computes it (its comment says
"worst case"); ``robust_risk`` selects another aggregate, and the other ``robust_*`` ranges
randomise the copies' models too (:mod:`~recede.server.engine.planners.robust`).

Two differences from MJPC, both so that the plan never gets worse on the planning model (the
template's guarantee at a fixed state): the re-ranking stops at the nominal (a candidate that
the planning model scores worse than the current plan is not re-ranked), and a failed copy scores
``inf`` (MJPC averages the copies that did not fail). With one candidate to re-rank, it is taken
directly, as MJPC. The published trajectory, return and traces are the planning model's.
"""

from __future__ import annotations

from dataclasses import InitVar, dataclass
from typing import Any

import numpy as np

from recede.server.engine.cost import evaluate
from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners.base import PlanningProblem
from recede.server.engine.planners.robust import RobustSettings, risk_scores
from recede.server.engine.planners.sampling import SamplingPlanner, SamplingSettings
from recede.server.engine.settings import setting
from recede.server.engine.state import State
from recede.server.engine.task import Rollout


@dataclass(frozen=True)
class RobustSamplingSettings(RobustSettings):
    """The ``robust_*`` settings with MJPC's robust-sampling defaults; it also reads ``sampling_*``.

    Attributes:
        sampling: the ``sampling_*`` settings (predictive sampling's; not a ``robust_*`` field).
    """

    repetitions: int = setting(
        5, kind=int, lower=1, upper=64, doc="noisy rollouts of each re-ranked candidate (K)")
    xfrc: float = setting(
        0.1, lower=0.0, doc="std of the random wrench on every body per component (N, N m)")
    redraw: int = setting(
        1, kind=int, lower=0, upper=1_000_000,
        doc="iterations between redraws of the copies (0: drawn once after each reset)")
    candidates: int = setting(
        -1, kind=int, lower=-1, upper=4096,
        doc="best candidates re-ranked (-1: sampling_trajectories // robust_repetitions)")
    sampling: InitVar[SamplingSettings | None] = None

    def __post_init__(self, sampling: SamplingSettings | None) -> None:
        object.__setattr__(self, "sampling", sampling or SamplingSettings())

    def __getattr__(self, name: str) -> Any:
        # Predictive sampling reads its settings from the planner's: they are the sampling_* ones.
        # (``sampling`` itself never gets here: the InitVar's default is a class attribute.)
        return getattr(self.sampling, name)

    @property
    def reranked(self) -> int:
        """``n``, the number of best candidates re-ranked (``-1`` resolved)."""
        n = self.candidates
        return max(self.sampling.trajectories // self.repetitions, 1) if n < 0 else n


class RobustSamplingPlanner(SamplingPlanner):
    """Predictive sampling whose best candidates are re-ranked under random wrenches."""

    name = "robust_sampling"
    index = 4
    prefix = "robust"
    shared_prefixes = (SamplingPlanner.prefix,)
    settings_type = RobustSamplingSettings

    def __init__(self, problem: PlanningProblem, settings: RobustSamplingSettings,
                 rng: np.random.Generator):
        self._robust_winner: int | None = None
        super().__init__(problem, settings, rng)

    @classmethod
    def candidates(cls, settings: Any, robust: RobustSettings | None = None) -> int:
        """``N`` candidates and ``n K`` re-ranking rollouts."""
        return settings.sampling.trajectories + settings.reranked * settings.repetitions

    @classmethod
    def robustness(cls, settings: Any, robust: RobustSettings | None) -> RobustSettings:
        """Its own ``robust_*`` settings (the re-ranking's copies)."""
        return settings

    def _score(self, start: State, config: CostConfig, offsets: np.ndarray, values: np.ndarray
               ) -> tuple[Rollout, Any, np.ndarray, np.ndarray, int, int]:
        """Scores on the planning model, then re-ranks the best on the copies (see module)."""
        p = self.problem
        actions = self.knot_actions(offsets, values)
        rollout, failed = p.engine.rollout(start, actions)
        ev = evaluate(p.task.spec.terms, config.weights, config.risk,
                      p.task.residuals(rollout, config.params), failed)
        ran, failures = len(values), int(ev.failed.sum())
        order = np.argsort(ev.returns, kind="stable")[:self.settings.reranked]
        if (order == 0).any():
            order = order[:int(np.flatnonzero(order == 0)[0]) + 1]  # stop at the nominal
        order = order[np.isfinite(ev.returns[order])]
        self._robust_winner = None
        if len(order) > 1 and self._copies is not None:
            rollout = _copy(rollout)  # the copies' batch may reuse the buffers
            K = len(self._copies.copies)
            models, xfrc = self._copies.batch(len(order))
            noisy, noisy_failed = p.engine.rollout(start, np.repeat(actions[order], K, axis=0),
                                                   models, xfrc)
            noisy_ev = evaluate(p.task.spec.terms, config.weights, config.risk,
                                p.task.residuals(noisy, config.params), noisy_failed)
            scores = risk_scores(noisy_ev.returns.reshape(len(order), K), self.settings.risk,
                                 self.settings.alpha)
            ran, failures = ran + len(order) * K, failures + int(noisy_ev.failed.sum())
            if np.isfinite(scores).any():
                self._robust_winner = int(order[int(np.argmin(scores))])
        elif len(order):
            self._robust_winner = int(order[0])
        return rollout, ev, ev.returns, np.arange(len(values)), ran, failures

    def update_nominal(self, candidates: np.ndarray, returns: np.ndarray
                       ) -> tuple[np.ndarray, int | None]:
        """The re-ranking's winner (the nominal if every re-ranked candidate failed)."""
        winner = 0 if self._robust_winner is None else self._robust_winner
        return candidates[winner], winner


def _copy(rollout: Rollout) -> Rollout:
    """A rollout whose arrays are copies."""
    return type(rollout)(
        time=rollout.time.copy(), qpos=rollout.qpos.copy(), qvel=rollout.qvel.copy(),
        act=rollout.act.copy(), ctrl=rollout.ctrl.copy(), sensordata=rollout.sensordata.copy(),
        mocap_pos=rollout.mocap_pos, mocap_quat=rollout.mocap_quat, userdata=rollout.userdata,
        sensor_slices=rollout._sensor_slices)
