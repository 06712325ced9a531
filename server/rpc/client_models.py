"""Client models: the MJCF or mjb a CreateAgent request brings, checked before they cost anything.

A client's model must never read the server's files, and about 1 KB of MJCF must not make the
server hold gigabytes or compile for minutes. So a client model is

1. refused, before MuJoCo parses it, if any element or attribute could name a file or a
   directory (:func:`check_model_xml`: by rule, not by list), if it uses plugins (their sizes
   are decided by native code at compile time), or if its generators (``<replicate>``,
   ``<flexcomp>``, builtin meshes) would expand past :data:`MAX_ELEMENTS`;
2. parsed from memory (``MjSpec.from_string``), and its footprint estimated from the parsed spec
   against a :class:`ModelBudget` before it compiles (:func:`check_spec`);
3. compiled (or, for mjb, loaded from a virtual file), then checked again on the compiled sizes
   and for values MuJoCo would only trip over later: enums out of range, names that are not
   UTF-8, a first ``mj_step`` that fails (:func:`check_model`).

Over-budget models raise :class:`ModelBudgetError` (RESOURCE_EXHAUSTED); malformed ones
:class:`~recede.server.engine.errors.InvalidArgumentError` (INVALID_ARGUMENT). Messages name the
element and the limit, quote client text truncated to :data:`QUOTE_CHARS`, and never depend on
what exists on the server's disk (nothing is looked up before the refusal).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass

import mujoco
import numpy as np

from recede.server.engine.errors import InvalidArgumentError, NotFoundError
from recede.server.engine.planners import settings_by_prefix
from recede.server.engine.registry import TaskDefinition
from recede.server.engine.rollout import available_cpus
from recede.server.engine.spec import ModelSpecView, TaskSpecError, parse_task_spec
from recede.server.engine.task import Task

MIB = 2**20
#: Default of ``recede serve --max-model-memory`` (MiB).
DEFAULT_MAX_MODEL_MIB = 256
#: Elements (bodies, geoms, joints, sensors, assets, ...) a client model may have, generated
#: ones included: bounds parse and compile time (the largest built-in task has about 100).
MAX_ELEMENTS = 10_000
#: Keyframes a client model may have: MuJoCo's compile time grows with their square (100,000
#: took 16 s).
MAX_KEYS = 1_000
#: Vertices a builtin mesh may generate (the product of its ``params``).
MAX_BUILTIN_MESH = 200_000
#: Iterations any solver option (``iterations``, ``ls_iterations``, ``ccd_iterations``, ...) may
#: ask for: each is paid on every step of every rollout.
MAX_SOLVER_ITERATIONS = 1_000
#: Knots (rollouts x steps) planning is assumed to hold at once when estimating what each
#: per-step value (userdata, sensor data, state) costs: e.g. 128 rollouts of 256 steps.
PLANNING_KNOTS = 2**15
#: Bytes per element of one ``MjData`` beyond its per-value arrays (measured: 270 to 420).
DATA_BYTES_PER_ELEMENT = 512
#: Copies of asset and user data during compile (the spec's and the model's).
ASSET_COPIES = 2
#: MuJoCo's arena when a model sets none (measured: 13 to 14 MiB for the built-in tasks).
DEFAULT_ARENA = 16 * MIB
#: Characters of client text (names, paths) quoted in an error message.
QUOTE_CHARS = 100

_SOLVER_ITERATIONS = ("iterations", "ls_iterations", "noslip_iterations", "ccd_iterations",
                      "sdf_iterations", "sdf_initpoints")
# Compiled-model fields holding enum values, with their enums: MuJoCo's loader does not check
# them, and a bad one fails (or worse) only inside mj_step.
_ENUM_FIELDS = (
    ("opt.integrator", lambda m: [m.opt.integrator], mujoco.mjtIntegrator),
    ("opt.cone", lambda m: [m.opt.cone], mujoco.mjtCone),
    ("opt.jacobian", lambda m: [m.opt.jacobian], mujoco.mjtJacobian),
    ("opt.solver", lambda m: [m.opt.solver], mujoco.mjtSolver),
    ("jnt_type", lambda m: m.jnt_type, mujoco.mjtJoint),
    ("geom_type", lambda m: m.geom_type, mujoco.mjtGeom),
    ("actuator_trntype", lambda m: m.actuator_trntype, mujoco.mjtTrn),
    ("actuator_dyntype", lambda m: m.actuator_dyntype, mujoco.mjtDyn),
    ("actuator_gaintype", lambda m: m.actuator_gaintype, mujoco.mjtGain),
    ("actuator_biastype", lambda m: m.actuator_biastype, mujoco.mjtBias),
    ("sensor_type", lambda m: m.sensor_type, mujoco.mjtSensor),
    ("eq_type", lambda m: m.eq_type, mujoco.mjtEq),
)


class ModelBudgetError(Exception):
    """A client model would take more of the server's memory or time than it allows."""


@dataclass(frozen=True)
class ModelBudget:
    """What one client model may cost the server.

    Attributes:
        max_bytes: memory the model may make the server hold (``--max-model-memory``).
        data_copies: ``MjData`` an agent makes of its model (its own and its rollout threads').
        knots: :data:`PLANNING_KNOTS`.
    """

    max_bytes: int = DEFAULT_MAX_MODEL_MIB * MIB
    data_copies: int = 0
    knots: int = PLANNING_KNOTS

    @classmethod
    def for_server(cls, max_bytes: int, nthread: int | None = None) -> ModelBudget:
        """The budget of a server whose agents use ``nthread`` rollout threads (None: by CPU).

        An agent's rollout engine keeps one ``MjData`` per CPU (or thread) and as many again in
        its thread pool, plus three of its own.
        """
        return cls(max_bytes, data_copies=2 * max(available_cpus(), nthread or 0, 1) + 3)


def quoted(text: str, limit: int = QUOTE_CHARS) -> str:
    """``text`` cut to ``limit`` characters (marked with ``...``), for error messages."""
    return text if len(text) <= limit else text[:limit] + "..."


def _mib(n: float) -> str:
    return f"{n / MIB:.1f} MiB" if n < 100 * MIB else f"{n / MIB:,.0f} MiB"


def _numbers(text: str | None) -> list[float]:
    """The finite numbers in an attribute (others are left to MuJoCo, which refuses them)."""
    out = []
    for word in (text or "").split():
        try:
            v = float(word)
        except ValueError:
            continue
        if math.isfinite(v):
            out.append(v)
    return out


def _product(values: list[float]) -> float:
    return math.prod(max(1.0, abs(v)) for v in values)


def _local(name: str) -> str:
    return name.rsplit("}", 1)[-1]


def _names_a_path(attribute: str) -> bool:
    """Whether an MJCF attribute names a file or directory: ``file*`` or ``*dir``.

    MJCF's file attributes all start with ``file`` (``file``, a cube texture's ``fileright`` ...
    ``fileback``) and its directories all end with ``dir`` (``meshdir``, ``texturedir``,
    ``assetdir``); a light's ``dir`` is a direction.
    """
    name = attribute.lower()
    return name.startswith("file") or (name.endswith("dir") and name != "dir")


def check_model_xml(xml: str, budget: ModelBudget | None = None) -> None:
    """Refuses client MJCF that would read the server's files, run plugins or expand too far.

    Runs before MuJoCo sees the XML: nothing here touches the disk, so the answer is the same
    whether or not a named path exists.

    Args:
        xml: the client's MJCF.
        budget: what the model may cost (default: :class:`ModelBudget`'s defaults); checked
            here for what MuJoCo allocates while parsing (height fields' elevation data).

    Raises:
        InvalidArgumentError: malformed XML, an ``<include>``, an attribute naming a file or a
            directory, or a plugin; naming the element and attribute.
        ModelBudgetError: generators would make more than :data:`MAX_ELEMENTS` elements, a
            builtin mesh more than :data:`MAX_BUILTIN_MESH` vertices, or a height field more
            than the budget.
    """
    budget = budget or ModelBudget()
    try:
        root = ElementTree.fromstring(xml)
    except ElementTree.ParseError as e:
        raise InvalidArgumentError(f"model.xml: malformed XML: {e}") from None
    self_contained = ("would read the server's files; send a self-contained model (inline "
                      "includes, or send mjb)")
    generated = 0.0

    def visit(element: ElementTree.Element, copies: float) -> None:
        nonlocal generated
        tag = _local(element.tag)
        for attribute, value in element.attrib.items():
            if _names_a_path(_local(attribute)):
                raise InvalidArgumentError(
                    f"model.xml: <{quoted(tag)} {quoted(_local(attribute))}=\"{quoted(value)}\"> "
                    f"{self_contained}")
        if tag == "include":
            raise InvalidArgumentError(f"model.xml: <include> {self_contained}")
        if tag in ("plugin", "extension", "instance") or "plugin" in element.attrib:
            raise InvalidArgumentError(
                f"model.xml: <{quoted(tag)}>: client models may not use plugins (their sizes are "
                "decided by native code when the model compiles); send a model without them")
        if tag == "replicate":
            copies *= _product(_numbers(element.get("count")))
        own = 1.0
        if tag == "flexcomp":
            own = _product(_numbers(element.get("count")))
        if tag == "mesh" and element.get("builtin") is not None:
            vertices = _product(_numbers(element.get("params")))
            if vertices > MAX_BUILTIN_MESH:
                raise ModelBudgetError(
                    f"model.xml: <mesh name=\"{quoted(element.get('name', ''))}\" builtin=\""
                    f"{quoted(element.get('builtin', ''))}\" params=\""
                    f"{quoted(element.get('params', ''))}\"> would generate about "
                    f"{vertices:,.0f} vertices; client models may have at most "
                    f"{MAX_BUILTIN_MESH:,} per builtin mesh")
        if tag == "hfield":
            cells = _product(_numbers(element.get("nrow"))) * _product(
                _numbers(element.get("ncol")))
            if ASSET_COPIES * 4 * cells > budget.max_bytes:
                raise ModelBudgetError(
                    f"model.xml: <hfield name=\"{quoted(element.get('name', ''))}\" nrow=\""
                    f"{quoted(element.get('nrow', ''))}\" ncol=\"{quoted(element.get('ncol', ''))}"
                    f"\"> needs about {_mib(ASSET_COPIES * 4 * cells)} of the server's memory; a "
                    f"client model may take at most {_mib(budget.max_bytes)} (recede serve "
                    "--max-model-memory)")
        generated += copies * own
        if generated > MAX_ELEMENTS:
            raise ModelBudgetError(
                f"model.xml: <{quoted(tag)}> takes the model past {MAX_ELEMENTS:,} elements "
                f"(replicate and flexcomp counts multiplied out); client models may have at "
                f"most {MAX_ELEMENTS:,}")
        for child in element:
            visit(child, copies)

    visit(root, 1.0)


@dataclass
class _Footprint:
    """What a model costs, part by part: ``(label, bytes)``, each part already multiplied."""

    source: str
    parts: list

    def add(self, label: str, nbytes: float) -> None:
        if nbytes > 0:
            self.parts.append((label, float(nbytes)))

    def check(self, budget: ModelBudget) -> None:
        """Raises ModelBudgetError naming the largest part if the total exceeds the budget."""
        total = sum(n for _, n in self.parts)
        if total <= budget.max_bytes:
            return
        label, largest = max(self.parts, key=lambda p: p[1])
        raise ModelBudgetError(
            f"{self.source}: {label} needs about {_mib(largest)} of the server's memory, the "
            f"whole model about {_mib(total)}; a client model may take at most "
            f"{_mib(budget.max_bytes)} (recede serve --max-model-memory)")


def _per_step(footprint: _Footprint, budget: ModelBudget, label: str, values: float) -> None:
    """Adds ``values`` doubles held in every MjData and at every planning knot."""
    footprint.add(label, 8 * values * (budget.data_copies + budget.knots))


def _check_counts(source: str, elements: int, keys: int, option) -> None:
    if elements > MAX_ELEMENTS:
        raise ModelBudgetError(f"{source}: {elements:,} elements; client models may have at "
                               f"most {MAX_ELEMENTS:,}")
    if keys > MAX_KEYS:
        raise ModelBudgetError(f"{source}: {keys:,} keyframes (<size nkey> or <key>); client "
                               f"models may have at most {MAX_KEYS:,}")
    for name in _SOLVER_ITERATIONS:
        value = int(getattr(option, name))
        if value > MAX_SOLVER_ITERATIONS:
            raise ModelBudgetError(
                f"{source}: <option {name}=\"{value}\"> is over the limit for client models, "
                f"{MAX_SOLVER_ITERATIONS:,} (it is paid on every step of every rollout)")


def _spec_elements(spec: mujoco.MjSpec) -> int:
    groups = ("bodies", "joints", "geoms", "sites", "cameras", "lights", "actuators", "sensors",
              "tendons", "equalities", "flexes", "pairs", "excludes", "meshes", "textures",
              "materials", "hfields", "skins", "numerics", "texts", "tuples", "keys")
    return sum(len(getattr(spec, g)) for g in groups)


def _arena(spec: mujoco.MjSpec) -> tuple[str, float]:
    if spec.memory >= 0:
        return f"<size memory=\"{spec.memory}\">", float(spec.memory)
    # The legacy sizes: MuJoCo sizes the arena from them, quadratically in njmax (measured: 50
    # MiB at njmax=1000, 199 MiB at 2000).
    legacy = 8.0 * max(spec.nstack, 0) + 56.0 * max(spec.njmax, 0) ** 2 + 1024.0 * max(
        spec.nconmax, 0)
    if legacy:
        return (f"<size njmax=\"{spec.njmax}\" nconmax=\"{spec.nconmax}\" nstack="
                f"\"{spec.nstack}\">"), DEFAULT_ARENA + legacy
    return "the solver arena", DEFAULT_ARENA


def check_spec(spec: mujoco.MjSpec, budget: ModelBudget) -> None:
    """Refuses a parsed client model that reads files or would exceed ``budget``, before compile.

    Raises:
        InvalidArgumentError: the spec names a file or directory (a second line of defence
            behind :func:`check_model_xml`).
        ModelBudgetError: over an element, keyframe or iteration limit, or over the memory
            budget, naming the element that costs most.
    """
    source = "model.xml"
    for what, path in [("compiler meshdir", spec.meshdir), ("compiler texturedir",
                                                            spec.texturedir)] + [
            (f"{kind} '{e.name}' file", e.file)
            for kind, group in (("mesh", spec.meshes), ("texture", spec.textures),
                                ("hfield", spec.hfields), ("skin", spec.skins))
            for e in group] + [
            (f"texture '{t.name}' cube file", f) for t in spec.textures for f in t.cubefiles]:
        if path:
            raise InvalidArgumentError(f"{source}: {quoted(what)} \"{quoted(path)}\" would read "
                                       "the server's files; send a self-contained model")
    keys = max(spec.nkey, 0) + len(spec.keys)
    _check_counts(source, _spec_elements(spec), keys, spec.option)

    footprint = _Footprint(source, [])
    footprint.add(*_arena(spec))
    for t in spec.textures:
        square = t.type != mujoco.mjtTexture.mjTEXTURE_2D  # cube and skybox: 6 square faces
        width, height = max(t.width, 0), max(t.height, 0)
        pixels = width * max(height, 6 * width) if square else width * height
        footprint.add(f"<texture name=\"{quoted(t.name)}\" width=\"{t.width}\" height="
                      f"\"{t.height}\">", ASSET_COPIES * pixels * max(t.nchannel, 1))
    for h in spec.hfields:
        cells = max(max(h.nrow, 0) * max(h.ncol, 0), len(h.userdata))
        footprint.add(f"<hfield name=\"{quoted(h.name)}\" nrow=\"{h.nrow}\" ncol=\"{h.ncol}\">",
                      ASSET_COPIES * 4 * cells)
    for m in spec.meshes:
        floats = len(m.uservert) + len(m.usernormal) + len(m.usertexcoord) + len(m.userface)
        footprint.add(f"<mesh name=\"{quoted(m.name)}\">", ASSET_COPIES * 8 * floats)
    for n in spec.numerics:
        footprint.add(f"<numeric name=\"{quoted(n.name)}\" size=\"{n.size}\">",
                      8 * max(n.size, len(n.data)))

    joints = [int(j.type) for j in spec.joints]
    free, ball = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)
    nq = sum(7 if t == free else 4 if t == ball else 1 for t in joints)
    nv = sum(6 if t == free else 3 if t == ball else 1 for t in joints)
    na = sum(max(a.actdim, 1 if a.dyntype != mujoco.mjtDyn.mjDYN_NONE else 0)
             for a in spec.actuators)
    nu = len(spec.actuators)
    nmocap = sum(bool(b.mocap) for b in spec.bodies)
    per_key = 1 + nq + nv + na + nu + 7 * nmocap
    footprint.add(f"{keys:,} keyframes", 8 * keys * per_key)
    nuser = [("body", spec.nuser_body, spec.bodies), ("jnt", spec.nuser_jnt, spec.joints),
             ("geom", spec.nuser_geom, spec.geoms), ("site", spec.nuser_site, spec.sites),
             ("cam", spec.nuser_cam, spec.cameras), ("tendon", spec.nuser_tendon, spec.tendons),
             ("actuator", spec.nuser_actuator, spec.actuators),
             ("sensor", spec.nuser_sensor, spec.sensors)]
    for kind, n, elements in nuser:
        footprint.add(f"<size nuser_{kind}=\"{n}\">",
                      ASSET_COPIES * 8 * max(n, 0) * len(elements))

    elements = _spec_elements(spec)
    footprint.add(f"{elements:,} elements",
                  budget.data_copies * DATA_BYTES_PER_ELEMENT * elements)
    _per_step(footprint, budget, f"<size nuserdata=\"{spec.nuserdata}\">",
              max(spec.nuserdata, 0))
    for s in spec.sensors:
        dim = max(s.get_data_size(), 0)
        history = max(s.nsample, 0) * (dim + 1)
        _per_step(footprint, budget, f"sensor '{quoted(s.name)}' (dim {dim})", dim + history)
    _per_step(footprint, budget, "the state (qpos, qvel, act, ctrl, mocap)",
              nq + nv + na + nu + 7 * nmocap)
    footprint.check(budget)


def _check_names(model: mujoco.MjModel, source: str) -> None:
    """Refuses names and texts that are not UTF-8 (they fail later, wherever they are read)."""
    for what, buffer in (("a name", bytes(model.names)), ("a text", bytes(model.text_data))):
        for piece in buffer.split(b"\0"):
            try:
                piece.decode("utf-8")
            except UnicodeDecodeError as e:
                shown = piece.decode("utf-8", errors="backslashreplace")
                raise InvalidArgumentError(
                    f"{source}: {what} is not UTF-8 ({e.reason} at byte {e.start}): "
                    f"\"{quoted(shown)}\"") from None


def _check_enums(model: mujoco.MjModel, source: str) -> None:
    for field, values, enum in _ENUM_FIELDS:
        valid = {int(v) for v in enum.__members__.values()}
        for i, v in enumerate(np.asarray(values(model), dtype=np.int64).ravel()):
            if int(v) not in valid:
                at = "" if field.startswith("opt.") else f"[{i}]"
                names = ", ".join(f"{int(e)} ({n})" for n, e in enum.__members__.items())
                raise InvalidArgumentError(
                    f"{source}: {field}{at} is {int(v)}; expected one of {names}")


def check_model(model: mujoco.MjModel, budget: ModelBudget, source: str) -> None:
    """Checks a compiled client model before the agent copies it: sizes, enums, names, a step.

    Raises:
        ModelBudgetError: over a limit or the budget (on the compiled sizes).
        InvalidArgumentError: an enum out of range, a name that is not UTF-8, or a model whose
            first ``mj_step`` fails; naming the field and, for enums, the valid values.
    """
    elements = sum(int(getattr(model, n)) for n in (
        "nbody", "njnt", "ngeom", "nsite", "ncam", "nlight", "nu", "nsensor", "ntendon", "neq",
        "nflex", "npair", "nexclude", "nmesh", "ntex", "nmat", "nhfield", "nskin", "nnumeric",
        "ntext", "ntuple", "nkey"))
    _check_counts(source, elements, model.nkey, model.opt)
    footprint = _Footprint(source, [])
    footprint.add("the solver arena (narena)", model.narena)
    footprint.add("the compiled model", mujoco.mj_sizeModel(model))
    footprint.add(f"{elements:,} elements",
                  budget.data_copies * DATA_BYTES_PER_ELEMENT * elements)
    _per_step(footprint, budget, f"nuserdata {model.nuserdata}", model.nuserdata)
    _per_step(footprint, budget, f"nsensordata {model.nsensordata}",
              model.nsensordata + int(getattr(model, "nhistory", 0)))
    _per_step(footprint, budget, "the state (qpos, qvel, act, ctrl, mocap)",
              model.nq + model.nv + model.na + model.nu + 7 * model.nmocap)
    footprint.check(budget)
    _check_enums(model, source)
    _check_names(model, source)
    data = mujoco.MjData(model)
    try:
        mujoco.mj_step(model, data)
    except Exception as e:  # MuJoCo's mju_error: the model is inconsistent
        raise InvalidArgumentError(f"{source}: the model fails in its first mj_step: {e}") from None


def _compile_xml(xml: str, budget: ModelBudget) -> tuple[mujoco.MjSpec, mujoco.MjModel]:
    check_model_xml(xml, budget)
    try:
        # No include map, no assets: check_model_xml refused every path, so nothing is looked up.
        spec = mujoco.MjSpec.from_string(xml)
    except ValueError as e:
        raise TaskSpecError(f"MJCF does not load: {e}") from None
    check_spec(spec, budget)
    try:
        model = spec.compile()
    except ValueError as e:
        raise TaskSpecError(f"MJCF does not load: {e}") from None
    return spec, model


def _load_mjb(data: bytes, budget: ModelBudget) -> mujoco.MjModel:
    if len(data) > budget.max_bytes:
        raise ModelBudgetError(
            f"model.mjb: {_mib(len(data))}; a client model may take at most "
            f"{_mib(budget.max_bytes)} (recede serve --max-model-memory)")
    try:
        # A virtual file: the bytes never touch the disk and no other path is opened.
        return mujoco.MjModel.from_binary_path("model.mjb", {"model.mjb": bytes(data)})
    except Exception as e:  # MuJoCo raises ValueError or its own errors
        raise TaskSpecError(f"mjb does not load: {e}") from None


def load_client_model(definition: TaskDefinition, which: str, payload: str | bytes,
                      budget: ModelBudget) -> Task:
    """Builds ``definition``'s task on a client's model, checked at every step.

    Args:
        definition: the task whose residual runs on the model.
        which: ``"xml"`` or ``"mjb"`` (the request's ``model`` oneof).
        payload: the MJCF text or the mjb bytes.
        budget: what the model may cost.

    Raises:
        InvalidArgumentError: the model is malformed, names a file, breaks the task
            specification or lacks what the residual needs (messages start ``model.xml`` or
            ``model.mjb``, or with MuJoCo's words).
        TaskSpecError: the model does not load or breaks the task specification.
        ModelBudgetError: the model exceeds a limit or the memory budget.
    """
    source = f"model.{which}"
    if which == "xml":
        spec, model = _compile_xml(payload, budget)
    elif which == "mjb":
        model = _load_mjb(payload, budget)
        spec = None
    else:
        raise InvalidArgumentError(f"model: expected xml or mjb, got {quoted(which)}")
    check_model(model, budget, source)
    view = spec if spec is not None else ModelSpecView.of(model)
    try:
        task_spec = parse_task_spec(view, model, settings_by_prefix())
        return definition.task_class()(model, task_spec)
    except NotFoundError as e:  # the client's model lacks what the residual needs
        raise InvalidArgumentError(f"{source}: {e}") from None
