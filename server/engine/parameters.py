"""The runtime cost configuration: weights, risk, task parameters and mode.

An agent holds one :class:`CostConfig` and replaces it whole (``dataclasses.replace``) when a
weight, parameter or mode changes, so a planner iteration that took a reference reads one
consistent snapshot from start to end.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from recede.server.engine.errors import InvalidArgumentError, NotFoundError, OutOfRangeError
from recede.server.engine.limits import MAX_WEIGHT
from recede.server.engine.spec import NumericParameter, SelectionParameter, TaskSpec


class ResidualParams(Mapping[str, float]):
    """Task parameters as the residual sees them: name -> value, plus the mode.

    Numeric parameters map to floats, selections to the chosen option's index (an int).
    """

    def __init__(self, values: Mapping[str, float | int], mode: str, mode_index: int):
        self._values = MappingProxyType(dict(values))
        self.mode = mode
        self.mode_index = mode_index

    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise NotFoundError("task parameter", name, self._values) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        return f"ResidualParams({dict(self._values)}, mode={self.mode!r})"


@dataclass(frozen=True)
class CostConfig:
    """An immutable snapshot of everything that shapes the cost.

    Attributes:
        weights: ``(M,)`` read-only term weights.
        risk: risk parameter ``R``.
        params: task parameters and mode.
    """

    weights: np.ndarray
    risk: float
    params: ResidualParams

    @classmethod
    def defaults(cls, spec: TaskSpec) -> CostConfig:
        """The configuration the task file declares."""
        values = {
            p.name: p.index if isinstance(p, SelectionParameter) else p.value
            for p in spec.parameters
        }
        weights = np.array([t.weight for t in spec.terms])
        weights.flags.writeable = False
        return cls(weights, spec.risk, ResidualParams(values, spec.modes[0], 0))

    def with_weights(self, spec: TaskSpec, changes: Mapping[str, float]) -> CostConfig:
        """A copy with some weights changed (names match case-insensitively, as MJPC).

        Raises:
            NotFoundError: for an unknown term name.
            InvalidArgumentError: for a negative or non-finite weight.
        """
        by_name = {t.name.lower(): t.index for t in spec.terms}
        weights = self.weights.copy()
        for name, value in changes.items():
            index = by_name.get(name.lower())
            if index is None:
                raise NotFoundError("cost term", name, spec.term_names)
            value = float(value)
            if not (math.isfinite(value) and value >= 0.0):
                raise InvalidArgumentError(
                    f"weight of cost term '{name}' must be finite and >= 0, got {value}"
                )
            if value > MAX_WEIGHT:
                raise OutOfRangeError(
                    f"weight of cost term '{name}' must be <= {MAX_WEIGHT:g}, got {value:g}")
            weights[index] = value
        weights.flags.writeable = False
        return CostConfig(weights, self.risk, self.params)

    def with_parameters(
        self, spec: TaskSpec, changes: Mapping[str, float | int | str]
    ) -> CostConfig:
        """A copy with some task parameters changed.

        Numeric parameters take a number inside their declared range; selections take an option
        name or index. Names may carry MJPC's ``residual_`` prefix.

        Raises:
            NotFoundError: for an unknown parameter or option.
            InvalidArgumentError: for a value of the wrong type or not finite.
            OutOfRangeError: for a value outside the parameter's range.
        """
        declared = {p.name: p for p in spec.parameters}
        values = dict(self.params)
        for raw_name, value in changes.items():
            name = raw_name[len("residual_"):] if raw_name.startswith("residual_") else raw_name
            p = declared.get(name)
            if p is None:
                raise NotFoundError("task parameter", raw_name, declared)
            if isinstance(p, SelectionParameter):
                values[name] = _selection_index(p, value)
            else:
                values[name] = _numeric_value(p, value)
        return CostConfig(
            self.weights,
            self.risk,
            ResidualParams(values, self.params.mode, self.params.mode_index),
        )

    def with_mode(self, spec: TaskSpec, mode: str | int) -> CostConfig:
        """A copy in another mode, given by exact name or index.

        Raises:
            NotFoundError: for an unknown mode.
        """
        if isinstance(mode, (int, np.integer)) and not isinstance(mode, bool):
            if not 0 <= mode < len(spec.modes):
                raise NotFoundError("mode", str(mode), spec.modes)
            index = int(mode)
        elif mode in spec.modes:
            index = spec.modes.index(mode)
        else:
            raise NotFoundError("mode", str(mode), spec.modes)
        return CostConfig(
            self.weights, self.risk, ResidualParams(self.params, spec.modes[index], index)
        )


def _selection_index(p: SelectionParameter, value: float | int | str) -> int:
    if isinstance(value, str):
        if value not in p.options:
            raise NotFoundError(f"option of selection '{p.name}'", value, p.options)
        return p.options.index(value)
    if isinstance(value, bool) or not float(value).is_integer():
        raise InvalidArgumentError(
            f"selection '{p.name}' takes an option name or index, got {value!r}"
        )
    if not 0 <= int(value) < len(p.options):
        raise OutOfRangeError(
            f"selection '{p.name}' index must be in [0, {len(p.options) - 1}], got {value}"
        )
    return int(value)


def _numeric_value(p: NumericParameter, value: float | int | str) -> float:
    if isinstance(value, (str, bool)):
        raise InvalidArgumentError(f"task parameter '{p.name}' takes a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InvalidArgumentError(f"task parameter '{p.name}' must be finite, got {value}")
    if not p.lower <= value <= p.upper:
        raise OutOfRangeError(
            f"task parameter '{p.name}' must be in [{p.lower:g}, {p.upper:g}], got {value:g}"
        )
    return value
