"""The planner registry: built-in planners and installed plugins, by name and MJPC index.

Two sources, one namespace:

* built-in: :data:`BUILTIN_PLANNERS`, the planners of this package;
* plugins: entry points in the group ``recede.planners`` of installed distributions, each naming
  a :class:`~recede.server.engine.planners.base.Planner` subclass (``"mypkg.cem:CrossEntropy"``).
  They load on first use; one that fails to load or breaks a rule below is logged and skipped,
  so a bad plugin cannot take the built-ins down.

:data:`PLANNERS` maps every registered name to its class (built-ins first, in index order);
:func:`planner_class` finds one by name or index; :func:`settings_by_prefix` gives the settings
classes that task files may set (``<prefix>_*`` numerics).

Writing a planner: a sampling planner subclasses
:class:`~recede.server.engine.planners.base.SamplingBasedPlanner` and supplies only
``draw_candidates`` (and ``update_nominal`` where the best candidate should not simply win):
:mod:`~recede.server.engine.planners.sampling` is the whole of predictive sampling. Any other
planner subclasses ``Planner`` and writes ``reset`` and ``optimize``.

Rules, checked for every plugin against the built-ins and the plugins before it:

* **Names** are lower case and unique: a plugin cannot take a built-in's name.
* **Settings prefixes** are unique, none starts another's (``sample`` would swallow
  ``sample_gradient_*``), and none is the framework's (``agent``, ``task``, ``residual``).
* **Indices** (MJPC's ``agent_planner``, how a task file names its planner):

  - 0-6 are MJPC's planners, in MJPC's order: 0 sampling, 1 gradient, 2 iLQG, 3 iLQS, 4 robust
    sampling, 5 cross entropy, 6 sample gradient. Only recede's implementation of that planner
    takes its index, so a task file's ``agent_planner`` means here what it means in MJPC.
  - 7-99 are recede's own built-in planners that MJPC lacks, fixed in order of arrival and never
    reused: 7 is MPPI's.
  - Plugins have no index by default (``index = NO_INDEX``): they are chosen by name
    (``--planner``, ``SetPlanner``, ``Agent(planner=...)``). A plugin that ``agent_planner``
    should select declares an index of 100 or more; the registry refuses a plugin index below 100
    and one that an earlier plugin holds.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import re
from collections.abc import Iterator, Mapping, Sequence
from functools import lru_cache
from importlib.metadata import entry_points
from typing import Any

from recede.server.engine.errors import NotFoundError
from recede.server.engine.planners.base import (
    NO_INDEX,
    IterationStats,
    Planner,
    PlanningProblem,
    Policy,
    SamplingBasedPlanner,
    StampedPolicy,
    Trajectory,
)
from recede.server.engine.planners.cross_entropy import CrossEntropyPlanner, CrossEntropySettings
from recede.server.engine.planners.gradient import GradientPlanner, GradientSettings
from recede.server.engine.planners.ilqg import ILQGPlanner, ILQGSettings
from recede.server.engine.planners.ilqs import ILQSPlanner, ILQSSettings
from recede.server.engine.planners.mppi import MPPIPlanner, MPPISettings
from recede.server.engine.planners.robust import ROBUST_PREFIX, RobustSettings
from recede.server.engine.planners.robust_sampling import (
    RobustSamplingPlanner,
    RobustSamplingSettings,
)
from recede.server.engine.planners.sample_gradient import (
    SampleGradientPlanner,
    SampleGradientSettings,
)
from recede.server.engine.planners.sampling import SamplingPlanner, SamplingSettings
from recede.server.engine.settings import SettingDoc, documented, parse_settings, to_numerics

log = logging.getLogger("recede.server")

ENTRY_POINT_GROUP = "recede.planners"
#: The smallest index a plugin may declare (0-6 are MJPC's planners, 7-99 recede's own).
PLUGIN_INDEX_START = 100

#: The planners of this package, by name.
BUILTIN_PLANNERS: dict[str, type[Planner]] = {
    SamplingPlanner.name: SamplingPlanner,
    GradientPlanner.name: GradientPlanner,
    ILQGPlanner.name: ILQGPlanner,
    ILQSPlanner.name: ILQSPlanner,
    RobustSamplingPlanner.name: RobustSamplingPlanner,
    CrossEntropyPlanner.name: CrossEntropyPlanner,
    SampleGradientPlanner.name: SampleGradientPlanner,
    MPPIPlanner.name: MPPIPlanner,
}

# MJPC's planner list, then recede's own to come: an index that we do not offer yet is named.
_MJPC_PLANNER_NAMES = (
    "sampling", "gradient", "ilqg", "ilqs", "robust sampling", "cross entropy", "sample gradient",
)
_RESERVED_INDICES = dict(enumerate(_MJPC_PLANNER_NAMES)) | {7: "mppi"}
_FRAMEWORK_PREFIXES = ("agent", "task", "residual")
_PREFIX = re.compile(r"[a-z][a-z0-9_]*")


def _describe(cls: type[Planner]) -> str:
    kind = "built-in" if BUILTIN_PLANNERS.get(cls.name) is cls else "plugin"
    return f"the {kind} planner '{cls.name}' ({cls.__module__}.{cls.__qualname__})"


def _check_plugin(target: Any, taken: Mapping[str, type[Planner]]) -> type[Planner]:
    """A plugin's class, checked against the rules and the planners registered before it.

    Raises:
        ValueError: naming the rule it breaks.
    """
    if not (inspect.isclass(target) and issubclass(target, Planner)):
        raise ValueError(f"names {target!r}, not a Planner subclass")
    cls = target
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(cls.__abstractmethods__))
        raise ValueError(f"{cls.__qualname__} is abstract: it does not implement {missing}")
    name, prefix = getattr(cls, "name", None), getattr(cls, "prefix", None)
    if not isinstance(name, str) or not name or name != name.lower():
        raise ValueError(f"{cls.__qualname__}.name must be a lower-case name, got {name!r}")
    if not isinstance(prefix, str) or not _PREFIX.fullmatch(prefix):
        raise ValueError(f"{cls.__qualname__}.prefix must be a lower-case identifier (the "
                         f"settings' numerics are <prefix>_*), got {prefix!r}")
    if prefix in _FRAMEWORK_PREFIXES:
        raise ValueError(f"settings prefix '{prefix}' is the framework's")
    settings_type = getattr(cls, "settings_type", None)
    if not (inspect.isclass(settings_type) and dataclasses.is_dataclass(settings_type)):
        raise ValueError(f"{cls.__qualname__}.settings_type must be a settings dataclass")
    try:
        documented(settings_type, prefix)
    except Exception as e:
        raise ValueError(f"{cls.__qualname__}.settings_type: defaults or docs missing "
                         f"({type(e).__name__}: {e})") from None
    known = {other.prefix for other in taken.values()}
    for shared in getattr(cls, "shared_prefixes", ()):
        if shared not in known or shared == prefix:
            raise ValueError(f"shared settings prefix {shared!r} is no other registered "
                             "planner's")
    index = cls.index
    if isinstance(index, bool) or not isinstance(index, int) or (
            index != NO_INDEX and index < PLUGIN_INDEX_START):
        raise ValueError(
            f"index {index!r} is not a plugin's: 0-6 are MJPC's planners and 7-99 recede's own; "
            f"declare {PLUGIN_INDEX_START} or more, or none (NO_INDEX: chosen by name)")
    for other in taken.values():
        if other.name == name:
            raise ValueError(f"planner name '{name}' clashes with {_describe(other)}")
        if (prefix + "_").startswith(other.prefix + "_") or (
                other.prefix + "_").startswith(prefix + "_"):
            raise ValueError(f"settings prefix '{prefix}' clashes with {_describe(other)}'s "
                             f"prefix '{other.prefix}'")
        if index != NO_INDEX and other.index == index:
            raise ValueError(f"index {index} clashes with {_describe(other)}")
    return cls


@lru_cache(maxsize=1)
def _plugins() -> dict[str, type[Planner]]:
    """Planners of installed distributions (entry points ``recede.planners``).

    A broken or clashing one is logged and skipped.
    """
    out: dict[str, type[Planner]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            cls = _check_plugin(ep.load(), BUILTIN_PLANNERS | out)
        except Exception as e:
            log.warning("skipping planner plugin %s = %s: %s", ep.name, ep.value, e)
            continue
        out[cls.name] = cls
    return out


class _Registry(Mapping[str, type[Planner]]):
    """Every registered planner by name: the built-ins, then the plugins (loaded on first use)."""

    def _all(self) -> dict[str, type[Planner]]:
        return BUILTIN_PLANNERS | _plugins()

    def __getitem__(self, name: str) -> type[Planner]:
        return self._all()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._all())

    def __len__(self) -> int:
        return len(self._all())

    def __repr__(self) -> str:
        return f"PLANNERS({', '.join(self)})"


#: Every registered planner by name (read-only): the built-ins, then the installed plugins.
PLANNERS: Mapping[str, type[Planner]] = _Registry()


def settings_by_prefix() -> dict[str, type]:
    """The settings class of every registered planner, by settings prefix."""
    return {cls.prefix: cls.settings_type for cls in PLANNERS.values()}


def planner_class(which: str | int) -> type[Planner]:
    """A planner class by name (case-insensitive) or by MJPC index.

    Raises:
        NotFoundError: for an unknown or not yet available planner, listing the available ones.
    """
    planners = dict(PLANNERS)
    if isinstance(which, int):
        for cls in planners.values():
            if cls.index == which and which != NO_INDEX:
                return cls
        label = _RESERVED_INDICES.get(which, "?")
        raise NotFoundError("planner index", f"{which} ({label})",
                            [f"{c.index} ({c.name})" for c in planners.values()
                             if c.index != NO_INDEX])
    cls = planners.get(which.lower())
    if cls is None:
        raise NotFoundError("planner", which, planners)
    return cls


def planner_settings(
    cls: type[Planner], *sources: Mapping[str, Sequence[float]]
) -> Any:
    """A planner's settings: its defaults, overridden by each source of full-name numerics.

    A planner with ``shared_prefixes`` gets the settings of those planners too (parsed from the
    same sources), passed to its settings type by prefix.
    """
    settings = cls.settings_type()
    for source in sources:
        settings = parse_settings(cls.settings_type, cls.prefix, source, base=settings)
    if cls.shared_prefixes:  # the other planners' settings, parsed from the same sources
        owners = {other.prefix: other for other in PLANNERS.values()}
        own = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)}
        settings = cls.settings_type(**own, **{
            prefix: planner_settings(owners[prefix], *sources) for prefix in cls.shared_prefixes})
    return settings


def reads_robust(cls: type[Planner]) -> bool:
    """Whether a planner reads the template's ``robust_*`` settings (robust planning).

    Every sampling-based planner does, except one that owns the prefix (robust sampling).
    """
    return issubclass(cls, SamplingBasedPlanner) and ROBUST_PREFIX not in (
        cls.prefix, *cls.shared_prefixes)


def settings_numerics(cls: type[Planner], settings: Any,
                      robust: RobustSettings | None = None) -> dict[str, tuple[float, ...]]:
    """A planner's settings by full numeric name, shared and robust-planning ones included."""
    out = to_numerics(settings, cls.prefix)
    for prefix in cls.shared_prefixes:
        out.update(to_numerics(getattr(settings, prefix), prefix))
    if robust is not None and reads_robust(cls):
        out.update(to_numerics(robust, ROBUST_PREFIX))
    return out


def documented_settings(cls: type[Planner]) -> list[SettingDoc]:
    """Every setting a planner reads (:class:`SettingDoc`), shared ones included."""
    owners = {other.prefix: other for other in PLANNERS.values()}
    out = documented(cls.settings_type, cls.prefix)
    for prefix in cls.shared_prefixes:
        out += documented(owners[prefix].settings_type, prefix)
    if reads_robust(cls):
        out += documented(RobustSettings, ROBUST_PREFIX)
    return out


__all__ = [
    "BUILTIN_PLANNERS",
    "ENTRY_POINT_GROUP",
    "NO_INDEX",
    "PLANNERS",
    "PLUGIN_INDEX_START",
    "documented_settings",
    "reads_robust",
    "settings_numerics",
    "CrossEntropyPlanner",
    "CrossEntropySettings",
    "GradientPlanner",
    "GradientSettings",
    "ILQGPlanner",
    "ILQGSettings",
    "ILQSPlanner",
    "ILQSSettings",
    "IterationStats",
    "MPPIPlanner",
    "MPPISettings",
    "Planner",
    "PlanningProblem",
    "Policy",
    "RobustSamplingPlanner",
    "RobustSamplingSettings",
    "RobustSettings",
    "SampleGradientPlanner",
    "SampleGradientSettings",
    "SamplingBasedPlanner",
    "SamplingPlanner",
    "SamplingSettings",
    "StampedPolicy",
    "Trajectory",
    "planner_class",
    "planner_settings",
    "settings_by_prefix",
]
