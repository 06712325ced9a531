"""Settings read from MJCF ``<custom><numeric>`` elements into frozen dataclasses.

A settings class is a frozen dataclass whose fields are declared with :func:`setting`. Its
numerics are named ``<prefix>_<field>`` (``agent_horizon``, ``sampling_trajectories``).
:func:`parse_settings` turns the numerics of one prefix into an instance, rejecting unknown names
(a typo must not pass silently), wrong value counts and out-of-range values with an error that
names the setting.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

T = TypeVar("T")


class SettingsError(ValueError):
    """A setting is unknown, malformed or out of range."""


class SettingsRangeError(SettingsError):
    """A setting's value lies outside its declared bounds."""


def setting(
    default: Any,
    *,
    doc: str,
    kind: type = float,
    lower: float | None = None,
    upper: float | None = None,
    lower_open: bool = False,
    choices: Mapping[int, str] | None = None,
    count: tuple[int, int] = (1, 1),
) -> Any:
    """Declares one setting field.

    Args:
        default: value when the MJCF does not set it.
        doc: one line for ``--help`` and docs, with units.
        kind: ``int``, ``float``, ``bool`` or ``tuple`` (several floats).
        lower: smallest allowed value (inclusive unless ``lower_open``).
        upper: largest allowed value (inclusive).
        lower_open: whether ``lower`` itself is excluded.
        choices: for enumerations: allowed integer values and their names.
        count: (min, max) number of values in ``data`` (tuples only).

    Returns:
        A dataclass field carrying the declaration in its metadata.
    """
    meta = dict(
        doc=doc, kind=kind, lower=lower, upper=upper, lower_open=lower_open, choices=choices,
        count=count,
    )
    return dataclasses.field(default=default, metadata=meta)


def _convert(name: str, values: Sequence[float], meta: Mapping[str, Any]) -> Any:
    kind = meta["kind"]
    lo_count, hi_count = meta["count"]
    if not lo_count <= len(values) <= hi_count:
        expected = str(lo_count) if lo_count == hi_count else f"{lo_count} to {hi_count}"
        raise SettingsError(f"setting '{name}' takes {expected} value(s), got {len(values)}")
    for v in values:
        if not math.isfinite(v):
            raise SettingsError(f"setting '{name}' must be finite, got {v}")
    out: list[Any] = []
    for v in values:
        if kind in (int, bool) and v != int(v):
            raise SettingsError(f"setting '{name}' must be an integer, got {v}")
        lower, upper = meta["lower"], meta["upper"]
        if lower is not None and (v < lower or (meta["lower_open"] and v == lower)):
            bound = f"> {lower}" if meta["lower_open"] else f">= {lower}"
            raise SettingsRangeError(f"setting '{name}' must be {bound}, got {v}")
        if upper is not None and v > upper:
            raise SettingsRangeError(f"setting '{name}' must be <= {upper}, got {v}")
        choices = meta["choices"]
        if choices is not None and int(v) not in choices:
            options = ", ".join(f"{k} ({label})" for k, label in choices.items())
            raise SettingsError(f"setting '{name}' must be one of {options}; got {v}")
        out.append(int(v) if kind is int else bool(v) if kind is bool else float(v))
    return tuple(out) if kind is tuple else out[0]


def parse_settings(
    cls: type[T], prefix: str, numerics: Mapping[str, Sequence[float]], base: T | None = None
) -> T:
    """Builds a settings object from the numerics of one prefix.

    Args:
        cls: the settings dataclass.
        prefix: the numeric-name prefix without its underscore (``"sampling"``).
        numerics: full numeric names (``"sampling_trajectories"``) to their values; names
            without this prefix are ignored.
        base: values to start from (defaults of ``cls`` if None).

    Returns:
        A new ``cls`` instance.

    Raises:
        SettingsError: for an unknown name under the prefix, or a bad value.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    changes: dict[str, Any] = {}
    head = prefix + "_"
    for full, values in numerics.items():
        if not full.startswith(head):
            continue
        key = full[len(head):]
        if key not in fields:
            known = ", ".join(head + k for k in fields)
            raise SettingsError(f"unknown setting '{full}'; known '{head}*' settings: {known}")
        changes[key] = _convert(full, list(values), fields[key].metadata)
    start = base if base is not None else cls()
    return dataclasses.replace(start, **changes)


def to_numerics(obj: Any, prefix: str) -> dict[str, tuple[float, ...]]:
    """A settings object as full numeric names to values (the inverse of parse_settings)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f"{prefix}_{f.name}"] = tuple(float(x) for x in v) if isinstance(v, tuple) else (
            float(v),)
    return out


@dataclasses.dataclass(frozen=True)
class SettingDoc:
    """One setting as a client sees it: enough to draw a control for it and check a value.

    Attributes:
        name: the full numeric name (``sampling_trajectories``).
        default: the default values.
        doc: one line, with units.
        kind: ``"int"``, ``"float"``, ``"bool"`` or ``"floats"`` (several values).
        lower: the smallest allowed value (None: no bound); excluded if ``lower_open``.
        upper: the largest allowed value, inclusive (None: no bound).
        lower_open: whether ``lower`` itself is excluded.
        choices: an enumeration's values and their names (empty: not an enumeration).
        count: how many values it takes, ``(min, max)``.
    """

    name: str
    default: tuple[float, ...]
    doc: str
    kind: str
    lower: float | None
    upper: float | None
    lower_open: bool
    choices: tuple[tuple[int, str], ...]
    count: tuple[int, int]


_KIND_NAMES = {int: "int", float: "float", bool: "bool", tuple: "floats"}


def documented(cls: type, prefix: str) -> list[SettingDoc]:
    """Every setting of a settings class, as :class:`SettingDoc`."""
    defaults = to_numerics(cls(), prefix)
    out = []
    for f in dataclasses.fields(cls):
        meta, name = f.metadata, f"{prefix}_{f.name}"
        lower, upper = meta["lower"], meta["upper"]
        if meta["kind"] is bool:
            lower, upper = 0.0, 1.0
        out.append(SettingDoc(
            name, defaults[name], meta["doc"], _KIND_NAMES[meta["kind"]],
            None if lower is None else float(lower), None if upper is None else float(upper),
            bool(meta["lower_open"]), tuple(sorted((meta["choices"] or {}).items())),
            tuple(meta["count"])))
    return out


INTEGRATORS = {0: "Euler", 1: "RK4", 2: "implicit", 3: "implicitfast"}


@dataclasses.dataclass(frozen=True)
class AgentSettings:
    """The ``agent_*`` settings: what is planned, over which horizon, with which model."""

    planner: int = setting(0, kind=int, lower=0, doc="planner index (0 sampling, as MJPC's list)")
    # The upper bounds keep a request's work finite (see limits.py); knots are at most 512.
    horizon: float = setting(0.5, lower=0.0, lower_open=True, upper=1000.0,
                             doc="planning horizon (s)")
    timestep: float = setting(
        0.01, lower=0.0, lower_open=True, upper=1.0, doc="timestep of the planning model (s)"
    )
    integrator: int = setting(
        -1, kind=int, choices={-1: "the model's", **INTEGRATORS},
        doc="integrator of the planning model (-1 keeps the model's)",
    )

    differentiable: int = setting(
        -1, kind=int, choices={-1: "the planner's default", 0: "off", 1: "on"},
        doc="soften contacts in the planning model (solimp[0] = 0), as MJPC; derivative "
        "planners default on",
    )
    # A cheaper planning model: the constraint solver of the copy the planner rolls out (the
    # plant keeps the task's). Fewer iterations stop the solver before it converges, which costs
    # accuracy only in contact-rich states; 0 keeps the model's own opt values.
    predict: int = setting(
        0, kind=int, choices={0: "off", 1: "on"},
        doc="background planning starts from the state predicted for when its plan will act "
        "(the state's age plus the last iteration's time, at the plant's measured rate), "
        "simulated under the current policy on the planning model",
    )
    solver_iterations: int = setting(
        0, kind=int, lower=0, upper=1000,
        doc="constraint-solver iterations of the planning model (opt.iterations; 0 keeps the "
        "model's)",
    )
    ls_iterations: int = setting(
        0, kind=int, lower=0, upper=1000,
        doc="line-search iterations of the planning model's solver (opt.ls_iterations; 0 "
        "keeps the model's)",
    )

    @property
    def horizon_steps(self) -> int:
        """Number of knots ``T``: ``int(horizon / timestep + 1)``, clamped to ``[2, 512]``."""
        # The small epsilon makes e.g. 0.3 / 0.1 count 4 knots, not 3 (float round-off).
        return int(min(max(self.horizon / self.timestep + 1.0 + 1e-9, 2), 512))
