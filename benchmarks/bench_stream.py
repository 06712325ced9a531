"""Streaming benchmark: Zenoh state-in/action-out against gRPC, and what subscribers cost.

Run by ``bench_core.py`` (its section of BENCHMARKS.md), or alone::

    python benchmarks/bench_stream.py [--quick]     # writes benchmarks/results/stream.json

1. Round trip, on the same machine and server (a ``recede serve`` subprocess, cartpole): a state
   pushed on ``in/state`` until the ``action`` sample for it arrives, against gRPC ``SetState``
   then ``GetAction``. Idle and while the agent plans in the background; blocks of the two
   transports alternate so machine noise hits both. Target: Zenoh no slower than gRPC.
2. Planning rate while the agent plans in the background, with no subscriber against one
   subscriber (in this process, decoding every sample) on every stream; windows alternate.
   Target: at most 5 % slower with the subscribers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from recede.client import RemoteAgent, start_server
from recede.client.stream import Streams
from recede.protocol.messages import state_fields_message
from recede.protocol.streams import OUTPUT_STREAMS
from recede.protocol.zenoh_config import free_loopback_port

ROOT = Path(__file__).resolve().parents[1]


def _grpc_round_trips(agent: RemoteAgent, n: int, t0: float) -> np.ndarray:
    qvel = np.zeros(2)
    out = np.empty(n)
    for i in range(n):
        qpos = np.array([0.001 * i, 3.0])
        start = time.perf_counter()
        agent.set_state(time=t0 + i * 1e-3, qpos=qpos, qvel=qvel)
        agent.get_action()
        out[i] = time.perf_counter() - start
    return out


def _zenoh_round_trips(streams: Streams, agent_id: str, actions, n: int, t0: float) -> np.ndarray:
    qvel = [0.0, 0.0]
    out = np.empty(n)
    for i in range(n):
        t = t0 + i * 1e-3
        payload = state_fields_message(t, qpos=[0.001 * i, 3.0], qvel=qvel).SerializeToString()
        start = time.perf_counter()
        streams.publish_state(agent_id, payload)
        while actions.get(timeout=10.0).time != t:
            pass
        out[i] = time.perf_counter() - start
    return out


def _rate(agent: RemoteAgent, seconds: float) -> float:
    """Planner iterations per second over a window (from the iteration counter)."""
    first = agent.planner_stats().iterations
    start = time.perf_counter()
    time.sleep(seconds)
    last = agent.planner_stats().iterations
    return (last - first) / (time.perf_counter() - start)


def bench_stream(quick: bool = False) -> dict:
    """Runs both measurements against a fresh server subprocess."""
    n, blocks = (200, 2) if quick else (1000, 5)
    window, windows = (1.0, 2) if quick else (3.0, 4)
    port = free_loopback_port()
    process, address = start_server("--zenoh-port", str(port), "--server-id", "bench")
    results: dict = {"address": address, "zenoh": f"tcp/127.0.0.1:{port}"}
    try:
        with RemoteAgent("cartpole", server_address=address) as agent, \
                Streams(f"tcp/127.0.0.1:{port}", server="bench") as streams:
            agent.planner_step()
            actions = streams.subscribe(agent.agent_id, "action", latest=False, depth=4096)
            streams.wait_for_input(agent.agent_id)
            _zenoh_round_trips(streams, agent.agent_id, actions, 50, 0.0)  # warm up both
            _grpc_round_trips(agent, 50, 0.0)
            trips: dict[str, dict[str, list]] = {}
            for case in ("idle", "planning"):
                if case == "planning":
                    agent.start_planning()
                    time.sleep(0.3)
                z, g = [], []
                for b in range(blocks):
                    base = 10.0 * (b + 1) + (100.0 if case == "planning" else 0.0)
                    z.append(_zenoh_round_trips(streams, agent.agent_id, actions, n, base))
                    g.append(_grpc_round_trips(agent, n, base + 5.0))
                trips[case] = {"zenoh": np.concatenate(z), "grpc": np.concatenate(g)}
            actions.close()

            # Planning rate with and without a subscriber on every stream (still planning).
            agent.set_state(time=0.0, qpos=[0.0, 3.0], qvel=[0.0, 0.0])
            without, with_subscribers, received = [], [], 0
            for _ in range(windows):
                without.append(_rate(agent, window))
                subs = [streams.subscribe(agent.agent_id, s, latest=False, depth=1)
                        for s in OUTPUT_STREAMS]
                time.sleep(0.2)  # let the server see them (matching status)
                with_subscribers.append(_rate(agent, window))
                received += sum(s.received for s in subs)
                for s in subs:
                    s.close()
                time.sleep(0.2)
            agent.stop_planning()
    finally:
        process.terminate()
        process.wait(timeout=10)
    ms = 1e3
    for case, by in trips.items():
        for transport, values in by.items():
            results[f"{transport}_{case}_p50_ms"] = ms * float(np.percentile(values, 50))
            results[f"{transport}_{case}_p99_ms"] = ms * float(np.percentile(values, 99))
    rate_without, rate_with = float(np.median(without)), float(np.median(with_subscribers))
    results.update({
        "round_trips": n * blocks,
        "rate_without_subscribers": rate_without,
        "rate_with_subscribers": rate_with,
        "rate_windows": {"without": without, "with": with_subscribers, "seconds": window},
        "slowdown": 1.0 - rate_with / rate_without,
        "samples_received": received,
    })
    return results


def markdown(r: dict) -> list[str]:
    """The report's section."""
    lines = [
        "## Streaming over Zenoh (`recede serve` subprocess, cartpole)",
        "",
        "Targets: the Zenoh round trip (state on `in/state` until its `action` sample arrives) "
        "no slower than gRPC SetState + GetAction; planning at most 5 % slower with a "
        "subscriber on every stream.",
        "",
        "| round trip (ms) | Zenoh p50 / p99 | gRPC p50 / p99 |",
        "|---|---|---|",
    ]
    for case in ("idle", "planning"):
        lines.append(
            f"| {case} | {r[f'zenoh_{case}_p50_ms']:.3f} / {r[f'zenoh_{case}_p99_ms']:.3f} | "
            f"{r[f'grpc_{case}_p50_ms']:.3f} / {r[f'grpc_{case}_p99_ms']:.3f} |")
    lines += [
        "",
        "| background planning | iterations/s |",
        "|---|---|",
        f"| no subscriber | {r['rate_without_subscribers']:.0f} |",
        f"| a subscriber on every stream (decoding all) | {r['rate_with_subscribers']:.0f} "
        f"(slowdown {100 * r['slowdown']:.1f} %) |",
        "",
        f"{r['round_trips']} round trips per transport and case, in alternating blocks; rates "
        f"are medians of {len(r['rate_windows']['without'])} alternating windows of "
        f"{r['rate_windows']['seconds']:g} s ({r['samples_received']} samples received).",
        "",
    ]
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "stream.json"),
                        help="machine-readable results")
    args = parser.parse_args()
    results = bench_stream(quick=args.quick)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    print("\n".join(markdown(results)))
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
