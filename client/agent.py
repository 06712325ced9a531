"""A thin Python client of the agent server, shaped like MJPC's ``mujoco_mpc.agent.Agent``.

numpy in, numpy and dataclasses out (never protos); every call carries a deadline; every server
error is raised as :class:`AgentError` with its status code. Without a server address the client
starts a private ``recede serve`` subprocess on a free loopback port and stops it on close. Code
written for MJPC's client runs as written: ``Agent(task_id, model=mujoco_model)`` sends the model
compiled (mjb), and :meth:`RemoteAgent.best_trajectory` reads as MJPC's dict (``traj["states"]``).

    with Agent("cartpole") as agent:
        agent.set_state(qpos=[0.0, 3.1], qvel=[0.0, 0.0])
        agent.planner_step()
        action = agent.get_action()
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import grpc
import numpy as np

from recede.client.channel import TOKEN_ENV, Pem, open_channel
from recede.client.control import ControlStream
from recede.protocol.messages import (
    PlannerStats,
    array,
    parameter_message,
    policy_from_message,
    settings_message,
    state_fields_message,
    state_from_message,
    state_message,
    stats_from_message,
)
from recede.protocol.policy import PublishedPolicy
from recede.protocol.state import State
from recede.protocol.streams import agent_of
from recede.protocol.zenoh_config import reachable_endpoint
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

if TYPE_CHECKING:
    import mujoco


DEFAULT_TIMEOUT = 30.0  # seconds per call
# Seconds to wait for the server at ``server_address`` to answer before raising UNAVAILABLE: a
# server that is not running fails fast instead of after the call deadline.
DEFAULT_CONNECT_TIMEOUT = 2.0


class AgentError(Exception):
    """A failed call: the server's status code and message.

    Attributes:
        code: the ``grpc.StatusCode``.
        details: the server's message.
    """

    def __init__(self, code: grpc.StatusCode, details: str):
        super().__init__(f"{code.name}: {details}")
        self.code, self.details = code, details


@dataclass(frozen=True)
class BestTrajectory(Mapping):
    """The plan's predicted trajectory; also a read-only mapping of its fields, as MJPC's dict.

    ``traj.states`` and ``traj["states"]`` are the same array; ``keys()`` lists every field
    (MJPC's ``states``, ``actions`` and ``times``, with the same shapes, then ``costs``,
    ``traces`` and ``total_return``), and ``dict(traj)`` copies them.

    Attributes:
        times: ``(T,)`` s.
        states: ``(T, nq + nv + na)``.
        actions: ``(T - 1, nu)``.
        costs: ``(T,)`` risk-transformed stage costs.
        traces: ``(T, ntrace, 3)`` m.
        total_return: mean of ``costs``.
    """

    times: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    costs: np.ndarray
    traces: np.ndarray
    total_return: float

    def __getitem__(self, key: str) -> Any:
        if key not in _TRAJECTORY_KEYS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(_TRAJECTORY_KEYS)

    def __len__(self) -> int:
        return len(_TRAJECTORY_KEYS)


# MJPC's keys first (its dict has only these), then recede's additions.
_TRAJECTORY_KEYS = ("states", "actions", "times", "costs", "traces", "total_return")


def model_mjb(model: mujoco.MjModel) -> bytes:
    """A compiled model's bytes (``mj_saveModel``), as MJPC's client sends a model."""
    import mujoco  # only a caller holding an MjModel needs MuJoCo; the client does not

    buffer = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


def start_server(*args: str, token: str | None = None) -> tuple[subprocess.Popen, str]:
    """Starts ``recede serve`` on a free loopback port; returns the process and its address.

    Its Zenoh peer listens on a free loopback port too (``GetServerInfo`` says which), unless
    ``args`` choose otherwise.

    Args:
        *args: more ``recede serve`` options, e.g. ``"--max-agents", "32"`` or ``"--no-zenoh"``.
        token: the token the server will require (None: none, whatever ``$RECEDE_TOKEN`` says
            in this process: a private server must not demand a token its client lacks).
    """
    if not any(a.startswith(("--no-zenoh", "--zenoh-port", "--zenoh-config")) for a in args):
        args = ("--zenoh-port", "0", *args)
    # The server's log goes to a file, not a pipe nobody reads (a full pipe would block it).
    log = tempfile.TemporaryFile(mode="w+")
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    if token is not None:
        env[TOKEN_ENV] = token  # in the environment, not in argv where `ps` shows it
    proc = subprocess.Popen(
        [sys.executable, "-m", "recede.server.tools.cli", "serve", "--port", "0", *args],
        stdout=subprocess.PIPE, stderr=log, text=True, env=env,
    )
    seen = []
    for line in proc.stdout:
        if line.startswith("recede listening on "):
            return proc, line.split("recede listening on ", 1)[1].strip()
        seen.append(line)
        if len(seen) > 20:
            break
    proc.kill()
    proc.wait()
    log.seek(0)
    raise RuntimeError(f"recede serve did not start: {''.join(seen)}{log.read()}")


class RemoteAgent(contextlib.AbstractContextManager):
    """One agent on a server, seen from a client (the engine's own is :class:`recede.server.Agent`).

    ``recede.client.Agent`` is the same class under MJPC's name for it.

    Args:
        task_id: the task to create an agent for (ignored when attaching with ``agent_id``).
        model: an ``mujoco.MjModel`` to use instead of the task's own, sent compiled (mjb) as
            MJPC's client does; it must declare the task's cost terms and the names its residual
            reads (e.g. ``mujoco.MjModel.from_xml_path`` of the task's file, edited).
        server_address: ``host:port`` of a running server; None starts a private one.
        agent_id: attach to this existing agent instead of creating one (it is then not closed).
        planner: planner name (default: the task's).
        settings: setting overrides by full numeric name.
        seed: random seed of the agent.
        model_xml: a self-contained task MJCF to use instead of the task's own (exclusive with
            ``model``).
        timeout: deadline of every call (s).
        connect_timeout: how long to wait for the server at ``server_address`` to answer (s;
            default 2). Raise it to wait for a server that is still starting; a private server
            (no ``server_address``) is waited for up to ``timeout``.
        token: the bearer token of a server started with ``--token-file`` or
            ``$RECEDE_TOKEN`` (sent as ``authorization: Bearer <token>`` on every call).
        root_certificates: CA certificates (PEM bytes or a file path) that signed the server's
            TLS certificate; giving them connects with TLS.
        tls: connect with TLS even without ``root_certificates`` (the system's CAs).
        private_key: the client's key (PEM bytes or a path), for a server with
            ``--tls-client-ca`` (mutual TLS).
        certificate_chain: the client's certificate (PEM bytes or a path), with
            ``private_key``.

    Raises:
        AgentError: no server answered (``UNAVAILABLE``), or the server rejected the agent
            (unknown task, bad settings, a model that breaks the task specification, ...).
        ValueError: neither ``task_id`` nor ``agent_id``, both ``model`` and ``model_xml``, or
            a certificate that cannot be read.
    """

    def __init__(
        self,
        task_id: str | None = None,
        model: mujoco.MjModel | None = None,
        *,
        server_address: str | None = None,
        agent_id: str | None = None,
        planner: str | None = None,
        settings: Mapping[str, float | Sequence[float]] | None = None,
        seed: int = 0,
        model_xml: str | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
        token: str | None = None,
        root_certificates: Pem | None = None,
        tls: bool | None = None,
        private_key: Pem | None = None,
        certificate_chain: Pem | None = None,
    ):
        if model is not None and model_xml is not None:
            raise ValueError("give model or model_xml, not both")
        mjb = model_mjb(model) if model is not None and agent_id is None else None
        self.timeout = timeout
        self._process = None
        if server_address is None:
            self._process, server_address = start_server(token=token)
            connect_timeout = max(connect_timeout, timeout)  # it listens already
        self.server_address = server_address
        self._channel = None
        try:
            self._channel = open_channel(
                server_address, token=token, root_certificates=root_certificates, tls=tls,
                private_key=private_key, certificate_chain=certificate_chain)
        except ValueError:
            self.close()
            raise
        try:
            grpc.channel_ready_future(self._channel).result(timeout=connect_timeout)
        except grpc.FutureTimeoutError:
            self.close()
            if root_certificates is not None or tls:
                hint = ("did the TLS handshake fail? root_certificates= must have signed the "
                        "server's certificate, and a server with --tls-client-ca wants "
                        "private_key= and certificate_chain=")
            else:
                hint = ("is `recede serve` running there? a server with TLS needs "
                        "root_certificates=; pass connect_timeout= to wait longer for one that "
                        "is starting")
            raise AgentError(
                grpc.StatusCode.UNAVAILABLE,
                f"no recede server answered at {server_address} within {connect_timeout:g} s "
                f"({hint})") from None
        self._stub = agent_pb2_grpc.AgentStub(self._channel)
        self._owned = agent_id is None
        if agent_id is None:
            if task_id is None:
                self.close()
                raise ValueError("give a task_id to create an agent, or an agent_id to attach")
            overrides = {k: pb.Values(values=list(np.atleast_1d(np.asarray(v, dtype=float))))
                         for k, v in (settings or {}).items()}
            request = pb.CreateAgentRequest(task_id=task_id, planner=planner or "",
                                            settings=overrides, seed=seed)
            if model_xml is not None:
                request.model.xml = model_xml
            elif mjb is not None:
                request.model.mjb = mjb
            try:
                self.description = self._call("CreateAgent", request)
            except AgentError:
                self.close()
                raise
            self.agent_id = self.description.agent_id
        else:
            self.agent_id = agent_id
            self.description = None
            self.get_state()  # fails now, with NOT_FOUND, if there is no such agent

    # -- streaming --------------------------------------------------------------------------------

    def server_info(self) -> pb.GetServerInfoResponse:
        """The server's version, id and Zenoh endpoints."""
        return self._call("GetServerInfo", pb.GetServerInfoRequest())

    @property
    def stream_key(self) -> str:
        """Zenoh key prefix ``recede/<server>/<agent>`` of this agent's streams ("" if none)."""
        if self.description is not None:
            return self.description.stream_key
        agents = self._call("ListAgents", pb.ListAgentsRequest()).agents
        return next((a.stream_key for a in agents if a.agent_id == self.agent_id), "")

    def zenoh_endpoint(self) -> str:
        """An endpoint of the server's Zenoh that this client can reach (its first listener).

        Raises:
            RuntimeError: the server does not stream, or listens nowhere (it then connects to
                a router: pass that router's endpoint, or a Zenoh config, instead).
        """
        info = self.server_info()
        if not info.streaming:
            raise RuntimeError(f"the server at {self.server_address} does not stream (--no-zenoh)")
        if not info.zenoh_listen:
            raise RuntimeError(
                f"the server at {self.server_address} listens on no Zenoh endpoint (it connects "
                f"to {', '.join(info.zenoh_connect) or 'nothing'}); connect there instead")
        return reachable_endpoint(info.zenoh_listen[0], self.server_address)

    def open_streams(self, connect: str | None = None, config_file: str | None = None):
        """A :class:`recede.client.stream.Streams` session on this agent's server.

        Args:
            connect: Zenoh endpoint (default: :meth:`zenoh_endpoint`).
            config_file: a Zenoh JSON5 config instead.
        """
        from recede.client.stream import Streams

        key = self.stream_key
        if not key:
            raise RuntimeError(f"agent {self.agent_id} is not streamed (server runs --no-zenoh)")
        if connect is None and config_file is None:
            connect = self.zenoh_endpoint()
        return Streams(connect, config_file=config_file, server=agent_of(key)[0])

    def get_model(self) -> mujoco.MjModel:
        """The agent's compiled model as the server has it (``GetModel``), e.g. to draw it.

        It is the task's own model or the one its client sent. The answer also describes the
        agent (cost terms with weight bounds, parameters, modes, planner, stream key): after
        this call :attr:`description` holds it, also for a client that attached with
        ``agent_id`` (whose ``description`` was None).
        """
        import mujoco  # only a caller that wants a model needs MuJoCo; the client does not

        response = self._call("GetModel", pb.GetModelRequest(agent_id=self.agent_id))
        self.description = response.agent
        # From memory: the name is looked up in the assets first (MuJoCo's virtual files).
        return mujoco.MjModel.from_binary_path("agent.mjb", {"agent.mjb": response.mjb})

    # -- plumbing -------------------------------------------------------------------------------

    def _call(self, method: str, request):
        try:
            return getattr(self._stub, method)(request, timeout=self.timeout)
        except grpc.RpcError as e:
            raise AgentError(e.code(), e.details()) from None

    def close(self) -> None:
        """Closes the agent (if this client created it), the channel and a private server."""
        if getattr(self, "_owned", False) and getattr(self, "agent_id", None):
            with contextlib.suppress(AgentError):
                self._call("CloseAgent", pb.CloseAgentRequest(agent_id=self.agent_id))
            self._owned = False
        if getattr(self, "_channel", None) is not None:
            self._channel.close()
            self._channel = None
        if self._process is not None:
            self._process.terminate()
            try:
                self._process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._process.kill()
            self._process = None

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state, actions, planning ---------------------------------------------------------------

    def set_state(self, *, time=None, qpos=None, qvel=None, act=None, mocap_pos=None,
                  mocap_quat=None, userdata=None,
                  return_action: bool = False) -> State | tuple[State, np.ndarray]:
        """Sets any part of the state (then the server runs ``mj_forward`` and the transition).

        Args:
            time: s.
            qpos: ``(nq,)``.
            qvel: ``(nv,)``.
            act: ``(na,)``.
            mocap_pos: ``(nmocap, 3)``.
            mocap_quat: ``(nmocap, 4)``.
            userdata: ``(nuserdata,)``.
            return_action: also return the action for the new state, in the same round trip
                (exactly what :meth:`get_action` would return right after).

        Returns:
            The new state (after the task's transition); with ``return_action``,
            ``(state, action)``.
        """
        message = state_fields_message(time, qpos=qpos, qvel=qvel, act=act, mocap_pos=mocap_pos,
                                       mocap_quat=mocap_quat, userdata=userdata)
        response = self._call("SetState", pb.SetStateRequest(
            agent_id=self.agent_id, state=message, return_action=return_action))
        if return_action:
            return state_from_message(response.state), np.asarray(response.action)
        return state_from_message(response.state)

    def get_state(self) -> State:
        """The agent's state."""
        request = pb.GetStateRequest(agent_id=self.agent_id)
        return state_from_message(self._call("GetState", request).state)

    def get_action(self, time: float | None = None, averaging_duration: float = 0.0,
                   nominal_action: bool = False, use_previous_policy: bool = False) -> np.ndarray:
        """``(nu,)`` the policy's action (see ``Agent.get_action`` of the engine)."""
        request = pb.GetActionRequest(agent_id=self.agent_id,
                                      averaging_duration=averaging_duration,
                                      nominal_action=nominal_action,
                                      use_previous_policy=use_previous_policy)
        if time is not None:
            request.time = float(time)
        return np.asarray(self._call("GetAction", request).action)

    def control(self) -> ControlStream:
        """Opens a Control call: the plant's states out, the newest policy in.

        Neither waits (see :class:`~recede.client.control.ControlStream`). The server sets
        each state as :meth:`set_state` does; plan in the background (:meth:`start_planning`)
        for it to publish new policies. Close it (or use it as a context manager) when the
        plant stops.
        """
        return ControlStream(self._stub, self.agent_id, AgentError)

    def get_policy(self, use_previous_policy: bool = False) -> PublishedPolicy:
        """The agent's current policy, to evaluate here without a round trip per action.

        ``policy.action(time, state)`` returns what :meth:`get_action` would for that time and
        state (``state`` None: the nominal action, as ``nominal_action=True``); ``iteration``
        and ``published`` (server wall clock, s) say how old it is.

        Args:
            use_previous_policy: the policy before the last iteration.
        """
        response = self._call("GetPolicy", pb.GetPolicyRequest(
            agent_id=self.agent_id, use_previous_policy=use_previous_policy))
        return policy_from_message(response.policy)

    def planner_step(self, iterations: int = 1, deadline_seconds: float = 0.0) -> PlannerStats:
        """Runs planner iterations (or iterates until ``deadline_seconds`` of wall time)."""
        response = self._call("PlannerStep", pb.PlannerStepRequest(
            agent_id=self.agent_id, iterations=iterations, deadline_seconds=deadline_seconds))
        return stats_from_message(response.stats)

    def step(self, use_previous_policy: bool = False, steps: int = 1) -> State:
        """Advances the server's plant ``steps`` physics steps with the policy."""
        response = self._call("Step", pb.StepRequest(
            agent_id=self.agent_id, use_previous_policy=use_previous_policy, steps=steps))
        return state_from_message(response.state)

    def reset(self) -> State:
        """Resets the plant to its home keyframe and clears the plan."""
        request = pb.ResetRequest(agent_id=self.agent_id)
        return state_from_message(self._call("Reset", request).state)

    # -- cost configuration ---------------------------------------------------------------------

    def set_task_parameter(self, name: str, value: float | str) -> None:
        """Sets one task parameter (a number, or an option name for a selection)."""
        self.set_task_parameters({name: value})

    def set_task_parameters(self, parameters: Mapping[str, float | str]) -> None:
        """Sets task parameters (numbers, or option names for selections)."""
        self._call("SetTaskParameters", pb.SetTaskParametersRequest(
            agent_id=self.agent_id,
            parameters={n: parameter_message(v) for n, v in parameters.items()}))

    def get_task_parameters(self) -> dict[str, float | str]:
        """Task parameters: numbers, or option names for selections."""
        response = self._call("GetTaskParameters",
                              pb.GetTaskParametersRequest(agent_id=self.agent_id))
        return {n: (v.selection if v.WhichOneof("value") == "selection" else v.numeric)
                for n, v in response.parameters.items()}

    def set_cost_weights(self, weights: Mapping[str, float],
                         reset_to_defaults: bool = False) -> None:
        """Changes cost weights (names case-insensitive); optionally resets the others first."""
        self._call("SetCostWeights", pb.SetCostWeightsRequest(
            agent_id=self.agent_id, cost_weights=dict(weights),
            reset_to_defaults=reset_to_defaults))

    def _values_weights(self):
        return self._call("GetCostValuesAndWeights",
                          pb.GetCostValuesAndWeightsRequest(agent_id=self.agent_id))

    def get_cost_weights(self) -> dict[str, float]:
        """Current weight of each cost term."""
        return {n: v.weight for n, v in self._values_weights().values_weights.items()}

    def get_cost_term_values(self) -> dict[str, float]:
        """Each term's unweighted norm at the current state."""
        return {n: v.value for n, v in self._values_weights().values_weights.items()}

    def get_total_cost(self) -> float:
        """``sum_i w_i n_i`` at the current state."""
        return self._values_weights().total

    def get_residuals(self) -> dict[str, np.ndarray]:
        """Each term's residual at the current state."""
        response = self._call("GetResiduals", pb.GetResidualsRequest(agent_id=self.agent_id))
        return {n: np.asarray(r.values) for n, r in response.values.items()}

    def set_mode(self, mode: str) -> None:
        """Switches mode (exact name)."""
        self._call("SetMode", pb.SetModeRequest(agent_id=self.agent_id, mode=mode))

    def get_mode(self) -> str:
        """The current mode."""
        return self._call("GetMode", pb.GetModeRequest(agent_id=self.agent_id)).mode

    def get_all_modes(self) -> list[str]:
        """All mode names."""
        return list(self._call("GetAllModes",
                               pb.GetAllModesRequest(agent_id=self.agent_id)).mode_names)

    def best_trajectory(self) -> BestTrajectory | None:
        """The plan's trajectory (None before the first plan).

        It also reads as MJPC's dict: ``traj["states"]`` ``(T, nq + nv + na)``,
        ``traj["actions"]`` ``(T - 1, nu)``, ``traj["times"]`` ``(T,)``. Unlike MJPC's, it
        needs no ``model`` on the client (the server sends the shapes), and it is None, not
        arrays, before the first planner step.
        """
        r = self._call("GetBestTrajectory", pb.GetBestTrajectoryRequest(agent_id=self.agent_id))
        if r.steps == 0:
            return None
        return BestTrajectory(array(r.times), array(r.states), array(r.actions), array(r.costs),
                              array(r.traces), r.total_return)

    def set_mocap(self, poses: Mapping[str, tuple[Sequence[float] | None,
                                                   Sequence[float] | None]]) -> State:
        """Sets mocap body poses by name: ``{body: (pos or None, quat or None)}``."""
        mocap = {n: pb.Pose(pos=list(pos or []), quat=list(quat or []))
                 for n, (pos, quat) in poses.items()}
        response = self._call("Update", pb.UpdateRequest(agent_id=self.agent_id, mocap=mocap))
        return state_from_message(response.state)

    def update(self, *, state: State | None = None, cost_weights=None, parameters=None,
               mode: str | None = None, mocap=None) -> State:
        """Applies state, weights, parameters, mode and mocap poses together, or nothing."""
        request = pb.UpdateRequest(agent_id=self.agent_id, cost_weights=dict(cost_weights or {}))
        if state is not None:
            request.state.CopyFrom(state_message(state))
        for n, v in (parameters or {}).items():
            request.parameters[n].CopyFrom(parameter_message(v))
        if mode is not None:
            request.mode = mode
        for n, (pos, quat) in (mocap or {}).items():
            request.mocap[n].CopyFrom(pb.Pose(pos=list(pos or []), quat=list(quat or [])))
        return state_from_message(self._call("Update", request).state)

    # -- planner control ------------------------------------------------------------------------

    def set_planner(self, name: str, **settings: float | Sequence[float]) -> None:
        """Switches planner, with settings by full numeric name."""
        values = {k: tuple(np.atleast_1d(np.asarray(v, dtype=float))) for k, v in settings.items()}
        self._call("SetPlanner", pb.SetPlannerRequest(
            agent_id=self.agent_id, planner=name, settings=settings_message(values)))

    def get_planner_settings(self) -> dict:
        """``{"planner": name, "horizon_steps": T, "settings": {name: values}}``."""
        r = self._call("GetPlannerSettings",
                       pb.GetPlannerSettingsRequest(agent_id=self.agent_id))
        return {"planner": r.planner, "horizon_steps": r.horizon_steps,
                "settings": {n: tuple(v.values) for n, v in r.settings.items()}}

    def start_planning(self) -> None:
        """Plans continuously on the server from the latest state."""
        self._call("StartPlanning", pb.StartPlanningRequest(agent_id=self.agent_id))

    def stop_planning(self) -> None:
        """Stops background planning."""
        self._call("StopPlanning", pb.StopPlanningRequest(agent_id=self.agent_id))

    def planner_stats(self) -> PlannerStats:
        """Statistics of the last iteration, and the background planning rate."""
        request = pb.GetPlannerStatsRequest(agent_id=self.agent_id)
        return stats_from_message(self._call("GetPlannerStats", request).stats)


#: MJPC's name for :class:`RemoteAgent` (``mujoco_mpc.agent.Agent``): code written for MJPC's Python
#: client runs with ``from recede.client import Agent``.
Agent = RemoteAgent
