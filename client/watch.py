"""``recede watch``: a terminal view of what agents stream over Zenoh.

One row per agent and stream: messages per second over the last refresh, and the latest value
in brief (state time, plan horizon and return, cost total, planner iterations). Agents appear
and vanish with their liveliness tokens. On a terminal the view redraws in place; otherwise
(piped, logged) it prints one block per refresh.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time as _time
from collections import defaultdict
from pathlib import Path

from recede.client.stream import Received, Streams
from recede.protocol.secrets import read_secret
from recede.protocol.streams import OUTPUT_STREAMS, ROOT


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


def watch(args: argparse.Namespace) -> int:
    """Runs ``recede watch`` (see ``recede watch --help``)."""
    streams = tuple(args.key) or OUTPUT_STREAMS
    unknown = [s for s in streams if s not in OUTPUT_STREAMS]
    if unknown:
        print(f"recede watch: unknown stream(s) {', '.join(unknown)}; streams: "
              f"{', '.join(OUTPUT_STREAMS)}", file=sys.stderr)
        return 2
    if not args.interval > 0:
        print("recede watch: --interval must be > 0", file=sys.stderr)
        return 2
    try:
        password = zenoh_password(getattr(args, "zenoh_password_file", None))
    except ValueError as e:
        print(f"recede watch: {e}", file=sys.stderr)
        return 2
    user = getattr(args, "zenoh_user", None)
    if (user is None) != (password is None):
        print("recede watch: --zenoh-user needs a password (--zenoh-password-file or "
              f"${PASSWORD_ENV}), and a password needs --zenoh-user", file=sys.stderr)
        return 2
    tls_ca = getattr(args, "tls_ca", None)
    if tls_ca is not None and not Path(tls_ca).is_file():
        print(f"recede watch: --tls-ca: no such file: {tls_ca}", file=sys.stderr)
        return 2
    board = Board()
    tty = sys.stdout.isatty()
    with Streams(args.connect, config_file=args.zenoh_config, server=args.server,
                 tls_ca=tls_ca, user=user, password=password) as session:
        for stream in streams:
            session.subscribe(args.agent, stream, callback=board.on_sample)
        # "recede/<server>/**" matches the server's own token and its agents' tokens.
        liveliness = session.session.liveliness().declare_subscriber(
            f"{ROOT}/{args.server}/**", board.on_liveliness, history=True)
        start = last = _time.perf_counter()
        previous: dict = {}
        lines_drawn = 0
        try:
            while True:
                wait = args.interval
                if args.duration is not None:
                    wait = min(wait, max(0.0, start + args.duration - _time.perf_counter()))
                _time.sleep(wait)
                now = _time.perf_counter()
                view, previous = board.render(streams, now - last, previous)
                last = now
                if tty and lines_drawn:
                    sys.stdout.write(f"\x1b[{lines_drawn}F\x1b[J")
                sys.stdout.write(view + "\n" + ("" if tty else "\n"))
                sys.stdout.flush()
                lines_drawn = view.count("\n") + 1
                if args.duration is not None and now - start >= args.duration:
                    break
        except KeyboardInterrupt:
            pass
        finally:
            liveliness.undeclare()
    return 0
