"""``recede watch``: a terminal view of what agents stream over Zenoh.

One row per agent and stream: messages per second over the last refresh, and the latest value
in brief (state time, plan horizon and return, cost total, planner iterations). Agents appear
and vanish with their liveliness tokens. On a terminal the view redraws in place; otherwise
(piped, logged) it prints one block per refresh.
"""

from __future__ import annotations

import threading
import time as _time
from collections import defaultdict

from recede.client.stream import Received
from recede.protocol.secrets import read_secret
from recede.protocol.streams import ROOT


def summary(stream: str, message) -> str:
    """A short description of a decoded message."""
    if stream in ("state", "in/state"):
        return f"t={message.time:.3f} s"
    if stream == "action":
        values = ", ".join(f"{v:+.3f}" for v in message.action[:4])
        more = ", ..." if len(message.action) > 4 else ""
        return f"t={message.time:.3f} s  u=[{values}{more}]  seq {message.sequence}"
    if stream == "plan":
        return (f"iter {message.iteration}  {len(message.times)} knots over "
                f"{message.horizon:.3f} s  return {message.total_return:.4g}")
    if stream == "traces":
        return (f"iter {message.iteration}  {len(message.names)} trace(s), "
                f"{message.candidates.shape[0]} candidate path(s)")
    if stream == "costs":
        return (f"iter {message.iteration}  total {message.total:.4g}  "
                f"return {message.total_return:.4g}")
    if stream == "stats":
        return (f"iter {message.iterations}  best {message.best_return:.4g}  "
                f"{message.iteration_seconds * 1e3:.2f} ms/iter  "
                f"{message.iterations_per_second:.0f} it/s")
    if stream == "policy":
        age = f"  {message.age() * 1e3:.1f} ms old" if message.published else ""
        return f"iter {message.iteration}  {message.kind.lower()}, {message.nu} action(s){age}"
    if stream == "status":
        return f"{message.level}: {message.message}"
    return ""


class Board:
    """Counts and latest summaries per (agent key, stream); thread-safe."""

    def __init__(self):
        self._lock = threading.Lock()
        self.counts: dict[tuple[str, str], int] = defaultdict(int)
        self.latest: dict[tuple[str, str], str] = {}
        self.alive: dict[str, bool] = {}
        self.events: list[str] = []

    def on_sample(self, item: Received) -> None:
        """Counts a received message and keeps its summary as the stream's latest."""
        key = (f"{item.server}/{item.agent}", item.stream)
        text = summary(item.stream, item.message)
        with self._lock:
            self.counts[key] += 1
            self.latest[key] = text

    def on_liveliness(self, sample) -> None:
        """Records an agent's liveliness token appearing (up) or vanishing (gone)."""
        import zenoh

        name = str(sample.key_expr).removeprefix(f"{ROOT}/")
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self.alive[name] = up
            self.events.append(f"{_time.strftime('%H:%M:%S')} {name} {'up' if up else 'gone'}")
            del self.events[:-5]

    def render(self, streams: tuple[str, ...], dt: float, previous: dict) -> tuple[str, dict]:
        """The view and the counts it was drawn from (for the next rates)."""
        with self._lock:
            counts = dict(self.counts)
            latest = dict(self.latest)
            alive = dict(self.alive)
            events = list(self.events)
        lines = []
        agents = sorted({a for a, _ in counts} | {a for a in alive if a.count("/") == 1})
        servers = sorted(a for a, up in alive.items() if "/" not in a and up)
        lines.append(f"recede watch  servers: {', '.join(servers) or '(none seen)'}")
        if not agents:
            lines.append("  no agents yet")
        for agent in agents:
            state = {True: "alive", False: "gone"}.get(alive.get(agent), "?")
            lines.append(f"{agent}  [{state}]")
            for stream in streams:
                n = counts.get((agent, stream), 0)
                rate = (n - previous.get((agent, stream), 0)) / dt if dt > 0 else 0.0
                if n or stream != "status":
                    lines.append(f"  {stream:<7} {rate:8.1f} Hz  "
                                 f"{latest.get((agent, stream), '-')}")
        for event in events:
            lines.append(f"  {event}")
        return "\n".join(lines), counts


#: Where ``recede watch`` reads its Zenoh password from without ``--zenoh-password-file``.
PASSWORD_ENV = "RECEDE_ZENOH_PASSWORD"


def zenoh_password(path: str | None) -> str | None:
    """The Zenoh password: the file's text (stripped), else ``$RECEDE_ZENOH_PASSWORD``.

    Raises:
        ValueError: the file cannot be read or is empty.
    """
    return read_secret(path, "--zenoh-password-file", PASSWORD_ENV)
