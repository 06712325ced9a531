"""Agent-server benchmark: loopback latency, PlannerStep overhead and memory (run by bench_core).

1. ``SetState`` + ``GetAction`` round trips on loopback against a ``recede serve`` subprocess,
   idle and while the agent plans in the background; p50 and p99. Targets: p50 <= 0.3 ms and
   p99 <= 2 ms idle, p99 <= 5 ms while planning. Beside them, state to action in one call
   (``SetState`` with ``return_action``) and the transport's floor (one empty RPC), idle in
   alternating blocks so that machine noise hits the three alike, and while planning; then
   ``GetPolicy`` and the plant's own evaluation of the policy (``Policy.action``, no network)
   for the sampling (spline) and iLQG (feedback) policies. Targets (issue 12): one call p50
   <= 1 ms and p99 <= 3 ms idle; a policy evaluation <= 50 us.
2. ``PlannerStep`` over gRPC against the same iteration in process (same task and settings).
   Target: at most 1 ms of overhead.
3. The server's resident memory idle, with 1 and with 20 cartpole agents. Targets: at most
   200 MB idle and 5 MB per small agent.
4. N = 1, 2, 4, 8 cartpole agents planning in the background on one server, with the default
   CPU reserve and with none: their total iterations/s, and GetAction p50/p99 from a client
   (issue 12). Target: GetAction p99 <= 3 ms with 8 agents planning.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from recede.client import RemoteAgent, start_server
from recede.server.engine.agent import Agent
from recede.v1 import agent_pb2 as pb


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _round_trips(agent: RemoteAgent, n: int) -> np.ndarray:
    qpos, qvel = np.array([0.0, 3.0]), np.zeros(2)
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        agent.set_state(qpos=qpos, qvel=qvel)
        agent.get_action()
        out[i] = time.perf_counter() - t0
    return out


def _one_call(agent: RemoteAgent, n: int) -> np.ndarray:
    qpos, qvel = np.array([0.0, 3.0]), np.zeros(2)
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        agent.set_state(qpos=qpos, qvel=qvel, return_action=True)
        out[i] = time.perf_counter() - t0
    return out


def _empty(agent: RemoteAgent, n: int) -> np.ndarray:
    # The floor: one RPC that does nothing (no agent, no numpy).
    request = pb.ListAgentsRequest()
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        agent._stub.ListAgents(request, timeout=30)
        out[i] = time.perf_counter() - t0
    return out


def _alternating(agent: RemoteAgent, n: int, blocks: int = 4) -> dict[str, np.ndarray]:
    """The idle cases in alternating blocks: two calls, one call, the empty RPC."""
    cases = {"two": _round_trips, "one": _one_call, "empty": _empty}
    out: dict[str, list] = {name: [] for name in cases}
    for _ in range(blocks):
        for name, run in cases.items():
            out[name].append(run(agent, max(1, n // blocks)))
    return {name: np.concatenate(parts) for name, parts in out.items()}


def _policy_times(agent: RemoteAgent, n: int) -> tuple[np.ndarray, np.ndarray]:
    """GetPolicy round trips, and the plant's evaluations of the policy at its state."""
    fetch = np.empty(max(1, n // 10))
    for i in range(len(fetch)):
        t0 = time.perf_counter()
        policy = agent.get_policy()
        fetch[i] = time.perf_counter() - t0
    state = agent.get_state()
    evaluate = np.empty(n)
    for i in range(n):
        t = state.time + 1e-4 * i
        t0 = time.perf_counter()
        policy.action(t, state)
        evaluate[i] = time.perf_counter() - t0
    return fetch, evaluate


AGENT_COUNTS = (1, 2, 4, 8)


def _many_agents(n: int, reserve_cpus: int, calls: int) -> dict:
    """``n`` cartpole agents plan in the background; GetAction times on the first one."""
    process, address = start_server("--max-agents", "32", "--no-zenoh",
                                    "--reserve-cpus", str(reserve_cpus))
    try:
        agents = [RemoteAgent("cartpole", server_address=address) for _ in range(n)]
        for a in agents:
            a.start_planning()
        time.sleep(1.0)  # every agent past its first iterations
        times = np.empty(calls)
        for i in range(calls):
            t0 = time.perf_counter()
            agents[0].get_action()
            times[i] = time.perf_counter() - t0
        rate = sum(a.planner_stats().iterations_per_second for a in agents)
        for a in agents:
            a.close()
    finally:
        process.terminate()
        process.wait(timeout=10)
    return {"agents": n, "reserve_cpus": reserve_cpus, "iterations_per_second": rate,
            "get_action_p50_ms": 1e3 * float(np.percentile(times, 50)),
            "get_action_p99_ms": 1e3 * float(np.percentile(times, 99))}


def bench_many_agents(quick: bool = False) -> list[dict]:
    """The N-agents table, with the default reserve (1 CPU) and with none."""
    calls = 300 if quick else 1000
    return [_many_agents(n, reserve, calls) for reserve in (1, 0) for n in AGENT_COUNTS]


def bench_server(quick: bool = False) -> dict:
    """Runs the three measurements against a fresh server subprocess."""
    n = 300 if quick else 2000
    process, address = start_server("--max-agents", "32")
    try:
        time.sleep(0.5)  # let the interpreter settle before reading its memory
        idle_mb = _rss_mb(process.pid)
        results: dict = {"address": address, "idle_rss_mb": idle_mb}
        with RemoteAgent("cartpole", server_address=address) as agent:
            agent.planner_step()
            one_mb = _rss_mb(process.pid)
            _round_trips(agent, 50)  # warm up
            _one_call(agent, 50)
            idle_cases = _alternating(agent, n)
            idle, one_idle, empty = idle_cases["two"], idle_cases["one"], idle_cases["empty"]
            agent.start_planning()
            time.sleep(0.2)
            busy = _round_trips(agent, n)
            one_busy = _one_call(agent, n)
            rate = agent.planner_stats().iterations_per_second
            agent.stop_planning()
            policy = {}
            policy["spline"] = _policy_times(agent, n)
            agent.set_planner("ilqg")
            agent.planner_step()
            policy["feedback"] = _policy_times(agent, n)
            agent.set_planner("sampling")
            agent.planner_step()
            remote = []
            for _ in range(n // 10):
                t0 = time.perf_counter()
                agent.planner_step()
                remote.append(time.perf_counter() - t0)
            others = [RemoteAgent("cartpole", server_address=address) for _ in range(19)]
            for other in others:
                other.planner_step()
            twenty_mb = _rss_mb(process.pid)
            for other in others:
                other.close()
        with Agent("cartpole") as local:
            local.planner_step()
            local_times = []
            for _ in range(n // 10):
                t0 = time.perf_counter()
                local.planner_step()
                local_times.append(time.perf_counter() - t0)
    finally:
        process.terminate()
        process.wait(timeout=10)
    ms = 1e3
    for kind, (fetch, evaluate) in policy.items():
        results[f"get_policy_{kind}_p50_ms"] = ms * float(np.percentile(fetch, 50))
        results[f"get_policy_{kind}_p99_ms"] = ms * float(np.percentile(fetch, 99))
        results[f"policy_action_{kind}_p50_us"] = 1e6 * float(np.percentile(evaluate, 50))
        results[f"policy_action_{kind}_p99_us"] = 1e6 * float(np.percentile(evaluate, 99))
    results.update({
        "empty_rpc_p50_ms": ms * float(np.percentile(empty, 50)),
        "empty_rpc_p99_ms": ms * float(np.percentile(empty, 99)),
        "one_call_idle_p50_ms": ms * float(np.percentile(one_idle, 50)),
        "one_call_idle_p99_ms": ms * float(np.percentile(one_idle, 99)),
        "one_call_planning_p50_ms": ms * float(np.percentile(one_busy, 50)),
        "one_call_planning_p99_ms": ms * float(np.percentile(one_busy, 99)),
        "round_trip_idle_p50_ms": ms * float(np.percentile(idle, 50)),
        "round_trip_idle_p99_ms": ms * float(np.percentile(idle, 99)),
        "round_trip_planning_p50_ms": ms * float(np.percentile(busy, 50)),
        "round_trip_planning_p99_ms": ms * float(np.percentile(busy, 99)),
        "background_iterations_per_second": rate,
        "planner_step_remote_ms": ms * float(np.median(remote)),
        "planner_step_local_ms": ms * float(np.median(local_times)),
        "planner_step_overhead_ms": ms * float(np.median(remote) - np.median(local_times)),
        "rss_one_agent_mb": one_mb,
        "rss_twenty_agents_mb": twenty_mb,
        "rss_per_agent_mb": (twenty_mb - one_mb) / 19.0,
        "round_trips": n,
    })
    results["many_agents"] = bench_many_agents(quick)
    return results


def markdown(r: dict) -> list[str]:
    """The report's section."""
    return [
        "## Agent server on loopback (`recede serve` subprocess, cartpole)",
        "",
        "Targets: round trip p50 <= 0.3 ms and p99 <= 2 ms idle, p99 <= 5 ms while planning; "
        "PlannerStep overhead <= 1 ms; <= 200 MB idle and <= 5 MB per small agent.",
        "",
        "| measure | value |",
        "|---|---|",
        f"| one empty RPC (ListAgents, the transport's floor): p50 / p99 (ms) | "
        f"{r['empty_rpc_p50_ms']:.3f} / {r['empty_rpc_p99_ms']:.3f} |",
        f"| SetState + GetAction, idle: p50 / p99 (ms) | {r['round_trip_idle_p50_ms']:.3f} / "
        f"{r['round_trip_idle_p99_ms']:.3f} |",
        f"| SetState + GetAction, background planning: p50 / p99 (ms) | "
        f"{r['round_trip_planning_p50_ms']:.3f} / {r['round_trip_planning_p99_ms']:.3f} |",
        f"| state to action in one call (SetState, return_action), idle: p50 / p99 (ms) | "
        f"{r['one_call_idle_p50_ms']:.3f} / {r['one_call_idle_p99_ms']:.3f} |",
        f"| state to action in one call, background planning: p50 / p99 (ms) | "
        f"{r['one_call_planning_p50_ms']:.3f} / {r['one_call_planning_p99_ms']:.3f} |",
        f"| GetPolicy, spline (sampling) / feedback (iLQG): p50 / p99 (ms) | "
        f"{r['get_policy_spline_p50_ms']:.3f} / {r['get_policy_spline_p99_ms']:.3f}, "
        f"{r['get_policy_feedback_p50_ms']:.3f} / {r['get_policy_feedback_p99_ms']:.3f} |",
        f"| Policy.action at the plant (no network), spline / feedback: p50 / p99 (us) | "
        f"{r['policy_action_spline_p50_us']:.1f} / {r['policy_action_spline_p99_us']:.1f}, "
        f"{r['policy_action_feedback_p50_us']:.1f} / {r['policy_action_feedback_p99_us']:.1f} |",
        f"| background planning rate (iterations/s) | {r['background_iterations_per_second']:.0f}"
        " |",
        f"| PlannerStep over gRPC / in process (ms) | {r['planner_step_remote_ms']:.3f} / "
        f"{r['planner_step_local_ms']:.3f} (overhead {r['planner_step_overhead_ms']:.3f}) |",
        f"| resident memory: idle / 1 agent / 20 agents (MB) | {r['idle_rss_mb']:.0f} / "
        f"{r['rss_one_agent_mb']:.0f} / {r['rss_twenty_agents_mb']:.0f} "
        f"({r['rss_per_agent_mb']:.1f} per agent) |",
        "",
        f"{r['round_trips']} round trips per case (the idle empty RPC, two-call and one-call "
        "cases in 4 alternating blocks); each agent runs one iteration before memory is read.",
        "",
        *_many_agents_markdown(r["many_agents"]),
    ]


def _many_agents_markdown(rows: list[dict]) -> list[str]:
    out = [
        "### Many agents planning at once (cartpole, one server)",
        "",
        "Every agent plans in the background; a client times GetAction on the first (1 s after "
        "the start, a fresh server per row). The agents' iterations share the server's planning "
        "threads, one per CPU not reserved. Target: GetAction p99 <= 3 ms with 8 agents.",
        "",
        "| CPUs reserved | agents | total iterations/s | GetAction p50 / p99 (ms) |",
        "|---|---|---|---|",
    ]
    for row in rows:
        out.append(f"| {row['reserve_cpus']} | {row['agents']} | "
                   f"{row['iterations_per_second']:.0f} | {row['get_action_p50_ms']:.2f} / "
                   f"{row['get_action_p99_ms']:.2f} |")
    return [*out, ""]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    results = bench_server(quick=args.quick)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    print("\n".join(markdown(results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
