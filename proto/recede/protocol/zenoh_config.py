"""Zenoh sessions and key expressions: one place for the safe defaults and the key scheme.

The default session is a peer that listens (or connects) only on explicit loopback endpoints,
with multicast scouting and gossip off, so nothing leaves the machine. Real deployments pass a
standard Zenoh JSON5 file instead (client mode to a router, other endpoints). Every config is
read back before the session opens, and the effective mode and endpoints are reported.

The key scheme is in :mod:`recede.protocol.streams`.
"""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass
from pathlib import Path

#: Zenoh's registered port; the server's default loopback endpoint.
DEFAULT_PORT = 7447


def reachable_endpoint(listen: str, grpc_address: str) -> str:
    """A server's Zenoh listener as a client reaches it.

    A wildcard host (``0.0.0.0``, ``[::]``) becomes the host the client dialled for gRPC.

    Args:
        listen: the server's Zenoh listen endpoint, e.g. ``tcp/0.0.0.0:7447``.
        grpc_address: ``host:port`` of the server's gRPC, as the client dialled it.
    """
    host = grpc_address.rsplit(":", 1)[0]
    for anywhere in ("0.0.0.0", "[::]"):
        listen = listen.replace(f"/{anywhere}:", f"/{host}:")
    return listen


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (Zenoh cannot report the port it picked for 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class SessionSettings:
    """What a session was opened with, as read back from its config.

    Attributes:
        mode: ``"peer"``, ``"client"`` or ``"router"``.
        listen: endpoints it listens on.
        connect: endpoints it connects to.
        multicast: whether multicast scouting is on.
    """

    mode: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    multicast: bool


def loopback_config(
    listen: list[str] | tuple[str, ...] = (),
    connect: list[str] | tuple[str, ...] = (),
    mode: str = "peer",
):
    """A Zenoh config that stays on explicit endpoints: no multicast scouting, no gossip.

    Args:
        listen: endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]``.
        connect: endpoints to connect to.
        mode: ``"peer"``, ``"client"`` or ``"router"``.

    Returns:
        A ``zenoh.Config``, checked by reading it back.
    """
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if config.get_json("scouting/multicast/enabled") != "false":
        raise RuntimeError("zenoh: could not turn multicast scouting off")
    return config


def load_config(path: str | Path):
    """A ``zenoh.Config`` from a JSON5 file.

    Raises:
        RuntimeError: the file is missing or not a valid Zenoh config (with Zenoh's reason).
    """
    import zenoh

    path = Path(path)
    if not path.is_file():
        raise RuntimeError(f"--zenoh-config: no such file: {path}")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as e:  # zenoh.ZError: says which field is wrong
        raise RuntimeError(f"--zenoh-config {path}: not a valid Zenoh config: {e}") from None


def _endpoints(config, key: str) -> tuple[str, ...]:
    value = json.loads(config.get_json(key))
    if isinstance(value, dict):  # per-mode form: {"router": [...], "peer": [...], ...}
        value = sum((list(v) for v in value.values()), [])
    return tuple(value or ())


def read_back(config) -> SessionSettings:
    """What a config says about mode, endpoints and scouting."""
    mode = json.loads(config.get_json("mode") or '"peer"')
    multicast = config.get_json("scouting/multicast/enabled")
    return SessionSettings(
        mode=str(mode),
        listen=_endpoints(config, "listen/endpoints"),
        connect=_endpoints(config, "connect/endpoints"),
        multicast=json.loads(multicast) is not False if multicast not in (None, "null") else True,
    )


def open_session(config):
    """Opens a Zenoh session.

    Raises:
        RuntimeError: Zenoh refused (endpoint in use, unreachable router, bad config), with its
            reason.
    """
    import zenoh

    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise RuntimeError(f"zenoh: cannot open a session: {e}") from None


def client_config(connect: str | None = None, config_file: str | Path | None = None):
    """The config a recede client uses: a file, or a loopback peer connecting to ``connect``.

    Args:
        connect: endpoint of the server's (or a router's) Zenoh, default
            ``tcp/127.0.0.1:7447``.
        config_file: a Zenoh JSON5 file (takes precedence).
    """
    if config_file is not None:
        return load_config(config_file)
    return loopback_config(connect=[connect or f"tcp/127.0.0.1:{DEFAULT_PORT}"])
