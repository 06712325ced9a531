"""The agent server's lifecycle: build, bind, announce, serve, shut down gracefully.

``create_server`` is separate from ``serve`` so tests (and embedders) can run a server on an
ephemeral loopback port and stop it themselves.
"""

from __future__ import annotations

import signal
import sys
import threading
from concurrent import futures
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from recede.server.service import AgentService
from recede.v1 import agent_pb2, agent_pb2_grpc

SERVICE_NAME = agent_pb2.DESCRIPTOR.services_by_name["Agent"].full_name
# Models arrive inside CreateAgent: allow them up to this size (as MJPC's 40 MiB).
MAX_MESSAGE_BYTES = 40 * 1024 * 1024


@dataclass
class Server:
    """A running agent server.

    Attributes:
        grpc_server: the gRPC server.
        port: the bound port.
        service: the agent service (its agents).
        health: the health service (overall, the Agent service, and one entry per agent).
    """

    grpc_server: grpc.Server
    port: int
    service: AgentService
    health: health.HealthServicer

    def stop(self, grace: float | None = 1.0) -> None:
        """Marks everything NOT_SERVING, stops accepting calls, closes the agents."""
        self.health.enter_graceful_shutdown()
        self.grpc_server.stop(grace).wait()
        self.service.close()


def create_server(host: str = "127.0.0.1", port: int = 0, workers: int = 8,
                  max_agents: int = 16, nthread: int | None = None) -> Server:
    """Builds and starts a server bound to ``host:port`` (port 0 picks a free one).

    Raises:
        RuntimeError: the address cannot be bound.
    """
    health_servicer = health.HealthServicer(
        experimental_non_blocking=True,
        experimental_thread_pool=futures.ThreadPoolExecutor(max_workers=1))

    def on_change(agent_id: str, alive: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if alive else (
            health_pb2.HealthCheckResponse.SERVICE_UNKNOWN)
        health_servicer.set(f"{SERVICE_NAME}/{agent_id}", status)

    service = AgentService(max_agents=max_agents, nthread=nthread, on_change=on_change)
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="recede-rpc"),
        options=[("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                 ("grpc.max_send_message_length", MAX_MESSAGE_BYTES)],
    )
    agent_pb2_grpc.add_AgentServicer_to_server(service, server)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise RuntimeError(f"cannot bind {host}:{port}")
    server.start()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return Server(server, bound, service, health_servicer)


def serve(host: str, port: int, workers: int, max_agents: int) -> int:
    """Runs a server until SIGTERM or SIGINT; prints ``recede listening on HOST:PORT``."""
    server = create_server(host, port, workers, max_agents)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    shown = f"[{host}]" if ":" in host else host
    print(f"recede listening on {shown}:{server.port}", flush=True)
    stop.wait()
    print("recede: shutting down", file=sys.stderr, flush=True)
    server.stop(grace=2.0)
    return 0
