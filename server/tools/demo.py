"""Closed-loop runs: plan, act, step the plant, as a robot under receding-horizon control.

How planning interleaves with the plant: the run is divided into control steps of one planning
timestep (``agent_timestep``). At the start of each control step the planner runs a fixed number
of iterations (``iterations``, default 1) from the current state; then the plant advances
``round(agent_timestep / physics timestep)`` physics steps, each applying the freshly published
policy at the current time (and running the task's transition). The run is synchronous: sim time
does not advance while the planner thinks, so results do not depend on the machine's speed, and
the real-time factor (sim time / wall time) says how fast the loop would have to run.

A plant under a remote agent (the gRPC or the Zenoh plant of :mod:`recede.server.tools.plants`) runs
the same loop, but the server plans: its summary (:class:`RemoteSummary`) reports the iterations
the server actually ran (from its planner statistics before and after the run), per second and
per control step, and the plant's round trips, rather than the iterations asked for.
"""

from __future__ import annotations

import math
import sys
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from recede.server.engine.task import ClosedLoopLog, Success
from recede.server.tools.plants import Plant, ServedPlant


@dataclass(frozen=True)
class RemoteSummary:
    """What a run under a remote agent cost: the server's planning and the plant's traffic.

    Attributes:
        transport: ``"grpc"`` or ``"zenoh"``.
        background: the server planned continuously (not per control step).
        realtime: the plant was paced to the wall clock.
        server_iterations: planner iterations the server ran during the run (its planner
            statistics' ``iterations`` after the run less before).
        iterations_per_second: ``server_iterations`` per second of wall time.
        iterations_per_control_step: ``server_iterations`` per control step.
        round_trips: requests the plant waited on an answer for (gRPC calls; over Zenoh, states
            whose action it waited for).
        round_trips_per_physics_step: ``round_trips`` per physics step.
        round_trips_per_control_step: ``round_trips`` per control step.
        states_sent: states the plant sent (``SetState`` calls, or Zenoh publications).
        states_per_physics_step: ``states_sent`` per physics step.
    """

    transport: str
    background: bool
    realtime: bool
    server_iterations: int
    iterations_per_second: float
    iterations_per_control_step: float
    round_trips: int
    round_trips_per_physics_step: float
    round_trips_per_control_step: float
    states_sent: int
    states_per_physics_step: float

    def to_json(self) -> dict:
        """The summary as plain JSON types."""
        return dict(self.__dict__)


@dataclass(frozen=True)
class DemoResult:
    """The outcome of a closed-loop run.

    Attributes:
        task: task name.
        planner: planner name.
        sim_time: simulated duration (s).
        wall_time: wall-clock duration (s).
        planning_time: wall time spent in planner iterations (s); for a remote plant, waiting
            on its ``planner_step`` (sending the state, and planning unless in the background).
        realtime_factor: ``sim_time / wall_time``.
        iterations: planner iterations run (for a remote plant: those the server ran).
        iterations_per_step: iterations asked for per control step (None when the server
            plans in the background: see ``remote``).
        control_timestep: length of a control step (s).
        physics_steps_per_control: plant steps per control step.
        term_names: cost-term names.
        weights: ``(M,)`` term weights during the run.
        actuator_names: the plant's actuator names (columns of ``log.ctrl``).
        mean_term_cost: ``(M,)`` time-mean weighted cost of each term.
        final_term_cost: ``(M,)`` weighted cost of each term at the end.
        mean_cost: time-mean of the weighted stage cost.
        final_cost: weighted stage cost at the end.
        success: the task's verdict (None if it has no criterion).
        log: the per-control-step record.
        remote: for a plant under a remote agent, what the server planned and the traffic
            (None for a local run).
        qpos_names: a label for each column of ``log.qpos`` (see :func:`state_names`).
        qvel_names: a label for each column of ``log.qvel``.
    """

    task: str
    planner: str
    sim_time: float
    wall_time: float
    planning_time: float
    realtime_factor: float
    iterations: int
    iterations_per_step: int | None
    control_timestep: float
    physics_steps_per_control: int
    term_names: tuple[str, ...]
    weights: np.ndarray
    actuator_names: tuple[str, ...]
    mean_term_cost: np.ndarray
    final_term_cost: np.ndarray
    mean_cost: float
    final_cost: float
    success: Success | None
    log: ClosedLoopLog = field(repr=False)
    remote: RemoteSummary | None = None
    qpos_names: tuple[str, ...] = ()
    qvel_names: tuple[str, ...] = ()

    def to_json(self) -> dict:
        """The summary as plain JSON types (no per-step log)."""
        out = {
            "task": self.task,
            "planner": self.planner,
            "sim_time": self.sim_time,
            "wall_time": self.wall_time,
            "planning_time": self.planning_time,
            "realtime_factor": self.realtime_factor,
            "iterations": self.iterations,
            "iterations_per_step": self.iterations_per_step,
            "control_timestep": self.control_timestep,
            "physics_steps_per_control": self.physics_steps_per_control,
            "mean_cost": self.mean_cost,
            "final_cost": self.final_cost,
            "terms": {
                name: {"mean": float(m), "final": float(f)}
                for name, m, f in zip(self.term_names, self.mean_term_cost, self.final_term_cost)
            },
            "success": None if self.success is None else bool(self.success.success),
            "success_reason": None if self.success is None else self.success.reason,
        }
        if self.remote is not None:
            out["remote"] = self.remote.to_json()
        return out


# The std of the velocity (m/s or rad/s, per degree of freedom) a seed > 0 adds to the start:
# small enough to leave the task as it was, large enough to set a closed loop that amplifies
# rounding onto another trajectory, as another processor or MuJoCo release would.
START_QVEL_STD = 0.01


def seeded_start(agent, seed: int) -> None:
    """Starts a run of seed ``seed`` from the agent's current state, varied by seed.

    Seed 0 starts exactly there (the task's ``home`` state, as MJPC does); any other seed adds
    a velocity drawn from ``N(0, START_QVEL_STD)`` per degree of freedom, from a generator of its
    own (the agent's planner and transition keep theirs). Results over several seeds then say
    what a closed loop does from nearly the same start, not only what one rounding of one
    trajectory does.

    Args:
        agent: the agent, its plant at the start, or a local plant under a remote agent
            (:mod:`recede.server.tools.plants`' gRPC plant, which sends the new state to the
            server).
        seed: the run's seed (the agent's own, by convention).
    """
    if seed == 0:
        return
    rng = np.random.default_rng([seed, 0x57A27])
    agent.set_state(qvel=agent.state.qvel + rng.normal(0.0, START_QVEL_STD, agent.model.nv))


def run_closed_loop(
    agent: Plant,
    duration: float,
    iterations_per_step: int = 1,
    progress: Callable[[float, float], None] | None = None,
    on_step: Callable[[], None] | None = None,
) -> DemoResult:
    """Runs the agent's task in closed loop from its current state.

    Args:
        agent: the plant (:class:`~recede.server.tools.plants.Plant`): the engine's agent (its
            plant state is advanced), or a local plant under a remote agent
            (:class:`~recede.server.tools.plants.ServedPlant`, whose summary then says what
            the server ran).
        duration: simulated seconds.
        iterations_per_step: planner iterations per control step.
        progress: called as ``progress(fraction_done, current_cost)`` after each control step.
        on_step: called with no arguments after each planner step and each physics step (a
            video's frame clock: :class:`recede.server.tools.video.DemoVideo`); its time
            counts in the wall time.

    Returns:
        The run's summary and log.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be > 0 s, got {duration}")
    if iterations_per_step < 1:
        raise ValueError(f"iterations per step must be >= 1, got {iterations_per_step}")
    model = agent.model
    control_dt = agent.settings.timestep
    substeps = max(1, round(control_dt / model.opt.timestep))
    nsteps = max(1, math.ceil(duration / (substeps * model.opt.timestep) - 1e-9))
    terms = agent.task.spec.terms
    fields = [k for k in ClosedLoopLog.__dataclass_fields__ if k != "parameters"]
    rows: dict[str, list] = {k: [] for k in fields}

    def record() -> None:
        s = agent.state
        values = agent.cost_term_values()
        row = [values[t.name] for t in terms]
        rows["time"].append(s.time)
        rows["qpos"].append(s.qpos)
        rows["qvel"].append(s.qvel)
        rows["ctrl"].append(agent.get_action())
        rows["mocap_pos"].append(s.mocap_pos)
        rows["mocap_quat"].append(s.mocap_quat)
        rows["userdata"].append(s.userdata)
        rows["term_values"].append(row)
        rows["cost"].append(float(np.dot(agent.config.weights, row)))
        rows["mode"].append(agent.config.params.mode_index)

    remote = isinstance(agent, ServedPlant)
    if remote:  # read before the clock starts: these calls are not the loop's
        iterations_before, traffic_before = agent.server_iterations(), agent.traffic()
    start = _time.perf_counter()
    planning = 0.0
    for k in range(nsteps):
        t0 = _time.perf_counter()
        agent.planner_step(iterations_per_step)
        planning += _time.perf_counter() - t0
        record()
        if on_step is not None:  # the first frame then shows the first plan
            on_step()
        for _ in range(substeps):
            agent.step()
            if on_step is not None:
                on_step()
        if progress is not None:
            progress((k + 1) / nsteps, rows["cost"][-1])
    record()
    wall = _time.perf_counter() - start
    summary = None
    iterations = nsteps * iterations_per_step
    if remote:
        summary = _remote_summary(agent, wall, nsteps, substeps, iterations_before,
                                  traffic_before)
        iterations = summary.server_iterations

    log = ClosedLoopLog(**{k: np.array(v) for k, v in rows.items()},
                        parameters=dict(agent.config.params))
    weights = agent.config.weights
    weighted = log.term_values * weights
    sim_time = float(log.time[-1] - log.time[0])
    qpos_names, qvel_names = state_names(model)
    return DemoResult(
        task=agent.task.name,
        planner=agent.planner.name,
        sim_time=sim_time,
        wall_time=wall,
        planning_time=planning,
        realtime_factor=sim_time / wall if wall > 0 else math.inf,
        iterations=iterations,
        iterations_per_step=None if remote and agent.background else iterations_per_step,
        control_timestep=substeps * model.opt.timestep,
        physics_steps_per_control=substeps,
        term_names=tuple(t.name for t in terms),
        weights=weights,
        actuator_names=tuple(
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) or f"u{i}"
            for i in range(model.nu)
        ),
        mean_term_cost=weighted.mean(axis=0),
        final_term_cost=weighted[-1],
        mean_cost=float(log.cost.mean()),
        final_cost=float(log.cost[-1]),
        success=agent.task.success(log),
        log=log,
        remote=summary,
        qpos_names=qpos_names,
        qvel_names=qvel_names,
    )


def state_names(model: mujoco.MjModel) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Labels of the ``qpos`` and ``qvel`` columns: the joint's name, with a suffix per axis.

    A hinge or slide joint's one column is its name; a free joint's are ``name.x``, ``.y``,
    ``.z``, then ``.qw`` .. ``.qz`` (positions) or ``.wx`` .. ``.wz`` (velocities); a ball
    joint's the quaternion or angular-velocity ones. Unnamed joints are ``joint<id>``.
    """
    free, ball = mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL
    qpos: list[str] = []
    qvel: list[str] = []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        kind = model.jnt_type[j]
        rotation_pos, rotation_vel = ("qw", "qx", "qy", "qz"), ("wx", "wy", "wz")
        if kind == free:
            qpos += [f"{name}.{a}" for a in ("x", "y", "z", *rotation_pos)]
            qvel += [f"{name}.{a}" for a in ("x", "y", "z", *rotation_vel)]
        elif kind == ball:
            qpos += [f"{name}.{a}" for a in rotation_pos]
            qvel += [f"{name}.{a}" for a in rotation_vel]
        else:
            qpos.append(name)
            qvel.append(name)
    return tuple(qpos), tuple(qvel)


def _remote_summary(plant, wall: float, nsteps: int, substeps: int, iterations_before: int,
                    traffic_before: dict[str, int]) -> RemoteSummary:
    """What the server ran and the plant sent during a run (counts after less before)."""
    iterations = plant.server_iterations() - iterations_before
    traffic = plant.traffic()
    trips = traffic["round_trips"] - traffic_before["round_trips"]
    states = traffic["states_sent"] - traffic_before["states_sent"]
    physics_steps = nsteps * substeps
    return RemoteSummary(
        transport=plant.transport,
        background=bool(plant.background),
        realtime=bool(plant.realtime),
        server_iterations=iterations,
        iterations_per_second=iterations / wall if wall > 0 else math.inf,
        iterations_per_control_step=iterations / nsteps,
        round_trips=trips,
        round_trips_per_physics_step=trips / physics_steps,
        round_trips_per_control_step=trips / nsteps,
        states_sent=states,
        states_per_physics_step=states / physics_steps,
    )


class ProgressBar:
    """A one-line text progress bar on a terminal stream (silent when not a terminal)."""

    def __init__(self, stream=None, width: int = 30, label: str = ""):
        stream = sys.stderr if stream is None else stream  # the current stderr, not import's
        self.stream, self.width, self.label = stream, width, label
        self.enabled = hasattr(stream, "isatty") and stream.isatty()
        self._last = -1

    def __call__(self, fraction: float, cost: float) -> None:
        """Redraws the bar at ``fraction`` done (0..1) with the latest cost."""
        if not self.enabled:
            return
        filled = int(fraction * self.width)
        percent = int(100 * fraction)
        if percent == self._last:
            return
        self._last = percent
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r{self.label}[{bar}] {percent:3d}%  cost {cost:9.4f}")
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()


def format_report(result: DemoResult) -> str:
    """A person-readable table of a closed-loop run."""
    remote = result.remote
    steps = (f"control step of {result.control_timestep:g} s "
             f"({result.physics_steps_per_control} physics steps)")
    if remote is not None and remote.background:
        interleaving = f"interleaving: the server plans in the background; one {steps}"
    else:
        interleaving = (f"interleaving: {result.iterations_per_step} planner iteration(s) per "
                        f"{steps}")
    if remote is None:
        waited = f"  (planning {result.planning_time:.3f} s)"
    elif remote.transport == "zenoh":  # planner_step sends nothing: the steps stream states
        waited = ""
    elif remote.background:
        waited = f"  (sending states {result.planning_time:.3f} s)"
    else:
        waited = f"  (sending states and planning {result.planning_time:.3f} s)"
    lines = [
        f"task {result.task}   planner {result.planner}",
        interleaving,
        "",
        f"  sim time          {result.sim_time:10.3f} s",
        f"  wall time         {result.wall_time:10.3f} s{waited}",
        f"  real-time factor  {result.realtime_factor:10.2f} x",
        f"  iterations        {result.iterations:10d}",
    ]
    if remote is not None:
        lines[-1] += (f"  (run by the server: {remote.iterations_per_second:.1f}/s, "
                      f"{remote.iterations_per_control_step:.2f} per control step)")
        waits = "gRPC calls" if remote.transport == "grpc" else "awaited answers, gRPC calls"
        lines += [
            f"  round trips       {remote.round_trips:10d}  "
            f"({remote.round_trips_per_physics_step:.2f} per physics step, "
            f"{remote.round_trips_per_control_step:.2f} per control step: {waits})",
            f"  states sent       {remote.states_sent:10d}  "
            f"({remote.states_per_physics_step:.2f} per physics step, over "
            f"{'gRPC' if remote.transport == 'grpc' else 'Zenoh'})",
        ]
    lines += [
        "",
        f"  {'term':<16}{'mean cost':>12}{'final cost':>12}",
    ]
    for name, mean, final in zip(result.term_names, result.mean_term_cost, result.final_term_cost):
        lines.append(f"  {name:<16}{mean:12.4f}{final:12.4f}")
    lines.append(f"  {'total':<16}{result.mean_cost:12.4f}{result.final_cost:12.4f}")
    lines.append("")
    if result.success is None:
        lines.append("success: (the task defines no criterion)")
    else:
        verdict = "yes" if result.success.success else "NO"
        lines.append(f"success: {verdict} - {result.success.reason}")
    return "\n".join(lines)


# Beyond this many columns a state panel has no legend (a humanoid's 28 would hide the lines).
_STATE_LEGEND_MAX = 10


def plot(result: DemoResult, path: str) -> None:
    """Writes a PNG of :func:`plot_figure`: cost terms, controls and states over time.

    Raises:
        RuntimeError: matplotlib is not installed (``pip install 'recede[plot]'``).
    """
    fig = plot_figure(result)  # first: it raises the install hint when matplotlib is missing
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_figure(result: DemoResult):  # -> matplotlib.figure.Figure (imported lazily)
    """The run's figure: weighted cost terms, controls, positions and velocities over time.

    One panel each, sharing the time axis; the state panels plot every ``qpos`` and ``qvel``
    column, labelled by :func:`state_names`.

    Raises:
        RuntimeError: matplotlib is not installed (``pip install 'recede[plot]'``).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("--plot needs matplotlib: pip install 'recede[plot]'") from None
    log = result.log
    fig, (ax_cost, ax_ctrl, ax_qpos, ax_qvel) = plt.subplots(4, 1, sharex=True, figsize=(8, 11))
    weighted = log.term_values * result.weights
    for i, name in enumerate(result.term_names):
        ax_cost.plot(log.time, weighted[:, i], label=name)
    ax_cost.plot(log.time, log.cost, "k", lw=1.5, label="total")
    ax_cost.set_ylabel("weighted cost")
    ax_cost.set_yscale("symlog", linthresh=1e-3)
    ax_cost.legend(loc="upper right", fontsize="small")
    ax_cost.set_title(f"{result.task} - {result.planner}")
    for j, name in enumerate(result.actuator_names):
        ax_ctrl.plot(log.time, log.ctrl[:, j], label=name)
    ax_ctrl.set_ylabel("control")
    ax_ctrl.legend(loc="upper right", fontsize="small")
    for ax, key, names, label in ((ax_qpos, "qpos", result.qpos_names, "position"),
                                  (ax_qvel, "qvel", result.qvel_names, "velocity")):
        values = getattr(log, key)
        # A result built without the model's names (older callers) still gets every column.
        names = names or tuple(f"{key}[{i}]" for i in range(values.shape[1]))
        label = f"{label} ({key})"
        for i, name in enumerate(names):
            ax.plot(log.time, values[:, i], label=name)
        ax.set_ylabel(label)
        if len(names) <= _STATE_LEGEND_MAX:
            ax.legend(loc="upper right", fontsize="small")
    ax_qvel.set_xlabel("time (s)")
    fig.tight_layout()
    return fig
