"""The plants a closed-loop run drives, and the factory of remote ones.

:func:`recede.server.tools.demo.run_closed_loop` drives a :class:`Plant`: the engine's own
:class:`~recede.server.engine.agent.Agent` (planner and physics in this process), or a local
simulation under a server's agent, over gRPC (:class:`~.grpc_plant.RemotePlant`, a call per
control step, or :class:`~.control_plant.ControlPlant`, one Control stream) or Zenoh
(:class:`~.zenoh_plant.ZenohPlant`), which :func:`remote_plant` builds for ``recede demo
--server`` and ``recede bench live`` alike.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import mujoco
    import numpy as np

    from recede.client.agent import RemoteAgent
    from recede.protocol.state import State
    from recede.server.engine.parameters import CostConfig
    from recede.server.engine.task import Task


@runtime_checkable
class Plant(Protocol):
    """What a closed-loop run drives: a plant with a planner behind it.

    Attributes:
        model: the plant's model.
        task: its task (cost terms, success criterion).
        settings: the agent's settings (``timestep``: the control step, s).
        planner: the planner's description (``name``).
        config: the cost configuration (weights, parameters, mode) the costs are judged with.
        state: the plant's current state.
    """

    model: mujoco.MjModel
    task: Task
    settings: Any
    planner: Any
    config: CostConfig

    @property
    def state(self) -> State: ...  # noqa: D102

    def planner_step(self, iterations: int = 1) -> Any:
        """Runs (or, for a server planning in the background, waits on) planner iterations."""

    def step(self) -> State:
        """One physics step with the current policy's action."""

    def get_action(self) -> np.ndarray:
        """The action the plant applies at its current state."""

    def cost_term_values(self) -> dict[str, float]:
        """Each cost term's value at the current state."""


@runtime_checkable
class ServedPlant(Plant, Protocol):
    """A plant under a server's agent: the run's summary says what the server did."""

    background: bool

    def traffic(self) -> dict[str, int]:
        """What the plant has sent: round trips and states."""

    def server_iterations(self) -> int:
        """The planner iterations the server has run for this agent."""


class TransportError(RuntimeError):
    """The Zenoh side of a remote plant could not be set up (the message says where)."""


@contextlib.contextmanager
def remote_plant(client: RemoteAgent, task: Task, *, zenoh: bool = False,
                 connect: str | None = None, config_file: str | None = None,
                 background: bool = False, realtime: bool = False,
                 policy: bool = True, slowdown: float = 1.0, stream: bool = False) -> Iterator:
    """A local plant of ``task`` under ``client``'s agent, closed (with its session) on exit.

    Args:
        client: the remote agent.
        task: the task, built locally.
        zenoh: exchange states and actions over Zenoh (:class:`~.zenoh_plant.ZenohPlant`,
            the server planning in the background); else gRPC (:class:`RemotePlant`).
        connect: with ``zenoh``, the endpoint (default: the server's own).
        config_file: a Zenoh JSON5 config instead of ``connect`` (implies ``zenoh``).
        background: over gRPC, the server plans continuously.
        realtime: pace the plant to the wall clock.
        slowdown: with ``realtime``, run the plant at ``1 / slowdown`` of real time (S times
            the planning time per simulated second: a machine S times faster).
        stream: over gRPC, one Control call (:class:`~.control_plant.ControlPlant`: the state
            every physics step, the newest policy back, the server planning in the
            background) instead of a SetState and a GetPolicy per control step.
        policy: evaluate the server's policy at the plant (False: ask for every physics step's
            action, as MJPC's clients do).

    Raises:
        TransportError: no Zenoh session, or nobody answers at that endpoint.
    """
    from recede.server.tools.plants.grpc_plant import RemotePlant

    streams = None
    if zenoh or config_file:
        import zenoh as zenoh_lib

        from recede.server.tools.plants.zenoh_plant import ZenohPlant

        where = (f"--zenoh-config {config_file}" if config_file else
                 f"--zenoh {connect}" if connect else "--zenoh")
        try:
            streams = client.open_streams(connect=connect or None, config_file=config_file)
        except (RuntimeError, ValueError, zenoh_lib.ZError) as e:
            raise TransportError(f"{where}: {e}") from e
        try:
            plant = ZenohPlant(client, task, streams, realtime=realtime, policy=policy,
                               slowdown=slowdown)
        except TimeoutError as e:  # nobody answers there: a wrong endpoint, most likely
            streams.close()
            raise TransportError(f"{where}: {e}") from e
        except BaseException:
            streams.close()
            raise
    elif stream:
        from recede.server.tools.plants.control_plant import ControlPlant

        plant = ControlPlant(client, task, realtime=realtime, slowdown=slowdown)
    else:
        plant = RemotePlant(client, task, background=background, realtime=realtime,
                            policy=policy, slowdown=slowdown)
    try:
        yield plant
    finally:
        try:
            plant.close()
        finally:
            if streams is not None:
                streams.close()
