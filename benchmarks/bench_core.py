"""Planner benchmark: iterations against raw MuJoCo calls, and demo real-time factors.

Run from the repository root (after ``pip install -e .``)::

    python benchmarks/bench_core.py          # writes BENCHMARKS.md and benchmarks/results/core.json
    python benchmarks/bench_core.py --quick  # fewer repeats, for a smoke run

What it measures, in one run:

1. Iteration overhead. One predictive-sampling iteration (resample, noise, splines, rollout,
   residual, cost, selection, publication) against a bare ``mujoco.rollout`` call on the same
   batch: same model, start state, trajectories, steps and thread count (the count the planner's
   engine chose by timing). Two sizes: the cartpole at 32 trajectories x 25 steps, where fixed
   per-iteration costs dominate, and a 64 x 100 batch on a larger model with contacts (a 3-D
   quadruped, nq 15, nu 8). Planner and raw calls alternate in one loop, so machine noise hits
   both alike; the figure is the ratio of medians. Target: at most 1.15.
2. Derivative planners. iLQG iterations on the swimmer and on a humanoid-sized model (a free
   torso and 21 hinges, nq 28, nv 27, nu 21, floor contacts): the time per iteration split into
   derivatives, backward pass and rollouts, against a bare loop of ``mjd_transitionFD`` calls
   over the same knots on the same number of threads. Targets: derivatives within 1.2x of the
   bare calls; the backward pass under 10 % of the iteration.
3. The agent server (``bench_server.py``): loopback latency idle and while planning, PlannerStep
   over gRPC against in process, and resident memory with 0, 1 and 20 agents.
   Streaming (``bench_stream.py``): Zenoh state-in/action-out against gRPC, and the planning
   rate with and without a subscriber on every stream.
4. Closed-loop demos. ``recede demo`` on every registered task with its defaults: the real-time
   factor (sim time / wall time), the mean cost and whether the task's success criterion held.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import bench_server
import bench_stream
import mujoco
import mutation
import numpy as np
from mujoco import rollout as mj_rollout

from recede.server.engine.agent import Agent
from recede.server.engine.planners import settings_by_prefix
from recede.server.engine.rollout import available_cpus
from recede.server.engine.spec import load_mjcf, parse_task_spec
from recede.server.engine.task import Task
from recede.server.tools import bench as taskbench

ROOT = Path(__file__).resolve().parents[1]
TARGET_RATIO = 1.15

# A quadruped with a free torso, four two-joint legs and floor contacts: the "larger model".
QUADRUPED_XML = """
<mujoco model="bench quadruped">
  <option timestep="0.005"/>
  <default>
    <joint type="hinge" damping="0.2" limited="true" range="-60 60"/>
    <geom type="capsule" size="0.04" density="500"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="8"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="torso" pos="0 0 0.45">
      <freejoint name="root"/>
      <geom name="torso" type="box" size="0.3 0.15 0.05"/>
      {legs}
    </body>
  </worldbody>
  <actuator>{motors}</actuator>
  <custom>
    <numeric name="agent_horizon" data="0.495"/>
    <numeric name="agent_timestep" data="0.005"/>
    <numeric name="sampling_trajectories" data="64"/>
    <numeric name="sampling_spline_points" data="5"/>
    <numeric name="sampling_exploration" data="0.3"/>
  </custom>
  <sensor>
    <user name="Height" dim="1" user="6 10 0 100 0.05"/>
    <user name="Speed" dim="1" user="0 1 0 10"/>
    <user name="Control" dim="8" user="0 0.1 0 1"/>
    <framepos name="torso_pos" objtype="body" objname="torso"/>
    <velocimeter name="torso_vel" site="torso_site"/>
  </sensor>
</mujoco>
"""


def _quadruped_xml() -> str:
    legs, motors = [], []
    for name, x, y in [("fl", 0.25, 0.15), ("fr", 0.25, -0.15), ("bl", -0.25, 0.15),
                       ("br", -0.25, -0.15)]:
        legs.append(
            f'<body name="{name}_thigh" pos="{x} {y} 0">'
            f'<joint name="{name}_hip" axis="0 1 0"/>'
            f'<geom name="{name}_thigh" fromto="0 0 0 0 0 -0.2"/>'
            f'<body name="{name}_shin" pos="0 0 -0.2">'
            f'<joint name="{name}_knee" axis="0 1 0"/>'
            f'<geom name="{name}_shin" fromto="0 0 0 0 0 -0.2"/></body></body>'
        )
        motors.append(f'<motor name="{name}_hip" joint="{name}_hip"/>'
                      f'<motor name="{name}_knee" joint="{name}_knee"/>')
    xml = QUADRUPED_XML.replace("{legs}", "".join(legs) + '<site name="torso_site"/>')
    return xml.replace("{motors}", "".join(motors))


class BenchQuadruped(Task):
    """Stand at 0.45 m and walk forward at 0.5 m/s: a residual of realistic cost."""

    name = "bench_quadruped"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._pos, self._vel = self.sensor("torso_pos"), self.sensor("torso_vel")

    def residual(self, rollout, params):
        B, T = rollout.shape
        r = np.empty((B, T, 10))
        r[..., 0] = rollout.sensor(self._pos)[..., 2] - 0.45
        r[..., 1] = rollout.sensor(self._vel)[..., 0] - 0.5
        r[..., 2:] = rollout.ctrl
        return r


# A humanoid-sized model: a free torso and 21 hinges (abdomen 3, legs 2 x 6, arms 2 x 3).
HUMANOID_XML = """
<mujoco model="bench humanoid">
  <option timestep="0.005" integrator="implicitfast"/>
  <default>
    <joint type="hinge" damping="1" armature="0.02" limited="true" range="-60 60"/>
    <geom type="capsule" size="0.05" density="1000" condim="3" friction="0.8 0.05 0.05"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="40"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1"/>
    <body name="torso" pos="0 0 1.3">
      <freejoint name="root"/>
      <geom name="torso" fromto="0 -0.07 0 0 0.07 0" size="0.07"/>
      <geom name="head" type="sphere" pos="0 0 0.19" size="0.09"/>
      <site name="torso_site"/>
      <body name="pelvis" pos="0 0 -0.3">
        <joint name="abdomen_z" axis="0 0 1"/><joint name="abdomen_y" axis="0 1 0"/>
        <joint name="abdomen_x" axis="1 0 0"/>
        <geom name="pelvis" fromto="0 -0.07 0 0 0.07 0" size="0.09"/>
        {legs}
      </body>
      {arms}
    </body>
  </worldbody>
  <actuator>{motors}</actuator>
  <custom>
    <numeric name="agent_horizon" data="0.345"/>
    <numeric name="agent_timestep" data="0.015"/>
    <numeric name="ilqg_num_rollouts" data="8"/>
  </custom>
  <sensor>
    <user name="Height" dim="1" user="6 10 0 100 0.1"/>
    <user name="Upright" dim="1" user="0 3 0 10"/>
    <user name="Velocity" dim="2" user="0 1 0 10"/>
    <user name="Control" dim="21" user="3 0.1 0 1 0.3"/>
    <framepos name="torso_pos" objtype="site" objname="torso_site"/>
    <framezaxis name="torso_up" objtype="site" objname="torso_site"/>
    <subtreelinvel name="com_vel" body="torso"/>
  </sensor>
</mujoco>
"""


def _humanoid_xml() -> str:
    legs, arms, motors = [], [], []
    for side, y in (("right", -0.1), ("left", 0.1)):
        legs.append(
            f'<body name="{side}_thigh" pos="0 {y} -0.04">'
            f'<joint name="{side}_hip_x" axis="1 0 0"/><joint name="{side}_hip_z" axis="0 0 1"/>'
            f'<joint name="{side}_hip_y" axis="0 1 0"/>'
            f'<geom name="{side}_thigh" fromto="0 0 0 0 0 -0.34" size="0.06"/>'
            f'<body name="{side}_shin" pos="0 0 -0.4"><joint name="{side}_knee" axis="0 -1 0" '
            f'range="-160 0"/><geom name="{side}_shin" fromto="0 0 0 0 0 -0.3" size="0.05"/>'
            f'<body name="{side}_foot" pos="0 0 -0.39"><joint name="{side}_ankle_y" axis="0 1 0"/>'
            f'<joint name="{side}_ankle_x" axis="1 0 0"/>'
            f'<geom name="{side}_foot" fromto="-0.07 0 0 0.14 0 0" size="0.027"/></body></body>'
            f'</body>')
        arms.append(
            f'<body name="{side}_upper_arm" pos="0 {1.7 * y} 0.06">'
            f'<joint name="{side}_shoulder_1" axis="1 0 0"/>'
            f'<joint name="{side}_shoulder_2" axis="0 1 0"/>'
            f'<geom name="{side}_upper_arm" fromto="0 0 0 0 0 -0.28" size="0.04"/>'
            f'<body name="{side}_lower_arm" pos="0 0 -0.3"><joint name="{side}_elbow" '
            f'axis="0 1 0"/><geom name="{side}_lower_arm" fromto="0 0 0 0 0 -0.25" size="0.031"/>'
            f'</body></body>')
    joints = ["abdomen_z", "abdomen_y", "abdomen_x"] + [
        f"{side}_{j}" for side in ("right", "left")
        for j in ("hip_x", "hip_z", "hip_y", "knee", "ankle_y", "ankle_x")] + [
        f"{side}_{j}" for side in ("right", "left") for j in ("shoulder_1", "shoulder_2", "elbow")]
    motors = "".join(f'<motor name="{j}" joint="{j}"/>' for j in joints)
    return HUMANOID_XML.replace("{legs}", "".join(legs)).replace("{arms}", "".join(arms)).replace(
        "{motors}", motors)


class BenchHumanoid(Task):
    """Stand tall and still: height, upright, centre-of-mass velocity and control."""

    name = "bench_humanoid"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._pos, self._up = self.sensor("torso_pos"), self.sensor("torso_up")
        self._vel = self.sensor("com_vel")

    def residual(self, rollout, params):
        B, T = rollout.shape
        r = np.empty((B, T, 25))
        r[..., 0] = rollout.sensor(self._pos)[..., 2] - 1.3
        r[..., 1] = rollout.sensor(self._up)[..., 2] - 1.0
        r[..., 2:4] = rollout.sensor(self._vel)[..., :2]
        r[..., 4:] = rollout.ctrl
        return r


def bench_derivative_planner(agent: Agent, iterations: int, plant_steps: int) -> dict:
    """Times iLQG iterations by phase, and bare mjd_transitionFD calls over the same knots."""
    planner = agent.planner
    for _ in range(3):
        agent.planner_step()
    phases: dict[str, list[float]] = {}
    for _ in range(iterations):
        stats = agent.planner_step()
        for _ in range(plant_steps):
            agent.step()
        for k, v in dict(stats.phases, total=stats.total_seconds).items():
            phases.setdefault(k, []).append(v)
    med = {k: float(np.median(v)) for k, v in phases.items()}

    # The bare calls: the published plan's knots, one mj_setState and mjd_transitionFD each
    # (warmstart cleared, as the engine does), split over the derivative engine's threads as
    # evenly; alternated with the engine's full derivative computation on the same trajectory.
    engine = planner.derivatives
    best = agent.best_trajectory()
    model = agent.planning_model
    actions = np.vstack([best.actions, best.actions[-1:]])
    rollout, _ = planner.problem.engine.rollout(agent.state, actions[None])
    traj = rollout.row(0)
    T, nx, nu, ns = traj.shape[1], engine.nx, model.nu, model.nsensordata
    spec = int(mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS
               | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_ACT
               | mujoco.mjtState.mjSTATE_CTRL)
    states = np.concatenate([traj.time[0, :, None], traj.qpos[0], traj.qvel[0], traj.act[0],
                             traj.ctrl[0]], axis=1)
    datas = [mujoco.MjData(model) for _ in range(engine.nthread)]
    mats = [(np.zeros((nx, nx)), np.zeros((nx, nu)), np.zeros((ns, nx)), np.zeros((ns, nu)))
            for _ in range(engine.nthread)]

    def bare(k: int, knots: np.ndarray) -> None:
        d, (A, B, C, D) = datas[k], mats[k]
        for t in knots:
            mujoco.mj_setState(model, d, states[t], spec)
            d.qacc_warmstart[:] = 0.0
            mujoco.mjd_transitionFD(model, d, engine.epsilon, engine.centered, A, B, C, D)

    parts = np.array_split(np.arange(T), engine.nthread)
    raw, ours = [], []
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max(engine.nthread - 1, 1)) as pool:
        for _ in range(max(iterations, 10)):
            t0 = time.perf_counter()
            futures = [pool.submit(bare, k, parts[k]) for k in range(1, len(parts))]
            bare(0, parts[0])
            for f in futures:
                f.result()
            t1 = time.perf_counter()
            engine.compute(traj, agent.config)
            t2 = time.perf_counter()
            raw.append(t1 - t0)
            ours.append(t2 - t1)
    raw_fd, derivatives = float(np.median(raw)), float(np.median(ours))
    rollouts = med.get("nominal", 0.0) + med.get("linesearch", 0.0)
    return {
        "knots": T, "nx": nx, "nu": nu, "threads": engine.nthread,
        "derivatives_alternated_ms": 1e3 * derivatives,
        "iteration_ms": 1e3 * med["total"],
        "derivatives_ms": 1e3 * med["derivatives"],
        "transition_ms": 1e3 * med["derivatives.transition"],
        "residual_ms": 1e3 * med["derivatives.residual"],
        "cost_ms": 1e3 * med["derivatives.cost"],
        "backward_ms": 1e3 * med["backward"],
        "rollouts_ms": 1e3 * rollouts,
        "raw_fd_ms": 1e3 * raw_fd,
        "derivatives_vs_raw": derivatives / raw_fd,
        "backward_share": med["backward"] / med["total"],
    }


def bench_iteration(agent: Agent, rounds: int, reps: int) -> dict:
    """Alternates planner iterations and raw rollouts of the same batch; returns medians.

    The raw rollout replays the planner's last batch (its start states and actions) through the
    engine's bare ``mujoco.rollout`` calls (same model, trajectories, steps and thread split,
    separate output buffers) with none of the planner's work; MuJoCo's own thread pool on the
    same batch is reported for reference.
    """
    planner, engine = agent.planner, agent.planner.problem.engine
    for _ in range(10):  # warm up: choose threads, fill caches, move off the start state
        agent.planner_step()
    B, T = planner.settings.trajectories, agent.settings.horizon_steps
    execution = engine.executions[(B, T)]
    model = agent.planning_model
    control, _, _, _, x0, _ = engine._buffers_for(B, T)
    control, x0 = control.copy(), x0.copy()
    out = (np.empty((B, T, x0.shape[1])), np.empty((B, T, model.nsensordata)), [model] * B)
    pool_threads = max(available_cpus(), 1)
    pool_datas = [mujoco.MjData(model) for _ in range(pool_threads)]
    plan_times, raw_times, pool_times = [], [], []
    with mj_rollout.Rollout(nthread=pool_threads) as pool:
        for _ in range(rounds):
            for _ in range(reps):
                t0 = time.perf_counter()
                agent.planner_step()
                t1 = time.perf_counter()
                engine.run(execution, x0, control, out)
                t2 = time.perf_counter()
                np.copyto(control, engine._buffers_for(B, T)[0])  # replay this very batch next
                np.copyto(x0, engine._buffers_for(B, T)[4])
                plan_times.append(t1 - t0)
                raw_times.append(t2 - t1)
            for _ in range(reps // 4):
                t0 = time.perf_counter()
                pool.rollout(out[2], pool_datas, x0, control, control_spec=engine._control_spec,
                             skip_checks=True, nstep=T,
                             state=out[0], sensordata=out[1])
                pool_times.append(time.perf_counter() - t0)
    plan, rawt = float(np.median(plan_times)), float(np.median(raw_times))
    return {
        "trajectories": B,
        "steps": T,
        "threads": execution.threads,
        "execution": execution.strategy,
        "plan_ms": 1e3 * plan,
        "raw_ms": 1e3 * rawt,
        "mujoco_pool_ms": 1e3 * float(np.median(pool_times)),
        "ratio": plan / rawt,
        "overhead_us": 1e6 * (plan - rawt),
        "samples": len(plan_times),
    }


def _markdown(results: dict) -> str:
    m = results["machine"]
    lines = [
        "# Benchmarks",
        "",
        "Written by `python benchmarks/bench_core.py` (see its docstring for the method); do not "
        "edit by hand.",
        "",
        f"Machine: {m['cpu']}, {m['cpus']} CPUs; Python {m['python']}, MuJoCo {m['mujoco']}, "
        f"NumPy {m['numpy']}; {m['platform']}. Run on {results['date']}.",
        "",
        "## Sampling iteration vs raw rollout (same batch, same threads)",
        "",
        f"Target: ratio <= {TARGET_RATIO}.",
        "",
        "| case | trajectories x steps | threads (execution) | iteration (ms) | raw rollout (ms) "
        "| ratio | overhead (us) | MuJoCo pool, all CPUs (ms) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results["iteration"].items():
        lines.append(
            f"| {name} | {r['trajectories']} x {r['steps']} | {r['threads']} ({r['execution']}) | "
            f"{r['plan_ms']:.3f} "
            f"| {r['raw_ms']:.3f} | {r['ratio']:.3f} | {r['overhead_us']:.0f} | "
            f"{r['mujoco_pool_ms']:.3f} |"
        )
    lines += [
        "",
        "Medians over alternating calls; the overhead is the planner's own Python work per "
        "iteration (noise, splines, residual, norms, selection).",
        "",
        "## iLQG iteration by phase, and derivatives vs bare `mjd_transitionFD` calls",
        "",
        "Targets: derivatives <= 1.2 x the bare calls; backward pass < 10 % of the iteration.",
        "",
        "| case | knots | nx / nu | threads | iteration (ms) | derivatives in the iteration (ms): "
        "transition + residual + cost | derivatives alternated with bare calls (ms) | bare FD "
        "calls (ms) | derivatives / bare | backward (ms, share) | rollouts (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results["derivatives"].items():
        lines.append(
            f"| {name} | {r['knots']} | {r['nx']} / {r['nu']} | {r['threads']} | "
            f"{r['iteration_ms']:.1f} | {r['derivatives_ms']:.1f}: {r['transition_ms']:.1f} + "
            f"{r['residual_ms']:.1f} + {r['cost_ms']:.1f} | {r['derivatives_alternated_ms']:.1f} | "
            f"{r['raw_fd_ms']:.1f} | "
            f"{r['derivatives_vs_raw']:.2f} | {r['backward_ms']:.1f} "
            f"({100 * r['backward_share']:.0f} %) | {r['rollouts_ms']:.1f} |"
        )
    lines += [
        "",
        *bench_server.markdown(results["server"]),
        *bench_stream.markdown(results["stream"]),
    ]
    lines += taskbench.markdown(results["demos"], results["machine"], results["date"])
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    parser.add_argument("--output", default=str(ROOT / "BENCHMARKS.md"), help="markdown report")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "core.json"),
                        help="machine-readable results")
    args = parser.parse_args()
    rounds, reps = (2, 50) if args.quick else (5, 200)

    results = {"machine": taskbench.machine(), "date": time.strftime("%Y-%m-%d"), "iteration": {}}
    print("iteration: cartpole 32 x 25", file=sys.stderr)
    with Agent("cartpole", settings={"sampling_trajectories": 32, "agent_horizon": 0.24}) as a:
        results["iteration"]["cartpole (small batch)"] = bench_iteration(a, rounds, reps)
    print("iteration: quadruped 64 x 100", file=sys.stderr)
    spec, model = load_mjcf(xml=_quadruped_xml())
    task = BenchQuadruped(model, parse_task_spec(spec, model, settings_by_prefix()))
    with Agent(task) as a:
        results["iteration"]["quadruped (large batch)"] = bench_iteration(
            a, rounds, max(reps // 10, 5))
    for name, r in results["iteration"].items():
        print(f"  {name}: ratio {r['ratio']:.3f} ({r['plan_ms']:.3f} vs {r['raw_ms']:.3f} ms, "
              f"{r['threads']} threads, {r['execution']})", file=sys.stderr)
    results["derivatives"] = {}
    print("ilqg: swimmer", file=sys.stderr)
    # Every knot differentiated at the original 0.01 s knots (the task now plans with 0.02 s knots
    # and derivatives at every other knot), so derivatives and bare calls cover the same knots.
    with Agent("swimmer", settings={"agent_timestep": 0.01, "ilqg_derivative_skip": 0}) as a:
        results["derivatives"]["swimmer"] = bench_derivative_planner(a, 10 if args.quick else 30, 1)
    print("ilqg: humanoid-sized", file=sys.stderr)
    spec, model = load_mjcf(xml=_humanoid_xml())
    task = BenchHumanoid(model, parse_task_spec(spec, model, settings_by_prefix()))
    with Agent(task, planner="ilqg") as a:
        results["derivatives"]["humanoid-sized"] = bench_derivative_planner(
            a, 5 if args.quick else 15, 3)
    for name, r in results["derivatives"].items():
        print(f"  {name}: iteration {r['iteration_ms']:.1f} ms, derivatives/bare "
              f"{r['derivatives_vs_raw']:.2f}, backward {100 * r['backward_share']:.0f} %",
              file=sys.stderr)
    print("server", file=sys.stderr)
    results["server"] = bench_server.bench_server(quick=args.quick)
    print("streaming", file=sys.stderr)
    results["stream"] = bench_stream.bench_stream(quick=args.quick)
    print("demos", file=sys.stderr)
    results["demos"] = taskbench.bench_tasks()

    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    output = Path(args.output)
    # The mutation section comes from its own, much longer run: carry it over.
    begin, end = mutation.BEGIN, mutation.END
    previous = output.read_text() if output.exists() else ""
    text = _markdown(results)
    if begin in previous and end in previous:
        kept = begin + previous.split(begin, 1)[1].split(end, 1)[0] + end
        text = text.rstrip("\n") + "\n\n" + kept + "\n"
    output.write_text(text)
    print(f"wrote {args.output} and {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
