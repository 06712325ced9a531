"""What an agent plans with: settings parsed, the planning model and the planner built.

The plant keeps the task's model; planning uses a copy with ``agent_timestep``,
``agent_integrator`` and (for derivative-based planners) smoothed contacts.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from recede.server.engine.errors import InvalidArgumentError, OutOfRangeError
from recede.server.engine.limits import MAX_ROLLOUT_STEPS
from recede.server.engine.parameters import CostConfig
from recede.server.engine.planners import (
    Planner,
    PlanningProblem,
    RobustSettings,
    planner_class,
    planner_settings,
    reads_robust,
    settings_by_prefix,
)
from recede.server.engine.planners.robust import ROBUST_PREFIX
from recede.server.engine.rollout import RolloutEngine
from recede.server.engine.settings import (
    AgentSettings,
    SettingsError,
    SettingsRangeError,
    parse_settings,
)
from recede.server.engine.task import Task


@dataclass(frozen=True)
class Planning:
    """A planner and what it was built from.

    Attributes:
        planner: the planner (owns its rollout threads).
        settings: the agent's settings (``agent_*``).
        model: the planning model.
        defaults: the cost snapshot the task's defaults and ``task_risk`` give.
    """

    planner: Planner
    settings: AgentSettings
    model: mujoco.MjModel
    defaults: CostConfig


def _normalise_settings(
    settings: Mapping[str, float | Sequence[float]] | None,
) -> dict[str, tuple[float, ...]]:
    out = {}
    for name, value in (settings or {}).items():
        values = tuple(float(v) for v in np.atleast_1d(np.asarray(value, dtype=float)))
        out[name] = values
    return out



def _robust_settings(
    task_numerics: Mapping[str, tuple[float, ...]], overrides: Mapping[str, tuple[float, ...]]
) -> RobustSettings:
    """The ``robust_*`` settings a sampling-based planner reads: the task's, then the overrides.

    The task file may also set robust sampling's own ``robust_*`` settings (read by that planner
    only, so skipped here); an override of one is refused.

    Raises:
        InvalidArgumentError: an override of a setting this planner does not read, or a bad one.
        OutOfRangeError: a value out of range.
    """
    names = {f"{ROBUST_PREFIX}_{f.name}" for f in dataclasses.fields(RobustSettings)}
    for name in overrides:
        if name.startswith(ROBUST_PREFIX + "_") and name not in names:
            raise InvalidArgumentError(
                f"setting '{name}' is robust sampling's only; sampling-based planners read "
                f"{', '.join(sorted(names))}")
    try:
        robust = parse_settings(RobustSettings, ROBUST_PREFIX,
                                {k: v for k, v in task_numerics.items() if k in names})
        return parse_settings(RobustSettings, ROBUST_PREFIX, overrides, base=robust)
    except SettingsRangeError as e:
        raise OutOfRangeError(str(e)) from None
    except SettingsError as e:
        raise InvalidArgumentError(str(e)) from None


def build_planning(
    task: Task,
    planner: str | int | None,
    settings: Mapping[str, float | Sequence[float]] | None,
    seed: np.random.SeedSequence,
    nthread: int | None = None,
) -> Planning:
    """Parses the settings and builds the planning model and the planner.

    Args:
        task: the task.
        planner: planner name or MJPC index; None for the task's ``agent_planner``.
        settings: overrides by full numeric name.
        seed: seeds the planner's generator.
        nthread: rollout threads (None chooses by timing).

    Raises:
        NotFoundError: an unknown planner.
        InvalidArgumentError: an unknown or invalid setting.
    """
    spec = task.spec
    overrides = _normalise_settings(settings)
    prefixes = ("agent_", "task_risk") + tuple(p + "_" for p in settings_by_prefix())
    for name in overrides:
        if not name.startswith(prefixes):
            raise InvalidArgumentError(
                f"unknown setting '{name}': overrides take agent_*, task_risk or a planner's "
                f"settings ({', '.join(p + '_*' for p in settings_by_prefix())})"
            )
    try:
        agent_settings = parse_settings(AgentSettings, "agent", overrides, base=spec.agent)
        cls = planner_class(planner if planner is not None else agent_settings.planner)
        planner_config = planner_settings(cls, spec.planner_numerics, overrides)
    except SettingsRangeError as e:
        raise OutOfRangeError(str(e)) from None
    except SettingsError as e:
        raise InvalidArgumentError(str(e)) from None
    # Every sampling-based planner reads the robust_* settings of robust planning (the template's)
    # besides its own; robust sampling owns them, with its own defaults.
    robust = RobustSettings()
    reads = reads_robust(cls)
    if reads:
        robust = _robust_settings(spec.planner_numerics, overrides)
    # Another planner's setting would be silently ignored: say so instead. A planner may read
    # other planners' settings too (its shared_prefixes: iLQS reads sampling_* and ilqg_*).
    accepted = (cls.prefix, *cls.shared_prefixes, *((ROBUST_PREFIX,) if reads else ()))
    for name in overrides:
        other = next((p for p in settings_by_prefix() if name.startswith(p + "_")), None)
        if other is not None and other not in accepted:
            listed = ", ".join(f"'{p}_*'" for p in accepted)
            raise InvalidArgumentError(
                f"setting '{name}' belongs to the '{other}_*' settings, but the planner is "
                f"'{cls.name}' (settings {listed})")
    candidates = (cls.candidates(planner_config, robust) if reads
                  else cls.candidates(planner_config))
    work = candidates * agent_settings.horizon_steps
    if work > MAX_ROLLOUT_STEPS:
        raise OutOfRangeError(
            f"settings: {candidates} candidates x {agent_settings.horizon_steps} knots = {work} "
            f"rollout steps per iteration; at most {MAX_ROLLOUT_STEPS} (fewer candidates, a "
            "shorter horizon or a longer agent_timestep)")
    defaults = CostConfig.defaults(spec)
    if "task_risk" in overrides:
        risk = overrides["task_risk"]
        if len(risk) != 1 or not math.isfinite(risk[0]):
            raise InvalidArgumentError(f"setting 'task_risk' takes one finite value, got {risk}")
        defaults = CostConfig(defaults.weights, risk[0], defaults.params)

    planning_model = copy.deepcopy(task.model)
    planning_model.opt.timestep = agent_settings.timestep
    if agent_settings.integrator >= 0:
        planning_model.opt.integrator = agent_settings.integrator
    if agent_settings.solver_iterations:
        planning_model.opt.iterations = agent_settings.solver_iterations
    if agent_settings.ls_iterations:
        planning_model.opt.ls_iterations = agent_settings.ls_iterations
    if agent_settings.differentiable == 1 or (
        agent_settings.differentiable == -1 and cls.differentiable
    ):
        # Smoother contact impedance makes finite-difference derivatives informative (MJPC's
        # MakeDifferentiable); only the planning copy changes, never the plant.
        for field in ("geom_solimp", "jnt_solimp", "pair_solimp"):
            getattr(planning_model, field)[:, 0] = 0.0
    problem = PlanningProblem(
        task=task,
        model=planning_model,
        engine=RolloutEngine(planning_model, nthread),
        horizon_steps=agent_settings.horizon_steps,
        ctrl_lower=task.model.actuator_ctrlrange[:, 0].copy(),
        ctrl_upper=task.model.actuator_ctrlrange[:, 1].copy(),
        robust=robust,
    )
    try:
        new_planner = cls(problem, planner_config, np.random.default_rng(seed))
    except Exception:
        problem.engine.close()
        raise
    return Planning(new_planner, agent_settings, planning_model, defaults)
