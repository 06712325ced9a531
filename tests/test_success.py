"""Every built-in task's success criterion, judged on synthetic closed-loop logs.

A closed-loop run only shows that a criterion says "yes" to a good run; these tests also hand
each criterion runs it must reject. For every built-in task (parametrised from the registry, so a
new task is covered, or reported as uncovered, automatically) a case builds, from the task's own
model (home keyframe, sizes), one log that must pass and one or more that must fail, each a
small relative margin from a threshold on its side. Thresholds are read from the task modules'
constants, so the tests follow the code; quantities a criterion derives from the model (a head or
torso height, a tip-target distance) are set through forward kinematics, so the tests also catch
a criterion whose assumptions about its model went stale. Term values and costs in every log are
computed by the task's real residual and cost, as :func:`recede.server.tools.demo.run_closed_loop`
would record them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import mujoco
import numpy as np
import pytest

from recede.server.engine.cost import term_values
from recede.server.engine.parameters import CostConfig
from recede.server.engine.registry import load_task, task_definitions
from recede.server.engine.task import ClosedLoopLog, Rollout, Task
from recede.tasks.acrobot import residual as acrobot
from recede.tasks.cartpole import residual as cartpole
from recede.tasks.hand import residual as hand
from recede.tasks.humanoid_stand import residual as humanoid_stand
from recede.tasks.humanoid_walk import residual as humanoid_walk
from recede.tasks.panda import residual as panda
from recede.tasks.quadrotor import residual as quadrotor
from recede.tasks.quadruped_flat import quadruped
from recede.tasks.walker import residual as walker

BUILTIN = sorted(name for name, d in task_definitions().items() if d.source == "built-in")

# Relative distance of a synthetic log from a threshold: far enough that rounding cannot put it
# on the other side, near enough that a threshold moved by a few percent flips the verdict.
MARGIN = 0.02
# Logged run: long enough for the longest hold window (humanoid_walk's 2 s) plus a lead-in.
DURATION_S = 3.0
DT_S = 0.02
# Bisection on a joint angle stops when the bracket is this narrow (rad): far below MARGIN.
BISECT_TOL = 1e-10


@dataclass
class Draft:
    """A closed-loop log under construction: the home state repeated, to be edited by a case."""

    time: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    userdata: np.ndarray
    mode: np.ndarray
    parameters: dict[str, float] = field(default_factory=dict)

    def inside(self, window_s: float) -> np.ndarray:
        """Rows safely inside the final ``window_s`` seconds (the boundary row excluded)."""
        return self.time > self.time[-1] - window_s + DT_S / 2

    def outside(self, window_s: float) -> np.ndarray:
        """Rows safely before the final ``window_s`` seconds (the boundary row excluded)."""
        return self.time < self.time[-1] - window_s - DT_S / 2


@lru_cache(maxsize=None)
def _task(name: str) -> Task:
    return load_task(name)


def _home(task: Task) -> Draft:
    """The task's home keyframe held still for :data:`DURATION_S`, with default parameters."""
    m = task.model
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
    assert key >= 0, f"task '{task.name}' has no home keyframe"
    n = int(round(DURATION_S / DT_S)) + 1
    tile = lambda a: np.repeat(np.asarray(a, dtype=float)[None], n, axis=0)  # noqa: E731
    return Draft(
        time=np.linspace(0.0, DURATION_S, n),
        qpos=tile(m.key_qpos[key]),
        qvel=np.zeros((n, m.nv)),
        ctrl=np.zeros((n, m.nu)),
        mocap_pos=tile(m.key_mpos[key].reshape(m.nmocap, 3)),
        mocap_quat=tile(m.key_mquat[key].reshape(m.nmocap, 4)),
        userdata=np.zeros((n, m.nuserdata)),
        mode=np.zeros(n, dtype=int),
        parameters=dict(CostConfig.defaults(task.spec).params),
    )


def _forward(task: Task, qpos: np.ndarray, mocap_pos: np.ndarray | None = None) -> mujoco.MjData:
    """A forwarded ``MjData`` at ``qpos`` (for what a criterion derives from the model)."""
    data = mujoco.MjData(task.model)
    data.qpos[:] = qpos
    if mocap_pos is not None:
        data.mocap_pos[:] = mocap_pos
    mujoco.mj_forward(task.model, data)
    return data


def _finish(task: Task, d: Draft) -> ClosedLoopLog:
    """The log, with term values and costs from the task's real residual and cost."""
    config = CostConfig.defaults(task.spec).with_parameters(task.spec, d.parameters)
    data = mujoco.MjData(task.model)
    values = np.empty((len(d.time), len(task.spec.terms)))
    for k in range(len(d.time)):
        data.time, data.qpos[:], data.qvel[:], data.ctrl[:] = (
            d.time[k], d.qpos[k], d.qvel[k], d.ctrl[k])
        data.mocap_pos[:], data.mocap_quat[:] = d.mocap_pos[k], d.mocap_quat[k]
        data.userdata[:] = d.userdata[k]
        mujoco.mj_forward(task.model, data)
        r = task.residuals(Rollout.from_data(task.model, data), config.params)
        values[k] = term_values(task.spec.terms, r[0, 0])
    return ClosedLoopLog(time=d.time, qpos=d.qpos, qvel=d.qvel, ctrl=d.ctrl,
                         mocap_pos=d.mocap_pos, mocap_quat=d.mocap_quat, userdata=d.userdata,
                         term_values=values, cost=values @ config.weights, mode=d.mode,
                         parameters=dict(config.params))


def _bisect(f: Callable[[float], float], lo: float, hi: float, target: float) -> float:
    """The ``x`` in ``[lo, hi]`` where the monotone ``f`` crosses ``target``."""
    rising = f(hi) > f(lo)
    assert (f(lo) < target < f(hi)) if rising else (f(hi) < target < f(lo)), (lo, hi, target)
    while hi - lo > BISECT_TOL:
        mid = 0.5 * (lo + hi)
        if (f(mid) < target) == rising:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _lift(task: Task, d: Draft, row: int, z_index: int, measure: Callable[[mujoco.MjData], float],
          target: float) -> None:
    """Moves the root slide/free joint's height ``qpos[z_index]`` of one row.

    It moves so that ``measure`` (a height, linear in the root's height) reads ``target``.
    """
    now = measure(_forward(task, d.qpos[row], d.mocap_pos[row]))
    d.qpos[row, z_index] += target - now
    after = measure(_forward(task, d.qpos[row], d.mocap_pos[row]))
    assert after == pytest.approx(target, abs=1e-9), (task.name, after, target)


# -- the cases: one builder per task, returning the passing log and the named failing ones ------
#
# Each builder takes ``passing`` (the log that must pass) or the name of a failing variant. A
# variant changes one thing of the passing log: it crosses one threshold, by MARGIN.


def _particle_like(task: Task, variant: str, mocap: int) -> Draft:
    """Particle and swimmer: success is the goal (a mocap body) moving at least once."""
    d = _home(task)
    if variant == "passing":  # moved exactly once, the least that passes
        moved = d.time > DURATION_S / 2
        d.mocap_pos[moved, mocap, :2] += [0.05, -0.03]
    elif variant != "never moved":
        raise KeyError(variant)
    return d


def case_particle(task: Task, variant: str) -> Draft:
    return _particle_like(task, variant, task._goal)


def case_swimmer(task: Task, variant: str) -> Draft:
    return _particle_like(task, variant, task._target)


def case_cartpole(task: Task, variant: str) -> Draft:
    d = _home(task)
    goal = 0.5  # off zero, so a criterion that ignores the Goal parameter shows
    d.parameters["Goal"] = goal
    hinge, slider = task._hinge, task._slider
    before = d.outside(cartpole._HOLD_S)
    near_angle = (1 - MARGIN) * cartpole._UPRIGHT_RAD
    near_offset = (1 - MARGIN) * cartpole._CENTRED_M
    # Before the hold window anything goes: hanging, far off the goal.
    d.qpos[before, hinge], d.qpos[before, slider] = np.pi, goal - 1.0
    rows = np.flatnonzero(~before)  # the boundary row too: the window may include it
    # Inside: near the bound on both sides, and once a full turn on (the angle wraps).
    d.qpos[rows, hinge] = np.resize([near_angle, -near_angle, 2 * np.pi - near_angle], len(rows))
    d.qpos[rows, slider] = goal + np.resize([near_offset, -near_offset], len(rows))
    if variant == "tilted":  # rows[0] may be the boundary row: pick one safely inside
        d.qpos[rows[len(rows) // 2], hinge] = (1 + MARGIN) * cartpole._UPRIGHT_RAD
    elif variant == "off centre":
        d.qpos[rows[-1], slider] = goal - (1 + MARGIN) * cartpole._CENTRED_M
    elif variant != "passing":
        raise KeyError(variant)
    return d


def case_acrobot(task: Task, variant: str) -> Draft:
    # The criterion reads the Distance term's value: the tip-target distance is set here through
    # the model (shoulder angle, elbow straight) and the term value follows from the real cost.
    d = _home(task)

    def distance(shoulder: float) -> float:
        data = _forward(task, [shoulder, 0.0])
        delta = data.sensordata[task._tip] - data.sensordata[task._target]
        return float(np.linalg.norm(delta))

    assert distance(0.0) < 1e-9, "shoulder 0 should put the tip on the target"
    scale = {"passing": 1 - MARGIN, "never close": 1 + MARGIN}[variant]
    closest = _bisect(distance, 0.0, np.pi, scale * acrobot._REACHED_M)
    # A swing from hanging to the closest approach mid-run and back: the distance grows with
    # the shoulder angle on [0, pi], so the middle row is the closest.
    k = np.arange(len(d.time))
    middle = len(d.time) // 2
    d.qpos[:, 0] = closest + (np.pi - closest) * np.abs(k - middle) / middle
    d.qpos[:, 1] = 0.0
    return d


def case_walker(task: Task, variant: str) -> Draft:
    d = _home(task)
    goal = 1.0  # m/s
    d.parameters["Speed Goal"] = goal
    hold, before = d.inside(walker._HOLD_S), d.outside(walker._HOLD_S)
    torso_height = lambda data: float(data.sensordata[task._position][2])  # noqa: E731
    # Fallen before the window.
    rows_before = np.flatnonzero(before)
    d.qpos[rows_before, task._pitch] = np.pi / 2
    for k in rows_before:
        _lift(task, d, k, task._z, torso_height, 0.3)
    rows = np.flatnonzero(hold)
    window = d.time >= d.time[-1] - walker._HOLD_S
    t0 = d.time[window][0]
    speed = {"slow": goal - (1 + MARGIN) * walker._SPEED_TOLERANCE,
             "fast": goal + (1 + MARGIN) * walker._SPEED_TOLERANCE}.get(
        variant, goal + (1 - MARGIN) * walker._SPEED_TOLERANCE)
    d.qpos[window, task._x] = speed * (d.time[window] - t0)
    # Inside the window: tilted near the bound both ways (at the home height), and one row at
    # the lowest torso height that passes (upright, where the height is the torso's).
    tilt_rows, low_row = rows[1:-1:2], rows[2]
    d.qpos[tilt_rows, task._pitch] = np.resize([1, -1], len(tilt_rows)) * (
        1 - MARGIN) * walker._MAX_TILT_RAD
    d.qpos[low_row, task._pitch] = 0.0
    low = {"low": 1 - MARGIN}.get(variant, 1 + MARGIN) * walker._MIN_HEIGHT_M
    _lift(task, d, low_row, task._z, torso_height, low)
    if variant == "tilted":
        d.qpos[tilt_rows[-1], task._pitch] = -(1 + MARGIN) * walker._MAX_TILT_RAD
    elif variant not in ("passing", "slow", "fast", "low"):
        raise KeyError(variant)
    return d


def _feet_z(task: Task, data: mujoco.MjData) -> float:
    return 0.5 * float(data.sensordata[task._left][2] + data.sensordata[task._right][2])


def case_humanoid_stand(task: Task, variant: str) -> Draft:
    # Documented criterion: the head never below _MIN_HEAD_M (absolute), and at the end within
    # _HEIGHT_TOLERANCE of the Height Goal *above the feet*. The head's height above the feet
    # is a property of the posture, so the goal is placed relative to the home posture's.
    d = _home(task)
    root_z = task.joint_qpos("root") + 2
    data = _forward(task, d.qpos[-1])
    above_feet = float(data.site_xpos[task._head_site][2]) - _feet_z(task, data)
    tol = humanoid_stand._HEIGHT_TOLERANCE
    d.parameters["Height Goal"] = {
        "short of the goal": above_feet - (1 + MARGIN) * tol,
        "far from the goal": above_feet - 2 * tol,
    }.get(variant, above_feet - (1 - MARGIN) * tol)
    head = lambda data: float(data.site_xpos[task._head_site][2])  # noqa: E731
    dip = {"dipped": 1 - MARGIN}.get(variant, 1 + MARGIN) * humanoid_stand._MIN_HEAD_M
    _lift(task, d, len(d.time) // 3, root_z, head, dip)  # a crouch mid-run
    if variant not in ("passing", "dipped", "short of the goal", "far from the goal"):
        raise KeyError(variant)
    return d


def case_humanoid_walk(task: Task, variant: str) -> Draft:
    d = _home(task)
    root = task._root
    heading, goal = 0.7, float(d.parameters["Speed"])  # a heading off the x axis
    d.parameters["Heading"] = heading
    direction = np.array([np.cos(heading), np.sin(heading)])
    across = np.array([-direction[1], direction[0]])
    window = d.time >= d.time[-1] - humanoid_walk._HOLD_S
    t = d.time[window] - d.time[window][0]
    along = {"slow": goal - (1 + MARGIN) * humanoid_walk._SPEED_TOLERANCE}.get(
        variant, goal + (1 - MARGIN) * humanoid_walk._SPEED_TOLERANCE)
    # Walking at `along` on the heading, plus 1 m/s sideways that must not count.
    d.qpos[window, root:root + 2] = t[:, None] * (along * direction + 1.0 * across)
    d.qpos[d.outside(humanoid_walk._HOLD_S), root + 2] = 0.2  # fallen before the window
    low_row = np.flatnonzero(d.inside(humanoid_walk._HOLD_S))[3]
    d.qpos[low_row, root + 2] = {"low": 1 - MARGIN}.get(variant, 1 + MARGIN) * (
        humanoid_walk._MIN_TORSO_M)
    if variant not in ("passing", "slow", "low"):
        raise KeyError(variant)
    return d


def _counted(d: Draft, column: int, count: int) -> None:
    """A goal counter in ``userdata[:, column]`` rising evenly to ``count`` by the end."""
    d.userdata[:, column] = np.floor(np.linspace(0, count, len(d.time), endpoint=False) + 1e-9)
    d.userdata[-1, column] = count


def _quadruped(task: Task, variant: str) -> Draft:
    d = _home(task)
    laps = len(task.waypoints)
    # "lapped": a full loop of the waypoints, so the waypoint index (userdata[0]) is back at 0
    # while the goal count (userdata[1]) is high; a criterion reading the index fails it.
    goals = {"too few goals": quadruped._GOALS_FOR_SUCCESS - 1, "lapped": laps}.get(
        variant, quadruped._GOALS_FOR_SUCCESS)
    assert laps >= quadruped._GOALS_FOR_SUCCESS  # so that a full lap is a success
    _counted(d, 1, goals)
    d.userdata[:, 0] = d.userdata[:, 1] % laps  # the waypoint index, as the transition keeps it
    d.qpos[len(d.time) // 2, task._z] = {"low trunk": 1 - MARGIN}.get(variant, 1 + MARGIN) * (
        quadruped._MIN_TRUNK_M)
    if variant not in ("passing", "lapped", "too few goals", "low trunk"):
        raise KeyError(variant)
    return d


case_quadruped_flat = case_quadruped_hill = _quadruped


def case_hand(task: Task, variant: str) -> Draft:
    d = _home(task)
    _counted(d, 0, hand._GOALS_FOR_SUCCESS - {"passing": 0, "too few goals": 1}[variant])
    _counted(d, 1, 2)  # drops, recovered: they do not count against success
    return d


def case_quadrotor(task: Task, variant: str) -> Draft:
    d = _home(task)
    _counted(d, 1, quadrotor._GOALS_FOR_SUCCESS - (variant == "too few goals"))
    # On the floor during take-off: the criterion ignores the first second (a literal 1.0 in
    # tasks/quadrotor, not a named constant); half of it is safely inside.
    d.qpos[d.time < 0.5, task._z] = 0.0
    d.qpos[d.time >= 0.5, task._z] = 1.0
    row = np.flatnonzero(d.time > 2.0)[0]
    d.qpos[row, task._z] = {"on the floor": 1 - MARGIN}.get(variant, 1 + MARGIN) * (
        quadrotor._MIN_HEIGHT_M)
    if variant not in ("passing", "too few goals", "on the floor"):
        raise KeyError(variant)
    return d


def case_panda(task: Task, variant: str) -> Draft:
    # Only the final pose counts: the box sits at home all run and is at the goal at the end.
    d = _home(task)
    box = task._box_qpos
    goal_pos, goal_quat = d.mocap_pos[-1, task._goal], d.mocap_quat[-1, task._goal]
    distance = {"far": 1 + MARGIN}.get(variant, 1 - MARGIN) * panda._POSITION_TOLERANCE_M
    angle = {"turned": 1 + MARGIN}.get(variant, 1 - MARGIN) * panda._ANGLE_TOLERANCE_RAD
    offset = np.array([1.0, -2.0, 2.0]) / 3.0  # a unit vector off every axis
    turn, quat = np.empty(4), np.empty(4)
    mujoco.mju_axisAngle2Quat(turn, np.array([0.0, 0.6, 0.8]), angle)
    mujoco.mju_mulQuat(quat, goal_quat, turn)
    d.qpos[-1, box:box + 3] = goal_pos + distance * offset
    d.qpos[-1, box + 3:box + 7] = quat
    if variant not in ("passing", "far", "turned"):
        raise KeyError(variant)
    return d


# The failing variants of each task's case, by task name. A task missing here fails
# test_every_builtin_task_has_a_case.
CASES: dict[str, tuple[Callable[[Task, str], Draft], tuple[str, ...]]] = {
    "particle": (case_particle, ("never moved",)),
    "swimmer": (case_swimmer, ("never moved",)),
    "cartpole": (case_cartpole, ("tilted", "off centre")),
    "acrobot": (case_acrobot, ("never close",)),
    "walker": (case_walker, ("slow", "fast", "low", "tilted")),
    "humanoid_stand": (case_humanoid_stand,
                       ("dipped", "short of the goal", "far from the goal")),
    "humanoid_walk": (case_humanoid_walk, ("slow", "low")),
    "quadruped_flat": (case_quadruped_flat, ("too few goals", "low trunk")),
    "quadruped_hill": (case_quadruped_hill, ("too few goals", "low trunk")),
    "hand": (case_hand, ("too few goals",)),
    "quadrotor": (case_quadrotor, ("too few goals", "on the floor")),
    "panda": (case_panda, ("far", "turned")),
}

# Passing variants besides "passing", by task name.
MORE_PASSING: dict[str, tuple[str, ...]] = {"quadruped_flat": ("lapped",),
                                            "quadruped_hill": ("lapped",)}

def _failing_params():
    for name in BUILTIN:
        for variant in CASES.get(name, (None, ()))[1]:
            yield pytest.param(name, variant, id=f"{name}-{variant}")


def _judge(name: str, variant: str):
    task = _task(name)
    build, _ = CASES[name]
    verdict = task.success(_finish(task, build(task, variant)))
    assert verdict is not None, f"task '{name}' has no success criterion"
    # A numpy bool is accepted: several criteria return one (np.all, comparisons of arrays).
    assert type(verdict.success) is bool, verdict
    assert isinstance(verdict.reason, str) and verdict.reason.strip(), verdict
    return verdict


def test_builtin_tasks_are_found():
    assert {"particle", "cartpole", "panda"} <= set(BUILTIN)


@pytest.mark.parametrize("name", BUILTIN)
def test_every_builtin_task_has_a_case(name):
    assert name in CASES, f"task '{name}': add a synthetic pass/fail case to CASES"


@pytest.mark.parametrize("name", BUILTIN)
def test_every_builtin_task_defines_a_criterion(name):
    # Task.success returns None ("no criterion": recede demo then prints so and exits 0). Each
    # built-in task documents a criterion in the README, so each must override it.
    task = _task(name)
    assert type(task).success is not Task.success, f"task '{name}' has no success criterion"
    assert task.success(_finish(task, _home(task))) is not None


@pytest.mark.parametrize(("name", "variant"), [
    pytest.param(n, v, id=f"{n}-{v}") for n in BUILTIN if n in CASES
    for v in ("passing", *MORE_PASSING.get(n, ()))])
def test_a_run_just_inside_the_criterion_passes(name, variant):
    verdict = _judge(name, variant)
    assert verdict.success, verdict.reason


@pytest.mark.parametrize(("name", "variant"), list(_failing_params()))
def test_a_run_just_outside_the_criterion_fails(name, variant):
    verdict = _judge(name, variant)
    assert not verdict.success, verdict.reason
