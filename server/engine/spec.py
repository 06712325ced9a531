"""The task specification: cost terms, settings, parameters and modes, parsed once from MJCF.

A task file declares (see the specification's "Task Specification"):

* cost terms as ``<user>`` sensors, ``user="norm weight lo hi params..."``, in one contiguous
  block anywhere among the sensors (MJPC wants them first; here a robot model with its own sensors
  may be included before them); zeros after a norm's parameters are ignored (MuJoCo pads every
  sensor's ``user`` data with zeros to the longest, e.g. in ``MjSpec.to_xml()`` or a compiled
  model), any other extra value is an error;
* settings as ``<custom><numeric>``: ``agent_*``, planner-prefixed (``sampling_*``, ...) and
  ``task_risk``; an unknown name under one of these prefixes is an error;
* task parameters ``residual_<name>`` (``data="value [lo hi]"``) and selections
  ``residual_select_<name>`` (an option index) with ``<text name="residual_list_<name>"
  data="A|B|C">``;
* modes as ``<text name="task_transition" data="A|B|C">`` (one ``default_mode`` if absent);
* trace sensors ``trace0``, ``trace1``, ... (3-D positions drawn along plans).

Numerics with no known prefix belong to the task and are kept in :attr:`TaskSpec.numerics`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Union

import mujoco

from recede.server.engine.norms import NORM_PARAMETER_COUNT, NormType
from recede.server.engine.settings import AgentSettings, SettingsError, parse_settings

DEFAULT_MODE = "default_mode"
# Prefixes whose numerics the framework owns (planner prefixes are added from the registry).
_RESERVED_PREFIXES = ("agent_", "task_", "residual_")
_TASK_NUMERICS = ("task_risk",)


class TaskSpecError(ValueError):
    """The task's MJCF does not follow the task specification."""


@dataclass(frozen=True)
class CostTerm:
    """One cost term: a ``user`` sensor read as ``norm weight lo hi params...``.

    Attributes:
        name: the sensor's name, also the weight's name in the API.
        index: position among the terms.
        dim: residual dimension.
        adr: offset of this term in the stacked residual.
        norm: the norm.
        weight: default weight (>= 0).
        weight_range: ``(lo, hi)`` suggested weight range, for sliders.
        params: the norm's parameters (all > 0).
    """

    name: str
    index: int
    dim: int
    adr: int
    norm: NormType
    weight: float
    weight_range: tuple[float, float]
    params: tuple[float, ...]

    @property
    def slice(self) -> slice:
        """This term's entries in the stacked residual."""
        return slice(self.adr, self.adr + self.dim)


@dataclass(frozen=True)
class NumericParameter:
    """A ``residual_<name>`` task parameter with its default and optional range."""

    name: str
    value: float
    lower: float = -math.inf
    upper: float = math.inf


@dataclass(frozen=True)
class SelectionParameter:
    """A ``residual_select_<name>`` parameter: an index into named options."""

    name: str
    index: int
    options: tuple[str, ...]


Parameter = Union[NumericParameter, SelectionParameter]


@dataclass(frozen=True)
class TraceSensor:
    """A ``trace<k>`` sensor: a 3-D point drawn along plans."""

    name: str
    adr: int


@dataclass(frozen=True)
class TaskSpec:
    """Everything a task's MJCF declares beyond its physics, parsed and validated once.

    Attributes:
        terms: the cost terms in residual order.
        nresidual: total residual dimension (sum of term dims).
        parameters: task parameters in model order.
        modes: mode names (at least one).
        risk: default risk parameter ``R`` (``task_risk``).
        traces: the trace sensors.
        agent: the ``agent_*`` settings.
        cost_sensors: the cost-term sensors' block of ``sensordata`` (they read 0 there: the
            residual comes from :meth:`Task.residual`, not from a sensor callback); it need not
            start at 0.
        planner_numerics: numerics under a planner prefix, by full name (validated; an agent
            parses them, with its overrides, into its planner's settings).
        numerics: the task's own numerics (no known prefix), by name.
        texts: the task's own texts, by name.
    """

    terms: tuple[CostTerm, ...]
    nresidual: int
    parameters: tuple[Parameter, ...]
    modes: tuple[str, ...]
    risk: float
    traces: tuple[TraceSensor, ...]
    agent: AgentSettings
    cost_sensors: slice
    planner_numerics: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    numerics: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    texts: Mapping[str, str] = field(default_factory=dict)

    @property
    def term_names(self) -> tuple[str, ...]:
        """Cost-term names in order."""
        return tuple(t.name for t in self.terms)


def _sensor_label(i: int, name: str) -> str:
    return f"sensor {i} ('{name}')" if name else f"sensor {i} (unnamed)"


def _parse_terms(spec: mujoco.MjSpec) -> tuple[tuple[CostTerm, ...], range]:
    """The cost terms, and the sensor ids of their block."""
    terms: list[CostTerm] = []
    first: int | None = None  # sensor id of the first cost term
    block_end: str | None = None  # the first other sensor after the block of cost terms
    adr = 0
    for i, sensor in enumerate(spec.sensors):
        label = _sensor_label(i, sensor.name)
        if sensor.type != mujoco.mjtSensor.mjSENS_USER:
            if first is not None and block_end is None:
                block_end = label
            continue
        if block_end is not None:
            raise TaskSpecError(
                f"{label} is a user sensor after {block_end}, which ends the block of cost terms "
                f"that starts at {_sensor_label(first, terms[0].name)}: cost-term user sensors "
                "must be one contiguous block (other sensors may come before or after it)"
            )
        if first is None:
            first = i
        if not sensor.name:
            raise TaskSpecError(f"{label}: cost-term user sensors need a name")
        user = [float(v) for v in sensor.userdata]
        if len(user) < 4:
            raise TaskSpecError(
                f"cost term '{sensor.name}': user=\"norm weight lo hi [params...]\" needs at least "
                f"4 values, got {len(user)}"
            )
        # Before anything compares or converts them: int(nan) raises, and nan fails every test.
        bad = next((k for k, v in enumerate(user) if not math.isfinite(v)), None)
        if bad is not None:
            role = ("norm", "weight", "lo", "hi")[bad] if bad < 4 else f"parameter {bad - 4}"
            raise TaskSpecError(
                f"cost term '{sensor.name}': user=\"norm weight lo hi [params...]\" values must "
                f"be finite; value {bad} ({role}) is {user[bad]:g}"
            )
        if user[0] != int(user[0]) or int(user[0]) not in NormType._value2member_map_:
            valid = ", ".join(f"{n.value} ({n.name.lower()})" for n in NormType)
            raise TaskSpecError(
                f"cost term '{sensor.name}': unknown norm id {user[0]:g}; valid ids: {valid}"
            )
        norm = NormType(int(user[0]))
        nparams = NORM_PARAMETER_COUNT[norm]
        params = tuple(user[4:4 + nparams])
        # MuJoCo pads every sensor's user data with zeros to the longest (nuser_sensor): zeros
        # after the norm's parameters are padding, anything else is a mistake.
        extra = user[4 + nparams:]
        if len(params) != nparams or any(v != 0.0 for v in extra):
            given = len(params) + len(extra)
            while given > nparams and user[4 + given - 1] == 0.0:  # trailing zeros: padding
                given -= 1
            raise TaskSpecError(
                f"cost term '{sensor.name}': norm {norm.name.lower()} takes {nparams} "
                f"parameter(s) after 'norm weight lo hi', got {given}"
                + (" (only zeros, MuJoCo's padding, may follow them)" if extra else "")
            )
        for k, p in enumerate(params):
            if not p > 0.0:
                raise TaskSpecError(
                    f"cost term '{sensor.name}': norm parameter {k} must be > 0, got {p:g}"
                )
        weight, lo, hi = user[1:4]
        if not (math.isfinite(weight) and weight >= 0.0):
            raise TaskSpecError(f"cost term '{sensor.name}': weight must be >= 0, got {weight:g}")
        if not lo <= hi:
            raise TaskSpecError(
                f"cost term '{sensor.name}': weight range lo <= hi expected, got [{lo:g}, {hi:g}]"
            )
        dim = int(sensor.dim)
        if norm is NormType.NULL and dim != 1:
            raise TaskSpecError(f"cost term '{sensor.name}': the null norm needs dim=1, got {dim}")
        terms.append(CostTerm(sensor.name, len(terms), dim, adr, norm, weight, (lo, hi), params))
        adr += dim
    if not terms:
        raise TaskSpecError("the task declares no cost terms: add <user> sensors in <sensor>")
    return tuple(terms), range(first, first + len(terms))


def _parse_parameters(
    numerics: Mapping[str, tuple[float, ...]], texts: dict[str, str]
) -> tuple[Parameter, ...]:
    params: list[Parameter] = []
    for full, data in numerics.items():
        if full.startswith("residual_select_"):
            name = full[len("residual_select_"):]
            options_text = texts.pop(f"residual_list_{name}", None)
            if options_text is None:
                raise TaskSpecError(
                    f"selection parameter '{full}' needs a <text name=\"residual_list_{name}\" "
                    "data=\"A|B|...\"> with its options"
                )
            options = tuple(o.strip() for o in options_text.split("|"))
            if len(data) != 1 or data[0] != int(data[0]) or not 0 <= data[0] < len(options):
                raise TaskSpecError(
                    f"selection parameter '{full}': data must be one option index in "
                    f"[0, {len(options) - 1}], got {list(data)}"
                )
            params.append(SelectionParameter(name, int(data[0]), options))
        elif full.startswith("residual_"):
            name = full[len("residual_"):]
            if len(data) == 1:
                if not math.isfinite(data[0]):
                    raise TaskSpecError(
                        f"task parameter '{full}': value must be finite, got {data[0]:g}")
                params.append(NumericParameter(name, float(data[0])))
            elif len(data) == 3:
                value, lo, hi = (float(v) for v in data)
                if not lo <= value <= hi:
                    raise TaskSpecError(
                        f"task parameter '{full}': value {value:g} outside its range "
                        f"[{lo:g}, {hi:g}]"
                    )
                params.append(NumericParameter(name, value, lo, hi))
            else:
                raise TaskSpecError(
                    f"task parameter '{full}': data must be \"value\" or \"value lo hi\", got "
                    f"{len(data)} values"
                )
    leftover = [k for k in texts if k.startswith("residual_list_")]
    if leftover:
        raise TaskSpecError(
            f"text '{leftover[0]}' has no matching numeric "
            f"'residual_select_{leftover[0][len('residual_list_'):]}'"
        )
    return tuple(params)


def _parse_traces(spec: mujoco.MjSpec, model: mujoco.MjModel) -> tuple[TraceSensor, ...]:
    traces = []
    for i in range(model.nsensor):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i) or ""
        if name.startswith("trace"):
            if model.sensor_dim[i] != 3:
                raise TaskSpecError(
                    f"trace sensor '{name}' must be 3-dimensional (e.g. framepos), "
                    f"got dim {model.sensor_dim[i]}"
                )
            traces.append(TraceSensor(name, int(model.sensor_adr[i])))
    return tuple(traces)


def parse_task_spec(
    spec: mujoco.MjSpec, model: mujoco.MjModel, planner_settings: Mapping[str, type]
) -> TaskSpec:
    """Parses and validates a task's MJCF.

    Args:
        spec: the task file as an ``MjSpec`` (gives the exact ``user`` lengths).
        model: the compiled model of ``spec``.
        planner_settings: the registered planners' settings classes by prefix (``"sampling"``);
            every numeric under one of these prefixes must be a valid setting of that class.

    Returns:
        The task specification.

    Raises:
        TaskSpecError: naming the element and what was expected.
    """
    for i in range(model.nu):
        if not model.actuator_ctrllimited[i]:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) or f"#{i}"
            raise TaskSpecError(
                f"actuator '{name}' has no ctrlrange: planners need ctrlrange=\"lo hi\" on every "
                "actuator"
            )
    terms, term_sensors = _parse_terms(spec)
    numerics = {n.name: tuple(float(v) for v in n.data) for n in spec.numerics}
    texts = {t.name: t.data for t in spec.texts}

    planner_heads = tuple(p + "_" for p in planner_settings)
    planner_numerics, own = {}, {}
    for name, data in numerics.items():
        if name.startswith(planner_heads):
            planner_numerics[name] = data
        elif name.startswith("task_"):
            if name not in _TASK_NUMERICS:
                raise TaskSpecError(
                    f"unknown setting '{name}'; known 'task_*' numerics: "
                    f"{', '.join(_TASK_NUMERICS)}"
                )
        elif not name.startswith(_RESERVED_PREFIXES):
            own[name] = data
    try:
        agent = parse_settings(AgentSettings, "agent", numerics)
        for prefix, settings_type in planner_settings.items():
            parse_settings(settings_type, prefix, planner_numerics)
    except SettingsError as e:
        raise TaskSpecError(str(e)) from None
    risk_data = numerics.get("task_risk", (0.0,))
    if len(risk_data) != 1 or not math.isfinite(risk_data[0]):
        raise TaskSpecError(f"setting 'task_risk' takes one finite value, got {list(risk_data)}")

    modes_text = texts.pop("task_transition", None)
    if modes_text is None:
        modes: tuple[str, ...] = (DEFAULT_MODE,)
    else:
        modes = tuple(m.strip() for m in modes_text.split("|"))
        if any(not m for m in modes) or len(set(modes)) != len(modes):
            raise TaskSpecError(
                f"text 'task_transition' must list distinct, non-empty mode names separated by "
                f"'|', got \"{modes_text}\""
            )
    parameters = _parse_parameters(numerics, texts)
    return TaskSpec(
        terms=terms,
        nresidual=sum(t.dim for t in terms),
        parameters=parameters,
        modes=modes,
        risk=float(risk_data[0]),
        traces=_parse_traces(spec, model),
        agent=agent,
        cost_sensors=slice(
            int(model.sensor_adr[term_sensors[0]]),
            int(model.sensor_adr[term_sensors[-1]] + model.sensor_dim[term_sensors[-1]])),
        planner_numerics=MappingProxyType(planner_numerics),
        numerics=MappingProxyType(own),
        texts=MappingProxyType(texts),
    )


@dataclass(frozen=True)
class _Element:
    """An MjSpec-like view of one sensor, numeric or text of a compiled model."""

    name: str
    type: Any = None
    dim: int = 0
    userdata: tuple = ()
    data: Any = None


@dataclass(frozen=True)
class ModelSpecView:
    """What :func:`parse_task_spec` reads from an ``MjSpec``, recovered from a compiled model.

    A compiled model pads every sensor's ``user`` data with zeros to the longest; the parser
    ignores zeros after a norm's parameters, as in XML (a missing norm parameter then reads as 0
    and is reported as not positive).
    """

    sensors: tuple
    numerics: tuple
    texts: tuple

    @classmethod
    def of(cls, model: mujoco.MjModel) -> ModelSpecView:
        """The view of a compiled model."""
        name = lambda obj, i: mujoco.mj_id2name(model, obj, i) or ""  # noqa: E731
        sensors = []
        for i in range(model.nsensor):
            user = tuple(float(v) for v in model.sensor_user[i])
            sensors.append(_Element(name(mujoco.mjtObj.mjOBJ_SENSOR, i),
                                    type=mujoco.mjtSensor(model.sensor_type[i]),
                                    dim=int(model.sensor_dim[i]), userdata=user))
        numerics = tuple(
            _Element(name(mujoco.mjtObj.mjOBJ_NUMERIC, i), data=model.numeric_data[
                model.numeric_adr[i]:model.numeric_adr[i] + model.numeric_size[i]].tolist())
            for i in range(model.nnumeric))
        texts = tuple(
            _Element(name(mujoco.mjtObj.mjOBJ_TEXT, i), data=bytes(model.text_data[
                model.text_adr[i]:model.text_adr[i] + model.text_size[i] - 1]).decode())
            for i in range(model.ntext))
        return cls(tuple(sensors), numerics, texts)


def load_mjb(data: bytes) -> tuple[ModelSpecView, mujoco.MjModel]:
    """Loads a compiled model from bytes (through a virtual file: nothing touches the disk).

    Raises:
        TaskSpecError: the bytes are not a model of this MuJoCo version.
    """
    try:
        model = mujoco.MjModel.from_binary_path("model.mjb", {"model.mjb": bytes(data)})
    except Exception as e:  # MuJoCo raises ValueError or its own errors
        raise TaskSpecError(f"mjb does not load: {e}") from None
    return ModelSpecView.of(model), model


def load_mjcf(path: str | None = None, xml: str | None = None) -> tuple[mujoco.MjSpec, Any]:
    """Loads and compiles MJCF from a file path or an XML string.

    Args:
        path: the task file (its includes resolve relative to it).
        xml: the task as a string (exclusive with ``path``).

    Returns:
        ``(spec, model)``.

    Raises:
        TaskSpecError: the XML is malformed or does not compile; the message is MuJoCo's.
    """
    try:
        spec = mujoco.MjSpec.from_file(str(path)) if path is not None else (
            mujoco.MjSpec.from_string(xml)
        )
        model = spec.compile()
    except ValueError as e:
        raise TaskSpecError(f"MJCF does not load: {e}") from None
    return spec, model
