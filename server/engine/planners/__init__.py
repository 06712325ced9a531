"""The planner registry: planner names and MJPC indices to classes, and their settings."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from recede.server.engine.errors import NotFoundError
from recede.server.engine.planners.base import (
    IterationStats,
    Planner,
    PlanningProblem,
    Policy,
    Trajectory,
)
from recede.server.engine.planners.gradient import GradientPlanner, GradientSettings
from recede.server.engine.planners.ilqg import ILQGPlanner, ILQGSettings
from recede.server.engine.planners.sampling import SamplingPlanner, SamplingSettings
from recede.server.engine.settings import parse_settings

#: Registered planners by name. MJPC's indices (``agent_planner``) are each class's ``index``.
PLANNERS: dict[str, type[Planner]] = {
    SamplingPlanner.name: SamplingPlanner,
    GradientPlanner.name: GradientPlanner,
    ILQGPlanner.name: ILQGPlanner,
}

# MJPC's planner list, so an ``agent_planner`` index that we do not offer yet is named.
_MJPC_PLANNER_NAMES = (
    "sampling", "gradient", "ilqg", "ilqs", "robust sampling", "cross entropy", "sample gradient",
)


def settings_by_prefix() -> dict[str, type]:
    """The settings class of every registered planner, by settings prefix."""
    return {cls.prefix: cls.settings_type for cls in PLANNERS.values()}


def planner_class(which: str | int) -> type[Planner]:
    """A planner class by name (case-insensitive) or by MJPC index.

    Raises:
        NotFoundError: for an unknown or not yet available planner, listing the available ones.
    """
    if isinstance(which, int):
        for cls in PLANNERS.values():
            if cls.index == which:
                return cls
        label = _MJPC_PLANNER_NAMES[which] if 0 <= which < len(_MJPC_PLANNER_NAMES) else "?"
        raise NotFoundError("planner index", f"{which} ({label})",
                            [f"{c.index} ({c.name})" for c in PLANNERS.values()])
    cls = PLANNERS.get(which.lower())
    if cls is None:
        raise NotFoundError("planner", which, PLANNERS)
    return cls


def planner_settings(
    cls: type[Planner], *sources: Mapping[str, Sequence[float]]
) -> Any:
    """A planner's settings: its defaults, overridden by each source of full-name numerics."""
    settings = cls.settings_type()
    for source in sources:
        settings = parse_settings(cls.settings_type, cls.prefix, source, base=settings)
    return settings


__all__ = [
    "PLANNERS",
    "GradientPlanner",
    "GradientSettings",
    "ILQGPlanner",
    "ILQGSettings",
    "IterationStats",
    "Planner",
    "PlanningProblem",
    "Policy",
    "SamplingPlanner",
    "SamplingSettings",
    "Trajectory",
    "planner_class",
    "settings_by_prefix",
    "planner_settings",
]
