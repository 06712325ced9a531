"""The agent server's lifecycle: build, bind, announce, serve, shut down gracefully.

``create_server`` is separate from ``serve`` so tests (and embedders) can run a server on an
ephemeral loopback port and stop it themselves. With a Zenoh config, every agent is also streamed
(:mod:`recede.server.streaming.server`) from the moment it is created until it is closed.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import signal
import socket
import sys
import threading
from concurrent import futures
from dataclasses import dataclass
from typing import TYPE_CHECKING

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from recede.client.channel import without_fork_handlers
from recede.protocol.version import package_version
from recede.server.engine.background import BACKGROUND_RESERVED_CPUS
from recede.server.engine.mujoco_log import route_mujoco_warnings
from recede.server.rpc.auth import TokenInterceptor, check_exposure
from recede.server.rpc.service import AgentService, SerializedResponses
from recede.v1 import agent_pb2, agent_pb2_grpc

if TYPE_CHECKING:
    from recede.server.streaming.server import StreamServer

SERVICE_NAME = agent_pb2.DESCRIPTOR.services_by_name["Agent"].full_name
# Models arrive inside CreateAgent: allow them up to this size (as MJPC's 40 MiB).
MAX_MESSAGE_BYTES = 40 * 1024 * 1024


class AddressInUseError(RuntimeError):
    """Another process listens on an address this server was told to listen on.

    Attributes:
        transport: ``"gRPC"`` or ``"Zenoh"``.
        address: ``host:port`` (gRPC) or the Zenoh endpoint ("" when Zenoh did not say).
    """

    def __init__(self, transport: str, address: str):
        self.transport, self.address = transport, address
        super().__init__(f"{transport} cannot listen on {address or 'its endpoint'}: "
                         f"{os.strerror(errno.EADDRINUSE)}")  # "Address already in use"


def check_address(host: str, port: int) -> None:
    """Fails early, saying why, if gRPC could not listen on ``host:port``.

    gRPC itself only says "Failed to bind"; a plain socket says why. It binds with
    ``SO_REUSEADDR``, as gRPC does (a port in TIME_WAIT is free), and without ``SO_REUSEPORT``,
    so a port that another process listens on is taken (gRPC would otherwise share it with
    that process and split its clients; :func:`create_server` turns it off).

    Raises:
        AddressInUseError: something listens there already.
        RuntimeError: the port is outside 0..65535, the host does not resolve, or none of its
            addresses is this machine's.
    """
    if not 0 <= port <= 65535:
        raise RuntimeError(f"port {port} is outside 0..65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise RuntimeError(f"cannot bind {host}:{port}: {e.strerror}") from None
    errors = []
    for family, kind, proto, _, address in infos:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(address)
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise AddressInUseError("gRPC", f"{host}:{port}") from None
                errors.append(e)
    if errors and len(errors) == len(infos):  # gRPC listens if any of them binds
        raise RuntimeError(f"cannot bind {host}:{port}: {errors[0].strerror}")


@dataclass
class Server:
    """A running agent server.

    Attributes:
        grpc_server: the gRPC server.
        port: the bound port.
        service: the agent service (its agents).
        health: the health service (overall, the Agent service, and one entry per agent).
        streams: the Zenoh side (None when streaming is off).
    """

    grpc_server: grpc.Server
    port: int
    service: AgentService
    health: health.HealthServicer
    streams: StreamServer | None = None

    def stop(self, grace: float | None = 1.0) -> None:
        """Marks everything NOT_SERVING, stops accepting calls, closes the agents and Zenoh."""
        self.health.enter_graceful_shutdown()
        self.grpc_server.stop(grace).wait()
        self.service.close()
        if self.streams is not None:
            self.streams.close()


def create_server(host: str = "127.0.0.1", port: int = 0, workers: int = 8,
                  max_agents: int = 16, nthread: int | None = None, zenoh_config=None,
                  server_id: str | None = None,
                  reserve_cpus: int = BACKGROUND_RESERVED_CPUS,
                  tls: grpc.ServerCredentials | None = None, token: str | None = None,
                  insecure: bool = False, max_model_bytes: int | None = None) -> Server:
    """Builds and starts a server bound to ``host:port`` (port 0 picks a free one).

    Args:
        host: the address to bind (a name or an IP address).
        port: the port (0: a free one).
        workers: RPC worker threads.
        max_agents: agents the server may hold at once.
        nthread: rollout threads per agent (None chooses by timing).
        reserve_cpus: CPUs background planning leaves to requests; every agent's iterations
            share the others (see :class:`~recede.server.engine.background.PlanningScheduler`).
        zenoh_config: a ``zenoh.Config`` to stream agents with
            (:mod:`recede.protocol.zenoh_config`); None: no streaming.
        server_id: the ``<server>`` chunk of stream keys (default: the host name).
        tls: TLS credentials (:func:`~recede.server.rpc.auth.server_credentials`); None:
            plaintext.
        token: a bearer token every RPC but the health service must carry; None: no token.
        insecure: allow a host beyond loopback without both ``tls`` and ``token``.
        max_model_bytes: memory one client model may make the server hold (None: the
            default of :class:`~recede.server.rpc.service.AgentService`).

    Raises:
        InsecureExposureError: ``host`` is beyond loopback, without TLS and a token, and not
            ``insecure`` (:func:`~recede.server.rpc.auth.check_exposure`).
        AddressInUseError: another process listens on the gRPC address or a Zenoh endpoint.
        RuntimeError: the address cannot be bound, or the Zenoh session cannot open.
    """
    without_fork_handlers()  # a process that serves may still fork (ffmpeg, tests)
    check_exposure(host, tls=tls is not None, token=token is not None, insecure=insecure)
    check_address(host, port)  # before Zenoh opens: a taken gRPC port fails first, and clearly
    streams = None
    if zenoh_config is not None:
        from recede.protocol.streams import default_server_id
        from recede.server.streaming.server import StreamServer

        try:
            streams = StreamServer(zenoh_config, server_id or default_server_id())
        except ValueError as e:
            raise RuntimeError(str(e)) from None
        except RuntimeError as e:  # Zenoh's own words, with its Rust source locations
            if "Address already in use" in str(e):
                endpoint = re.search(r"bound to (\S+?):? \[", str(e))
                raise AddressInUseError("Zenoh", endpoint.group(1) if endpoint else "") from None
            raise RuntimeError(re.sub(r" at \S+\.rs:\d+\.?", "", str(e))) from None
    try:
        return _start(host, port, workers, max_agents, nthread, streams, reserve_cpus, tls,
                      token, max_model_bytes=max_model_bytes)
    except BaseException:
        if streams is not None:
            streams.close()
        raise


def _start(host, port, workers, max_agents, nthread, streams, reserve_cpus, tls=None,
           token=None, max_model_bytes=None) -> Server:
    health_servicer = health.HealthServicer(
        experimental_non_blocking=True,
        experimental_thread_pool=futures.ThreadPoolExecutor(max_workers=1))

    def on_change(agent_id: str, agent) -> str:
        key = ""
        if streams is not None:
            if agent is not None:
                key = streams.attach(agent_id, agent)
            else:
                streams.detach(agent_id)
        status = health_pb2.HealthCheckResponse.SERVING if agent is not None else (
            health_pb2.HealthCheckResponse.SERVICE_UNKNOWN)
        health_servicer.set(f"{SERVICE_NAME}/{agent_id}", status)
        return key

    info = agent_pb2.GetServerInfoResponse(version=package_version())
    if streams is not None:
        settings = streams.info.settings
        info = agent_pb2.GetServerInfoResponse(
            version=info.version, server_id=streams.server_id, streaming=True,
            zenoh_listen=settings.listen, zenoh_connect=settings.connect,
            zenoh_mode=settings.mode)
    model_budget = {} if max_model_bytes is None else {"max_model_bytes": max_model_bytes}
    service = AgentService(max_agents=max_agents, nthread=nthread, reserve_cpus=reserve_cpus,
                           on_change=on_change, server_info=info,
                           max_control_calls=max(1, workers // 2), **model_budget)
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="recede-rpc"),
        options=[("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                 ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
                 # gRPC turns SO_REUSEPORT on by default: a second server on a taken port would
                 # bind it too, silently, and the kernel would split the clients between them.
                 ("grpc.so_reuseport", 0)],
        # The token is checked first; GetPolicy's response goes out as serialised once.
        interceptors=[*([TokenInterceptor(token)] if token is not None else ()),
                      SerializedResponses()],
    )
    agent_pb2_grpc.add_AgentServicer_to_server(service, server)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    try:
        address = f"{host}:{port}"
        bound = (server.add_secure_port(address, tls) if tls is not None
                 else server.add_insecure_port(address))
    except RuntimeError:  # gRPC says only "Failed to bind"; taken since check_address?
        bound = 0
    if bound == 0:
        check_address(host, port)  # raises, saying why, if a plain socket cannot bind it either
        raise RuntimeError(f"cannot bind {host}:{port}")
    server.start()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return Server(server, bound, service, health_servicer, streams)


def serve(host: str, port: int, workers: int, max_agents: int, zenoh_config=None,
          server_id: str | None = None, reserve_cpus: int = BACKGROUND_RESERVED_CPUS,
          tls: grpc.ServerCredentials | None = None, token: str | None = None,
          insecure: bool = False, mutual_tls: bool = False,
          max_model_bytes: int | None = None) -> int:
    """Runs a server until SIGTERM or SIGINT.

    Prints ``recede zenoh: ...`` (when streaming), ``recede security: ...`` (with TLS or a
    token) and then ``recede listening on HOST:PORT`` once ready. ``tls``, ``token`` and
    ``insecure`` are :func:`create_server`'s; ``mutual_tls`` only says so in that line.
    """
    logging.basicConfig(level=logging.INFO, format="recede: %(levelname)s: %(message)s")
    route_mujoco_warnings()  # into this log, rate-limited; no MUJOCO_LOG.TXT in the cwd
    if zenoh_config is not None:
        import zenoh

        zenoh.init_log_from_env_or("error")  # RUST_LOG overrides
    server = create_server(host, port, workers, max_agents, zenoh_config=zenoh_config,
                           server_id=server_id, reserve_cpus=reserve_cpus, tls=tls,
                           token=token, insecure=insecure, max_model_bytes=max_model_bytes)
    if server.streams is not None:
        settings = server.streams.info.settings
        where = []
        if settings.listen:
            where.append("listening on " + ", ".join(settings.listen))
        if settings.connect:
            where.append("connecting to " + ", ".join(settings.connect))
        print(f"recede zenoh: {settings.mode}, {'; '.join(where) or 'no endpoints'}; "
              f"keys recede/{server.streams.server_id}/<agent>/...", flush=True)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    if tls is not None or token is not None:
        said = [("TLS with client certificates" if mutual_tls else "TLS") if tls else "no TLS",
                "bearer token on every RPC but health" if token else "no token"]
        print(f"recede security: {', '.join(said)}", flush=True)
    shown = f"[{host}]" if ":" in host else host
    print(f"recede listening on {shown}:{server.port}", flush=True)
    # Timed waits: a signal the kernel hands to another thread (gRPC's, the planners') only
    # runs its Python handler when the main thread next runs, so the main thread must wake.
    while not stop.wait(0.2):
        pass
    print("recede: shutting down", file=sys.stderr, flush=True)
    # Whatever runs (a handler inside a long iteration, a stuck client), the process ends
    # within SHUTDOWN_SECONDS of the signal: past it, exit without waiting for threads.
    watchdog = threading.Timer(SHUTDOWN_SECONDS, _exit_now)
    watchdog.daemon = True
    watchdog.start()
    server.stop(grace=2.0)
    return 0


# Seconds from SIGTERM (or SIGINT) to the end of the process at most.
SHUTDOWN_SECONDS = 4.5


def _exit_now() -> None:
    print(f"recede: still busy {SHUTDOWN_SECONDS:g} s after the signal; exiting now",
          file=sys.stderr, flush=True)
    os._exit(1)
