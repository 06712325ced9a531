"""``recede bench live``: every task in wall-clock real time through the service.

For each task a ``recede serve`` subprocess starts on this machine (loopback gRPC, a Zenoh peer
on a free loopback port), and a local plant of the task runs from its ``home`` keyframe, paced
to the wall clock, twice, each time with its own agent on that server:

* ``grpc``: :class:`recede.server.tools.plants.control_plant.ControlPlant` (``realtime=True``):
  one Control call, the state sent on it after every physics step, the newest policy it
  brings back evaluated at the plant every physics step, no round trips; what ``recede demo
  TASK --server ADDRESS --stream --realtime`` runs.
* ``zenoh``: :class:`~recede.server.tools.plants.zenoh_plant.ZenohPlant` (``realtime=True``):
  the state published on ``in/state`` after every physics step, the newest policy from the
  ``policy`` stream evaluated every physics step; what ``recede demo TASK --server ADDRESS
  --zenoh --realtime`` runs.

Both are driven by :func:`recede.server.tools.demo.run_closed_loop`, so success is the task's
own criterion, judged as in ``recede demo``. Per run it records:

* ``success`` and the criterion's words: the task's criterion met, and the plant's clock kept
  (a real-time factor of at least :data:`CLOCK_KEPT` of its pace: a robot's loop cannot fall
  behind); ``realtime_factor`` (sim time / wall time);
* ``iterations_per_second`` and ``iterations_per_control_step``: the planner iterations the
  server ran during the run (``GetPlannerStats`` before and after);
* ``plan_age``: how old the plan is whose action the plant applies, p50/p99 in ms and, where it
  can be known, in iterations (how many newer iterations had already finished). See
  :class:`PlanAge`: the plants evaluate a policy that carries its publish time and report its
  age when they apply it (``plan_age()``). A plant asking for each action (``--action-per-step``
  plants) is measured from the streams instead: over Zenoh its action matched to its
  ``ActionSample``, which names the iteration; over gRPC the time since the newest iteration
  finished (``stats`` samples), a lower bound by the stream's latency;
* ``round_trips_per_physics_step``: requests the plant waited on an answer for during the run
  (gRPC calls, the demo's once-per-control-step record included, and Zenoh answers it awaited:
  none in real time), per physics step; ``states_sent_per_physics_step``: states it sent, over
  either transport (SetState, or a publication on ``in/state``);
* ``server_cpu``: the server process's CPU time (``/proc/PID/stat`` utime + stime, every
  thread) over the run's wall time, in cores (at most the machine's CPU count).

Results go to a section of ``BENCHMARKS.md`` (between markers) and a JSON file
(``benchmarks/results/live.json``). A run of some tasks (``--tasks``) or one transport replaces
those rows and keeps the others (from the JSON file, else from the markdown section) with the
dates they ran on; the new rows are marked ``(new)``.

:func:`recede.server.tools.plants.remote_plant` is the plant setup (shared with ``recede demo
--server``).
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import math
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recede.protocol.streams import agent_of
from recede.server.tools.exit_codes import EXIT_FAILED, EXIT_USAGE
from recede.server.tools.plants import remote_plant
from recede.server.tools.report import Report, kept_note, publish

if TYPE_CHECKING:
    from recede.client.stream import Streams
    from recede.server.engine.task import Task

TRANSPORTS = ("grpc", "zenoh")
BEGIN = "<!-- recede bench live: begin -->"
END = "<!-- recede bench live: end -->"


# -- what a run measures ----------------------------------------------------------------------


def process_cpu_seconds(pid: int) -> float | None:
    """CPU seconds (user + system, all threads) a process has used; None where unknown."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()  # after "pid (comm)": field 3 onwards
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


class _Calls:
    """Counts a plant's network calls (gRPC calls, Zenoh state publications) while active.

    Wraps methods on the instances (never the classes), so only this run's client and session
    count; :meth:`restore` takes the wrappers off. ``counts["states"]`` counts the states sent:
    every publication, and every gRPC request that carries a ``state`` (SetState, Update, ...).
    ``last_return`` is the ``perf_counter`` time the latest counted call returned: the moment a
    plant that just fetched an action applies it.
    """

    def __init__(self):
        self.counts = collections.Counter()
        self.last_return = -math.inf
        self.active = False
        self._wrapped: list[tuple[object, str]] = []

    def wrap(self, obj: object, method: str, kind: str) -> None:
        """Counts calls of ``obj.method`` as ``kind``."""
        original = getattr(obj, method)

        def counted(*args, **kwargs):
            try:
                return original(*args, **kwargs)
            finally:
                if self.active:
                    self.counts[kind] += 1
                    if kind == "rpcs" and _carries_state(args):
                        self.counts["states"] += 1
                    self.last_return = time.perf_counter()

        setattr(obj, method, counted)
        self._wrapped.append((obj, method))

    def paused(self, function):
        """``function``, its own calls not counted (a summary's reads are not the loop's)."""
        def uncounted(*args, **kwargs):
            active, self.active = self.active, False
            try:
                return function(*args, **kwargs)
            finally:
                self.active = active

        return uncounted

    def restore(self) -> None:
        """Removes the wrappers."""
        for obj, method in self._wrapped:
            vars(obj).pop(method, None)
        self._wrapped.clear()


def _carries_state(args: tuple) -> bool:
    """Whether a ``_call(method, request)`` sends a state (its request's ``state`` is set)."""
    request = args[1] if len(args) > 1 else None
    try:
        return "state" in request.DESCRIPTOR.fields_by_name and request.HasField("state")
    except AttributeError:
        return False


class PlanAge:
    """How old the plan is whose action the plant applies, one sample per physics step.

    A measure implements :meth:`applied`, called right after each plant step with the moment the
    action was applied (``perf_counter``), and records ``seconds`` (and, where it knows,
    ``iterations``: how many newer iterations had finished by then). :func:`plan_age_probe`
    picks one per plant; a better measure plugs in there.
    """

    method = ""

    def __init__(self):
        self.seconds: list[float] = []
        self.iterations: list[int] = []
        self.unmatched = 0  # steps whose plan could not be told (e.g. before the first plan)

    def applied(self, plant, applied_at: float, step_end: float) -> None:
        """Records the age of the plan the plant's last step applied.

        Args:
            plant: the plant (its ``data.ctrl`` holds the applied action).
            applied_at: when the action was applied (``time.perf_counter()``).
            step_end: when the step returned (after any pacing sleep).
        """

    def close(self) -> None:
        """Stops observing."""

    def summary(self) -> dict:
        """p50/p99 of the age in ms (and in iterations, when measured), with the sample count."""
        def pct(values, q, scale=1.0):
            return float(np.percentile(values, q)) * scale if len(values) else None

        return {
            "p50_ms": pct(self.seconds, 50, 1e3), "p99_ms": pct(self.seconds, 99, 1e3),
            "p50_iterations": pct(self.iterations, 50), "p99_iterations": pct(self.iterations, 99),
            "samples": len(self.seconds), "unmatched": self.unmatched, "method": self.method,
        }


class PlantReportedAge(PlanAge):
    """The plant's own account: ``plant.plan_age() -> (seconds | None, iterations | None)``.

    For plants that know which policy they evaluated (e.g. one that carries its publish time and
    iteration): the age of the policy whose action the last step applied.
    """

    method = "reported by the plant"

    def applied(self, plant, applied_at: float, step_end: float) -> None:  # noqa: D102
        seconds, iterations = plant.plan_age()
        if seconds is None:
            self.unmatched += 1
            return
        self.seconds.append(seconds)
        if iterations is not None:
            self.iterations.append(iterations)


class StreamedPlanAge(PlanAge):
    """The plan's age observed on the agent's Zenoh streams.

    Every iteration's ``stats`` sample (and, with ``match_actions``, its ``action`` samples)
    marks when the iteration became known at the plant's side. With ``match_actions`` (a Zenoh
    plant, which applies the latest ``ActionSample`` it received) the applied action is matched
    to the newest sample carrying it, whose ``iteration`` names the policy; without (a gRPC
    plant, whose GetAction evaluates the newest policy) the plan is the newest iteration known
    when the action was applied, and the age in iterations is not measured (0 by construction).
    Ages are lower bounds by the stream's latency.

    Args:
        streams: a session on the agent's server.
        agent_id: the agent (its stream keys).
        match_actions: match applied actions to ``action`` samples.
    """

    def __init__(self, streams: Streams, agent_id: str, match_actions: bool):
        super().__init__()
        self.match_actions = match_actions
        self.method = ("action sample's iteration" if match_actions else
                       "time since the newest iteration (stats stream)")
        self._lock = threading.Lock()
        self._times: list[float] = []      # arrival of each newer iteration, ascending
        self._numbers: list[int] = []      # its number
        self._first: dict[int, float] = {}
        self._recent: collections.deque = collections.deque(maxlen=256)  # (t, iteration, u)
        self._subs = [streams.subscribe(agent_id, "stats", latest=False,
                                        callback=lambda r: self._seen(r.message.iterations,
                                                                      r.received))]
        if match_actions:
            self._subs.append(streams.subscribe(agent_id, "action", latest=False,
                                                callback=self._on_action))

    def _seen(self, iteration: int, at: float) -> None:
        with self._lock:
            if iteration not in self._first:
                self._first[iteration] = at
            if not self._numbers or iteration > self._numbers[-1]:
                self._times.append(at)
                self._numbers.append(iteration)

    def _on_action(self, received) -> None:
        sample = received.message
        if sample.iteration > 0:
            self._seen(sample.iteration, received.received)
        with self._lock:
            self._recent.append((received.received, sample.iteration, sample.action))

    def _newest(self, at: float) -> tuple[int, float] | None:
        """The newest iteration known at ``at`` and when it became known."""
        k = bisect.bisect_right(self._times, at)
        return (self._numbers[k - 1], self._times[k - 1]) if k else None

    def applied(self, plant, applied_at: float, step_end: float) -> None:  # noqa: D102
        with self._lock:
            newest = self._newest(applied_at)
            if not self.match_actions:
                if newest is None:
                    self.unmatched += 1
                else:
                    self.seconds.append(max(0.0, applied_at - newest[1]))
                return
            ctrl = plant.data.ctrl
            match = next((it for t, it, u in reversed(self._recent)
                          if t <= step_end and np.array_equal(u, ctrl)), None)
            known = self._first.get(match) if match else None
            if known is None or newest is None:
                self.unmatched += 1
                return
            self.seconds.append(max(0.0, applied_at - known))
            self.iterations.append(max(0, newest[0] - match))

    def close(self) -> None:  # noqa: D102
        for sub in self._subs:
            sub.close()


class StateAge:
    """How old each iteration's start state was when it began, from the ``stats`` stream.

    The server stamps every iteration with the wall time from its start state's arrival to
    its start (``PlannerStats.state_age_seconds``); samples count while :attr:`active`.

    Args:
        streams: a session on the agent's server.
        agent_id: the agent (its stream keys).
    """

    def __init__(self, streams: Streams, agent_id: str):
        self.active = False
        self.seconds: list[float] = []
        self._sub = streams.subscribe(agent_id, "stats", latest=False, callback=self._on_stats)

    def _on_stats(self, received) -> None:
        if self.active and received.message.iterations > 0:
            self.seconds.append(received.message.state_age_seconds)

    def summary(self) -> dict:
        """p50/p99 of the age in ms, with the sample count."""
        ages = np.asarray(self.seconds) * 1e3
        return {"p50_ms": float(np.percentile(ages, 50)) if len(ages) else None,
                "p99_ms": float(np.percentile(ages, 99)) if len(ages) else None,
                "samples": len(ages)}

    def close(self) -> None:
        """Stops observing."""
        self._sub.close()


def plan_age_probe(plant, streams: Streams, agent_id: str, transport: str) -> PlanAge:
    """The best plan-age measure for ``plant``: its own if it reports one, else the streams'."""
    if callable(getattr(plant, "plan_age", None)):
        return PlantReportedAge()
    return StreamedPlanAge(streams, agent_id, match_actions=transport == "zenoh")


class _Instrumented:
    """A plant as :func:`run_closed_loop` drives it, timing each step for the plan-age probe."""

    def __init__(self, plant, calls: _Calls, probe: PlanAge):
        self._plant, self._calls, self._probe = plant, calls, probe
        self.physics_steps = 0

    # What a run's summary may read from a remote plant around the loop: calls not counted.
    _BOOKKEEPING = ("server_iterations", "traffic")

    def __getattr__(self, name):
        value = getattr(self._plant, name)
        if name in self._BOOKKEEPING and callable(value):
            return self._calls.paused(value)
        return value

    def step(self):
        started = time.perf_counter()
        state = self._plant.step()
        ended = time.perf_counter()
        self.physics_steps += 1
        # The action is applied once the step's last network call (GetAction; the state's
        # publication) returned; a plant that makes none applies it at once.
        last = self._calls.last_return
        self._probe.applied(self._plant, last if last > started else started, ended)
        return state


# -- one run, one task, the bench ----------------------------------------------------------------


#: A live plant must keep its clock: a run slower than this share of its pace (real time, or
#: 1/S of it) fails, whatever the task's criterion says (a robot's loop cannot fall behind).
CLOCK_KEPT = 0.95


def _verdict(result, slowdown: float) -> dict:
    """``success`` and ``reason`` of a live run: the task's criterion, and the plant's clock."""
    if result.success is None:
        return {"success": None, "reason": None}
    success, reason = bool(result.success.success), result.success.reason
    pace = result.realtime_factor * slowdown  # 1: the plant kept its pace exactly
    if pace < CLOCK_KEPT:
        success = False
        reason = (f"{reason}; the plant kept only {pace:.2f}x of its pace "
                  f"(needs {CLOCK_KEPT:g}x)")
    return {"success": success, "reason": reason}


def _error_row(task: str, transport: str, error: BaseException, slowdown: float = 1.0) -> dict:
    return {"task": task, "transport": transport, "planner": "-", "slowdown": slowdown,
            "success": False,
            "reason": f"error: {type(error).__name__}: {error}", "sim_time": 0.0,
            "wall_time": 0.0, "realtime_factor": None, "control_timestep": None,
            "physics_steps": 0, "iterations": None, "iterations_per_second": None,
            "iterations_per_control_step": None, "plan_age": PlanAge().summary(),
            "state_age": {"p50_ms": None, "p99_ms": None, "samples": 0},
            "rpcs": 0, "round_trips": 0, "states_sent": 0, "round_trips_per_physics_step": None,
            "states_sent_per_physics_step": None,
            "server_cpu": None, "load_average": _load()}


def _load() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def live_run(address: str, server_pid: int, task: Task, transport: str,
             duration: float | None = None, seed: int = 0, progress: bool = True,
             slowdown: float = 1.0) -> dict:
    """One real-time run of ``task`` against the server at ``address``; returns its row.

    Args:
        address: the server's gRPC ``host:port``.
        server_pid: its process id (for its CPU time).
        task: the task, built locally (the plant).
        transport: ``grpc`` or ``zenoh``.
        duration: sim seconds (default: the task's ``demo_duration``).
        seed: the agent's seed.
        progress: a progress bar on stderr (on a terminal).
        slowdown: run the plant at ``1 / slowdown`` of real time (S times the planning time
            per simulated second).
    """
    from recede.client.agent import RemoteAgent
    from recede.server.tools.demo import ProgressBar, run_closed_loop

    span = duration if duration is not None else task.demo_duration
    load = _load()
    with contextlib.ExitStack() as stack:
        client = stack.enter_context(RemoteAgent(task.name, server_address=address, seed=seed))
        agent_id = agent_of(client.stream_key)[1]
        # A gRPC plant has no Zenoh session: the probe's is opened before the plant, whose
        # clock starts when it is made.
        observer = (stack.enter_context(client.open_streams()) if transport == "grpc" else None)
        plant = stack.enter_context(remote_plant(client, task, zenoh=transport == "zenoh",
                                                 background=True, realtime=True,
                                                 slowdown=slowdown, stream=transport == "grpc"))
        probe = stack.enter_context(contextlib.closing(
            plan_age_probe(plant, observer or plant.streams, agent_id, transport)))
        ages = stack.enter_context(contextlib.closing(
            StateAge(observer or plant.streams, agent_id)))
        calls = _Calls()
        stack.callback(calls.restore)
        calls.wrap(client, "_call", "rpcs")
        if transport == "zenoh":
            calls.wrap(plant.streams, "publish_state", "states")
        else:  # the Control stream's states (its sends wait for nothing)
            calls.wrap(plant._control, "send", "states")
        awaited = getattr(plant, "awaited", 0)  # Zenoh answers a plant waited for
        before = client.planner_stats().iterations
        cpu0, wall0 = process_cpu_seconds(server_pid), time.perf_counter()
        calls.active = ages.active = True
        driven = _Instrumented(plant, calls, probe)
        pace = f" 1/{slowdown:g}" if slowdown != 1.0 else ""
        bar = ProgressBar(label=f"{task.name:<15} {transport:<5}{pace} ") if progress else None
        result = run_closed_loop(driven, span, 1, progress=bar)
        calls.active = ages.active = False
        cpu1, wall1 = process_cpu_seconds(server_pid), time.perf_counter()
        after = client.planner_stats().iterations
    wall = wall1 - wall0
    control_steps = max(1, len(result.log.time) - 1)
    iterations = after - before
    trips = calls.counts["rpcs"] + getattr(plant, "awaited", 0) - awaited
    physics = max(1, driven.physics_steps)
    return {
        "task": result.task, "transport": transport, "planner": result.planner,
        "slowdown": slowdown,
        **_verdict(result, slowdown),
        "sim_time": result.sim_time, "wall_time": result.wall_time,
        "realtime_factor": result.realtime_factor, "control_timestep": result.control_timestep,
        "physics_steps": driven.physics_steps, "iterations": iterations,
        "iterations_per_second": iterations / wall if wall > 0 else None,
        "iterations_per_control_step": iterations / control_steps,
        "plan_age": probe.summary(),
        "state_age": ages.summary(),
        "rpcs": calls.counts["rpcs"], "round_trips": trips, "states_sent": calls.counts["states"],
        "round_trips_per_physics_step": trips / physics,
        "states_sent_per_physics_step": calls.counts["states"] / physics,
        "server_cpu": (cpu1 - cpu0) / wall if None not in (cpu0, cpu1) and wall > 0 else None,
        "load_average": load,
    }


def _fmt(value, spec: str, none: str = "-") -> str:
    return none if value is None else format(value, spec)


def progress_line(r: dict) -> str:
    """One run's result in a line."""
    age = r["plan_age"]
    verdict = "-" if r["success"] is None else ("yes" if r["success"] else "NO")
    pace = f" at 1/{r['slowdown']:g}" if r.get("slowdown", 1.0) != 1.0 else ""
    return (f"  {r['task']} {r['transport']}{pace}: {_fmt(r['realtime_factor'], '.2f')}x real "
            "time, "
            f"{_fmt(r['iterations_per_second'], '.0f')} it/s "
            f"({_fmt(r['iterations_per_control_step'], '.2f')}/control step), plan age p50/p99 "
            f"{_fmt(age['p50_ms'], '.1f')}/{_fmt(age['p99_ms'], '.1f')} ms, "
            f"{_fmt(r['round_trips_per_physics_step'], '.2f')} round trips and "
            f"{_fmt(r['states_sent_per_physics_step'], '.2f')} states sent/physics step, server "
            f"{_fmt(r['server_cpu'], '.2f')} CPU; success {verdict} ({r['reason']})")


def bench_live(names: Sequence[str], transports: Sequence[str] = TRANSPORTS,
               duration: float | None = None, seed: int = 0, server_args: Sequence[str] = (),
               progress: bool = True, slowdowns: Sequence[float] = (1.0,)) -> list[dict]:
    """Runs each task live over each transport, one server subprocess per task; the rows.

    With several ``slowdowns`` each task and transport runs at each in turn until it succeeds:
    its row is the first successful run (or the last one), with ``slowdowns_tried`` and
    ``needs``, the smallest slowdown that succeeded (None: none did).

    Args:
        names: the tasks.
        transports: ``grpc`` and/or ``zenoh``.
        duration: sim seconds per run (default: each task's ``demo_duration``).
        seed: the agents' seed.
        server_args: more ``recede serve`` options (e.g. ``--tasks PATH``).
        progress: progress bars and a line per run on stderr.
        slowdowns: the plant's slowdowns to try, in order (1: real time).
    """
    from recede.client.agent import start_server
    from recede.server.engine.registry import load_task

    rows = []
    for name in names:
        task = load_task(name)
        proc, address = start_server(*server_args)
        try:
            for transport in transports:
                tried = []
                for slowdown in slowdowns:
                    try:
                        row = live_run(address, proc.pid, task, transport, duration, seed,
                                       progress, slowdown)
                    except Exception as e:  # a run that broke: a failed row saying why; go on
                        row = _error_row(task.name, transport, e, slowdown)
                    tried.append(slowdown)
                    if progress:
                        print(progress_line(row), file=sys.stderr, flush=True)
                    if row["success"] is not False:
                        break
                row["slowdowns_tried"] = tried
                row["needs"] = row["slowdown"] if row["success"] else None
                rows.append(row)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except Exception:  # stuck: it must not outlive the bench
                proc.kill()
                proc.wait()
    return rows


# -- the section and the JSON file --------------------------------------------------------------

COLUMNS = ("task", "transport", "planner", "slowdown needed", "sim (s)", "real-time factor",
           "iterations/s",
           "iterations/control step", "state age p50 / p99 (ms)", "plan age p50 / p99 (ms)",
           "plan age p99 (iterations)",
           "round trips/physics step", "states sent/physics step", "server CPU (cores)",
           "success", "date")


def _needs(r: dict) -> str:
    """The smallest slowdown that succeeded; ``> S`` past the largest tried.

    Rows from before slowdowns existed ran at 1.
    """
    tried = r.get("slowdowns_tried") or [r.get("slowdown", 1.0)]
    if r["success"] is None:
        return "-"
    return f"{r.get('slowdown', 1.0):g}" if r["success"] else f"> {max(tried):g}"


def _cells(r: dict) -> list[str]:
    """A run's cells, :data:`COLUMNS` but the date."""
    age = r["plan_age"]
    state = r.get("state_age") or {"p50_ms": None, "p99_ms": None}  # rows from before it
    verdict = "-" if r["success"] is None else ("yes" if r["success"] else "**no**")
    return [r["task"], r["transport"], r["planner"], _needs(r), f"{r['sim_time']:.2f}",
            _fmt(r["realtime_factor"], ".2f"), _fmt(r["iterations_per_second"], ".0f"),
            _fmt(r["iterations_per_control_step"], ".2f"),
            f"{_fmt(state['p50_ms'], '.1f')} / {_fmt(state['p99_ms'], '.1f')}",
            f"{_fmt(age['p50_ms'], '.1f')} / {_fmt(age['p99_ms'], '.1f')}",
            _fmt(age["p99_iterations"], ".0f"), _fmt(r["round_trips_per_physics_step"], ".2f"),
            _fmt(r["states_sent_per_physics_step"], ".2f"), _fmt(r["server_cpu"], ".2f"), verdict]


REPORT = Report(BEGIN, END, COLUMNS, ("task", "transport"), "runs", _cells)


def markdown(rows: Sequence[dict], host: dict, date: str, seed: int = 0,
             kept: Sequence[dict] = ()) -> list[str]:
    """The BENCHMARKS.md section: this run's ``rows``, and ``kept`` rows of earlier runs."""
    table = [(_cells(r), r.get("reason")) for r in rows]
    table += [(r["cells"] if "cells" in r else _cells(r), r.get("reason")) for r in kept]
    loads = [r["load_average"] for r in rows if r.get("load_average") is not None]
    load = (f" The 1-minute load average as runs began: {min(loads):.1f} to {max(loads):.1f}."
            if loads else "")
    ok = {t: sum(1 for c, _ in table if c[1] == t and c[-1] == "yes") for t in TRANSPORTS}
    total = {t: sum(1 for c, _ in table if c[1] == t) for t in TRANSPORTS}
    lines = [
        BEGIN,
        "## Tasks live, in wall-clock real time (`recede bench live`)",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs; Python {host['python']}, MuJoCo "
        f"{host['mujoco']}; run on {date}; server and plant share the machine.{load} Each task "
        f"runs from its `home` keyframe with its default planner and settings (seed {seed}) for "
        "its demo duration against its own `recede serve` subprocess, the plant paced to the "
        "wall clock, the server planning in the background: over `grpc` on one Control stream "
        "(`ControlPlant(realtime=True)`, as `recede demo --stream --realtime`) and over `zenoh` "
        "(`ZenohPlant(realtime=True)`, as `recede demo --zenoh --realtime`), the plant's state "
        "sent after every physics step and the newest policy evaluated at the plant. "
        "Iterations are the "
        "server's during the run; state age is how old each iteration's start state was when it "
        "began (from its arrival at the server; `PlannerStats.state_age_seconds`); plan age "
        "is the age of the plan whose action is applied: the plants evaluate the server's "
        "streamed policy and report the time since it was "
        "published (a plant asking for each action is matched to the streams instead; its age "
        "in iterations is measured over zenoh only, else `-`); "
        "round trips are gRPC calls (and Zenoh answers the plant waited for, none in real time) "
        "per physics step, states sent are over either transport; server CPU is the server "
        "process's CPU time over wall time (2.00 = both cores). Slowdown needed: the smallest "
        "slowdown S tried (the plant at 1/S of real time, S times the planning time per "
        "simulated second: the speed of machine the task needs) at which the run succeeded, "
        "`> S` when none did; the row is that run. Target (issue 12): every task succeeds over "
        "both transports."
        + kept_note(kept),
        "",
        "Succeeded: " + ", ".join(f"{t} {ok[t]} of {total[t]}" for t in TRANSPORTS if total[t])
        + ".",
        "",
        *REPORT.table(rows, date, kept),
        "",
        END,
    ]
    return lines


def main(args) -> int:
    """``recede bench live`` (see ``recede bench live --help``)."""
    from recede.server.engine.registry import task_definitions
    from recede.server.tools.bench import machine, task_names

    given = task_names(args.tasks, "recede bench live")
    if given is None:
        return EXIT_USAGE
    # A path: the plant loads its tasks here, the server there.
    names = given[0] or sorted(task_definitions())
    server_args = [arg for path in given[1] for arg in ("--tasks", path)]
    subset = bool(args.tasks)
    transports = TRANSPORTS if args.transport == "both" else (args.transport,)

    slowdowns = sorted(set(args.slowdown))
    if any(not (math.isfinite(x) and x > 0) for x in slowdowns):
        print(f"recede bench live: --slowdown {' '.join(f'{x:g}' for x in args.slowdown)}: "
              "expected numbers > 0 (1 is real time)", file=sys.stderr)
        return EXIT_USAGE
    pace = ("in real time" if slowdowns == [1.0] else
            "at 1/S of real time for the first S of " + ", ".join(f"{x:g}" for x in slowdowns)
            + " that succeeds")
    print(f"recede bench live: {len(names)} task(s) over {' and '.join(transports)}, {pace}, "
          "a server subprocess per task", file=sys.stderr)
    rows = bench_live(names, transports, args.duration, args.seed, server_args,
                      slowdowns=slowdowns)
    host, date = machine(), time.strftime("%Y-%m-%d")
    for r in rows:
        r["date"] = date
    # A partial run keeps the other runs' results, each with its own date.
    partial = subset or len(transports) < len(TRANSPORTS)
    earlier, kept = REPORT.kept(rows, args.output, args.json, partial)
    section = markdown(rows, host, date, args.seed, kept=kept)
    merged = sorted(earlier + rows, key=lambda r: (r["task"], r["transport"]))
    publish(section, len(kept), args.output, args.json,
            {"machine": host, "date": date, "seed": args.seed, "runs": merged}, BEGIN, END)
    failed = [f"{r['task']} ({r['transport']})" for r in rows if r["success"] is False]
    if failed:
        print(f"recede bench live: failed: {', '.join(failed)}", file=sys.stderr)
    return EXIT_FAILED if failed else 0
