"""The gRPC adapter: ``recede.v1.Agent`` over in-process engine agents.

Thin by design: each RPC validates its agent id, converts the request
(:mod:`recede.server.rpc.convert`), calls the :class:`~recede.server.engine.agent.Agent` and
converts the answer. Engine errors map to status codes in one place
(:func:`_rpc`); an unexpected exception becomes INTERNAL and the server keeps running.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import secrets
import threading
import time
from collections.abc import Callable

import grpc
import numpy as np

from recede.protocol import messages
from recede.protocol.version import package_version
from recede.server.engine.agent import Agent
from recede.server.engine.background import BACKGROUND_RESERVED_CPUS
from recede.server.engine.checks import check_residual
from recede.server.engine.errors import (
    CancelledError,
    FailedPreconditionError,
    InvalidArgumentError,
    NotFoundError,
    OutOfRangeError,
)
from recede.server.engine.limits import MAX_ITERATIONS_PER_CALL, MAX_PLANNING_SECONDS
from recede.server.engine.planners import PLANNERS, documented_settings, planner_class
from recede.server.engine.registry import task_definition, task_definitions
from recede.server.engine.settings import SettingsError
from recede.server.engine.spec import TaskSpecError
from recede.server.rpc import client_models, control, convert
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

log = logging.getLogger("recede.server")

class ResourceExhaustedError(Exception):
    """The server holds as many agents as it may."""


# Longest status message the server sends: gRPC carries it in metadata (8 KiB by default), and
# a longer one would reach the client as RESOURCE_EXHAUSTED instead of the real status.
_MAX_DETAILS = 4000
# A created agent is only handed out with this much of its call's deadline left (s): with less,
# the reply would likely reach a client that has already given up (its DEADLINE_EXCEEDED), and
# the agent would be held by nobody. is_active() alone misses a deadline that passed while the
# agent was built but whose cancellation the server's completion queue has not processed yet.
_REPLY_MARGIN_S = 0.005


def _details(error: BaseException | str) -> str:
    text = str(error)
    return text if len(text) <= _MAX_DETAILS else (
        f"{text[:_MAX_DETAILS]}... ({len(text) - _MAX_DETAILS} more characters)")


def _call(method: Callable, self, request, context):
    """Runs one RPC handler, mapping engine errors to gRPC status codes.

    A plain function called on every request (rather than logic inside the decorator's closure)
    so that each request runs the mapping as it is now, which is also what mutation testing
    needs to see a change to it.
    """
    try:
        return method(self, request, context)
    except Exception as e:  # noqa: BLE001 - every error becomes a status
        _abort(context, e, method.__name__)


def _stream_rpc(method: Callable) -> Callable:
    """:func:`_rpc` for a handler that streams its responses (a generator)."""

    @functools.wraps(method)
    def wrapper(self, request_iterator, context):
        try:
            yield from method(self, request_iterator, context)
        except Exception as e:  # noqa: BLE001 - every error becomes a status
            _abort(context, e, method.__name__)

    return wrapper


def _abort(context, error: Exception, name: str) -> None:
    """Ends the call with the status code of ``error`` (raises, as ``context.abort`` does)."""
    try:
        raise error
    except NotFoundError as e:
        context.abort(grpc.StatusCode.NOT_FOUND, _details(e))
    except CancelledError as e:
        code = (grpc.StatusCode.DEADLINE_EXCEEDED if e.reason == "deadline"
                else grpc.StatusCode.CANCELLED)
        context.abort(code, _details(e))
    except OutOfRangeError as e:
        context.abort(grpc.StatusCode.OUT_OF_RANGE, _details(e))
    except (InvalidArgumentError, TaskSpecError, SettingsError) as e:
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, _details(e))
    except FailedPreconditionError as e:
        context.abort(grpc.StatusCode.FAILED_PRECONDITION, _details(e))
    except ResourceExhaustedError as e:
        context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, _details(e))
    except NotImplementedError as e:
        context.abort(grpc.StatusCode.UNIMPLEMENTED, _details(e))
    except Exception as e:  # a bug: report it, keep serving
        log.exception("%s failed", name)
        context.abort(grpc.StatusCode.INTERNAL, _details(f"{type(e).__name__}: {e}"))


def _cancellation(context) -> Callable[[], str | None]:
    """Asks, between iterations and steps, whether the request should stop, and why.

    A request stops when its client has gone (``"cancelled"``) or its gRPC deadline has passed
    (``"deadline"``); the agent closing is checked by the agent itself.
    """

    def reason() -> str | None:
        if not context.is_active():
            return "cancelled"
        remaining = context.time_remaining()
        if remaining is not None and remaining <= 0.0:
            return "deadline"
        return None

    return reason


def _rpc(method: Callable) -> Callable:
    """Maps engine errors to gRPC status codes; never lets an exception kill the server."""

    @functools.wraps(method)
    def wrapper(self, request, context):
        return _call(method, self, request, context)

    return wrapper


class SerializedResponses(grpc.ServerInterceptor):
    """Sends a handler's response as it is when the handler returns it serialised (bytes).

    GetPolicy returns its response serialised once, from the policy's arrays; gRPC's generated
    serializer would need a message (a parse and a second serialisation). A server that hosts
    :class:`~recede.server.rpc.service.AgentService` installs this interceptor.
    """

    #: The methods whose handlers return (or stream) serialised responses.
    METHODS = frozenset({"/recede.v1.Agent/GetPolicy", "/recede.v1.Agent/Control"})

    def intercept_service(self, continuation, handler_call_details):
        """The method's handler, its response serializer passing bytes through."""
        handler = continuation(handler_call_details)
        if handler is None or handler_call_details.method not in self.METHODS:
            return handler
        serializer = handler.response_serializer

        def serialize(response):
            return response if isinstance(response, bytes) else serializer(response)

        if handler.stream_stream is not None:
            return grpc.stream_stream_rpc_method_handler(
                handler.stream_stream, request_deserializer=handler.request_deserializer,
                response_serializer=serialize)
        return grpc.unary_unary_rpc_method_handler(
            handler.unary_unary, request_deserializer=handler.request_deserializer,
            response_serializer=serialize)


class AgentService(agent_pb2_grpc.AgentServicer):
    """Hosts many agents, each with its own task, planner and state.

    A gRPC server hosting it installs :class:`SerializedResponses` (``create_server`` does).

    Args:
        max_agents: agents the server may hold at once (RESOURCE_EXHAUSTED beyond).
        nthread: rollout threads per agent (None chooses by timing).
        on_change: called with ``(agent_id, agent)`` when an agent is created and with
            ``(agent_id, None)`` before it is closed; returns the agent's stream key (the Zenoh
            key prefix of its streams, "" when nothing streams it).
        server_info: what GetServerInfo answers.
        max_model_bytes: memory one client model (CreateAgent's ``model``) may make the server
            hold, estimated before it compiles (RESOURCE_EXHAUSTED beyond; see
            :mod:`~recede.server.rpc.client_models`).
        max_control_calls: Control calls open at once (RESOURCE_EXHAUSTED beyond): each holds
            an RPC worker thread for its whole length, so a server keeps some for the others.
    """

    def __init__(self, max_agents: int = 16, nthread: int | None = None,
                 reserve_cpus: int = BACKGROUND_RESERVED_CPUS,
                 on_change: Callable[[str, Agent | None], str] | None = None,
                 server_info: pb.GetServerInfoResponse | None = None,
                 max_model_bytes: int = client_models.DEFAULT_MAX_MODEL_MIB * client_models.MIB,
                 max_control_calls: int = 4):
        self.max_agents = max_agents
        self.max_control_calls = max_control_calls
        self._controls = 0  # Control calls open now
        self._model_budget = client_models.ModelBudget.for_server(max_model_bytes, nthread)
        self._nthread = nthread
        self._reserve_cpus = reserve_cpus
        self._agents: dict[str, Agent] = {}
        self._stream_keys: dict[str, str] = {}
        self._lock = threading.Lock()
        self._creating = 0  # creations past the max-agents check, not yet inserted
        self._on_change = on_change or (lambda agent_id, agent: "")
        self._server_info = server_info or pb.GetServerInfoResponse(version=package_version())

    def agent(self, agent_id: str) -> Agent:
        """An agent by id.

        Raises:
            NotFoundError: listing the agents.
        """
        with self._lock:
            agent = self._agents.get(agent_id)
            if agent is None:
                raise NotFoundError("agent", agent_id, self._agents)
            return agent

    def close(self) -> None:
        """Closes every agent."""
        with self._lock:
            agents, self._agents = list(self._agents.items()), {}
        for agent_id, agent in agents:
            self._on_change(agent_id, None)
            agent.close()

    # -- lifecycle ------------------------------------------------------------------------------

    @_rpc
    def CreateAgent(self, request, context):
        definition = task_definition(request.task_id)
        which = request.model.WhichOneof("source") if request.HasField("model") else None
        if which is None:
            task = definition.load()
        else:
            try:  # from memory, checked for files, sizes and sanity before it costs anything
                task = client_models.load_client_model(
                    definition, which, getattr(request.model, which), self._model_budget)
            except client_models.ModelBudgetError as e:
                raise ResourceExhaustedError(str(e)) from None
        with contextlib.suppress(NotImplementedError):  # no residual yet: UNIMPLEMENTED on use
            check_residual(task)  # a residual of the wrong shape: INVALID_ARGUMENT, naming the term
        with self._lock:
            # The slot is taken here, under the lock, so concurrent creations cannot overshoot.
            held = len(self._agents) + self._creating
            if held >= self.max_agents:
                raise ResourceExhaustedError(
                    f"the server holds {held} agents, its maximum (--max-agents); "
                    "close one first")
            self._creating += 1
        try:
            agent = Agent(task, planner=request.planner or None,
                          settings=convert.settings_dict(request.settings), seed=request.seed,
                          nthread=self._nthread, reserve_cpus=self._reserve_cpus)
        except BaseException:
            with self._lock:
                self._creating -= 1
            raise
        with self._lock:
            self._creating -= 1
            agent_id = self._new_id(task.name)
            self._agents[agent_id] = agent
        try:
            key = self._on_change(agent_id, agent)
        except Exception:
            with self._lock:
                self._agents.pop(agent_id, None)
            agent.close()
            raise
        with self._lock:
            closed = agent_id not in self._agents
            if not closed:
                self._stream_keys[agent_id] = key
        if closed:
            # Closed by another request while being announced: its CloseAgent may have run
            # on_change(id, None) before this on_change finished, so withdraw it again.
            self._on_change(agent_id, None)
            raise FailedPreconditionError(
                f"agent '{agent_id}' was closed while it was being created")
        gone = ("cancelled" if not context.is_active()
                else "deadline" if context.time_remaining() < _REPLY_MARGIN_S else None)
        if gone is not None:
            # Its client is gone (or will be before the reply): nobody would hold this agent.
            self._close(agent_id)
            raise CancelledError(gone, "the client went away while its agent was created"
                                 if gone == "cancelled" else
                                 "the deadline passed while the agent was created")
        return convert.describe_agent(agent_id, agent, key)

    def _new_id(self, task_name: str) -> str:
        """A fresh agent id: unguessable, so a stale client's id never names another's agent."""
        while True:
            agent_id = f"{task_name}-{secrets.token_hex(8)}"
            if agent_id not in self._agents:
                return agent_id

    def _close(self, agent_id: str) -> None:
        """Removes an agent, withdraws it from the streams and closes it."""
        with self._lock:
            agent = self._agents.pop(agent_id, None)
            if agent is None:
                raise NotFoundError("agent", agent_id, self._agents)
            self._stream_keys.pop(agent_id, None)
        self._on_change(agent_id, None)
        agent.close()

    @_rpc
    def CloseAgent(self, request, context):
        self._close(request.agent_id)
        return pb.CloseAgentResponse()

    @_rpc
    def ListAgents(self, request, context):
        with self._lock:
            items = list(self._agents.items())
            keys = dict(self._stream_keys)
        return pb.ListAgentsResponse(agents=[
            pb.AgentInfo(agent_id=i, task_id=a.task.name, planner=a.planner.name,
                         planning=a.planning, stream_key=keys.get(i, "")) for i, a in items])

    @_rpc
    def GetServerInfo(self, request, context):
        return self._server_info

    @_rpc
    def GetModel(self, request, context):
        agent = self.agent(request.agent_id)
        with self._lock:
            key = self._stream_keys.get(request.agent_id, "")
        return pb.GetModelResponse(mjb=convert.model_bytes(agent.model),
                                   agent=convert.describe_agent(request.agent_id, agent, key))

    @_rpc
    def ListTasks(self, request, context):
        tasks = []
        for name, definition in task_definitions().items():
            spec = definition.load().spec
            tasks.append(pb.TaskInfo(task_id=name, planner=planner_class(spec.agent.planner).name,
                                     horizon=spec.agent.horizon,
                                     cost_terms=list(spec.term_names)))
        return pb.ListTasksResponse(tasks=tasks)

    @_rpc
    def ListPlanners(self, request, context):
        return pb.ListPlannersResponse(planners=[
            pb.PlannerInfo(name=cls.name, index=cls.index, settings=[
                convert.setting_info(d) for d in documented_settings(cls)])
            for cls in PLANNERS.values()])

    # -- state, actions, planning ---------------------------------------------------------------

    @_rpc
    def GetState(self, request, context):
        return pb.GetStateResponse(state=messages.state_message(self.agent(request.agent_id).state))

    @_rpc
    def SetState(self, request, context):
        agent = self.agent(request.agent_id)
        state = agent.set_state(**messages.state_fields(request.state))
        response = pb.SetStateResponse(state=messages.state_message(state))
        if request.return_action:
            # GetAction's answer (no options) at this very state, even if another request sets
            # a state in between: the policy at the state's time, with its feedback.
            policy = agent.stamped_policy().policy
            response.action.extend(policy.action(state.time, state).tolist())
        return response

    @_rpc
    def GetAction(self, request, context):
        agent = self.agent(request.agent_id)
        action = agent.get_action(
            time=request.time if request.HasField("time") else None,
            averaging_duration=request.averaging_duration,
            nominal_action=request.nominal_action,
            use_previous_policy=request.use_previous_policy,
            cancel=_cancellation(context),
        )
        return pb.GetActionResponse(action=action.tolist())

    @_rpc
    def GetPolicy(self, request, context):
        # Serialised once, from the arrays; sent as it is (SerializedResponses).
        stamped = self.agent(request.agent_id).stamped_policy(request.use_previous_policy)
        return convert.policy_response(stamped)

    @_stream_rpc
    def Control(self, request_iterator, context):
        first = next(request_iterator, None)
        if first is None:  # the client closed its side at once
            return
        agent = self.agent(first.agent_id)
        with self._lock:
            if self._controls >= self.max_control_calls:
                raise ResourceExhaustedError(
                    f"Control: {self._controls} calls are open, the most this server allows "
                    f"({self.max_control_calls}: half its RPC workers); close one, or use "
                    "SetState and GetPolicy")
            self._controls += 1
        try:
            # Serialised once each, sent as they are (SerializedResponses).
            yield from control.control_responses(agent, first.agent_id, first, request_iterator,
                                                 context, lambda: self.agent(first.agent_id))
        finally:
            with self._lock:
                self._controls -= 1

    @_rpc
    def PlannerStep(self, request, context):
        agent = self.agent(request.agent_id)
        if agent.planning:
            raise FailedPreconditionError(
                f"agent '{request.agent_id}' is planning in the background; StopPlanning first")
        seconds = request.deadline_seconds
        if seconds < 0 or not np.isfinite(seconds):
            raise InvalidArgumentError(f"deadline_seconds: must be finite and >= 0, got {seconds}")
        if seconds > MAX_PLANNING_SECONDS:
            raise OutOfRangeError(
                f"deadline_seconds: at most {MAX_PLANNING_SECONDS:g} s, got {seconds:g}")
        cancel = _cancellation(context)
        if seconds > 0:
            # Iterations until the planning deadline: its end is a normal answer, not an error.
            end = time.perf_counter() + seconds

            def stop() -> str | None:
                return "planned" if time.perf_counter() >= end else cancel()

            try:
                agent.planner_step(MAX_ITERATIONS_PER_CALL, cancel=stop)
            except CancelledError as e:
                if e.reason != "planned":
                    raise
        else:
            agent.planner_step(max(1, request.iterations), cancel=cancel)
        return pb.PlannerStepResponse(stats=messages.stats_message(agent.stats))

    @_rpc
    def Step(self, request, context):
        agent = self.agent(request.agent_id)
        state = agent.step(use_previous_policy=request.use_previous_policy,
                           steps=max(1, request.steps), cancel=_cancellation(context))
        return pb.StepResponse(state=messages.state_message(state))

    @_rpc
    def Reset(self, request, context):
        agent = self.agent(request.agent_id)
        agent.reset()
        return pb.ResetResponse(state=messages.state_message(agent.state))

    # -- cost configuration ---------------------------------------------------------------------

    @_rpc
    def SetTaskParameters(self, request, context):
        agent = self.agent(request.agent_id)
        agent.set_task_parameters(
            {n: convert.parameter_value(n, v) for n, v in request.parameters.items()})
        return pb.SetTaskParametersResponse()

    @_rpc
    def GetTaskParameters(self, request, context):
        agent = self.agent(request.agent_id)
        return pb.GetTaskParametersResponse(parameters={
            n: messages.parameter_message(v) for n, v in agent.task_parameters().items()})

    @_rpc
    def SetCostWeights(self, request, context):
        agent = self.agent(request.agent_id)
        agent.set_cost_weights(dict(request.cost_weights), request.reset_to_defaults)
        return pb.SetCostWeightsResponse()

    @_rpc
    def GetResiduals(self, request, context):
        agent = self.agent(request.agent_id)
        return pb.GetResidualsResponse(values={
            n: pb.Residual(values=v.tolist()) for n, v in agent.residuals().items()})

    @_rpc
    def GetCostValuesAndWeights(self, request, context):
        agent = self.agent(request.agent_id)
        values, weights = agent.cost_term_values(), agent.cost_weights
        return pb.GetCostValuesAndWeightsResponse(
            values_weights={n: pb.ValueAndWeight(value=v, weight=weights[n])
                            for n, v in values.items()},
            total=sum(weights[n] * v for n, v in values.items()))

    @_rpc
    def SetMode(self, request, context):
        self.agent(request.agent_id).set_mode(request.mode)
        return pb.SetModeResponse()

    @_rpc
    def GetMode(self, request, context):
        return pb.GetModeResponse(mode=self.agent(request.agent_id).mode)

    @_rpc
    def GetAllModes(self, request, context):
        return pb.GetAllModesResponse(mode_names=list(self.agent(request.agent_id).modes))

    @_rpc
    def GetBestTrajectory(self, request, context):
        return convert.trajectory_message(self.agent(request.agent_id).best_trajectory())

    @_rpc
    def Update(self, request, context):
        agent = self.agent(request.agent_id)
        state = agent.update(
            state=messages.state_fields(request.state),
            cost_weights=dict(request.cost_weights),
            parameters={n: convert.parameter_value(n, v) for n, v in request.parameters.items()},
            mode=request.mode if request.HasField("mode") else None,
            mocap={n: (list(p.pos), list(p.quat)) for n, p in request.mocap.items()},
        )
        return pb.UpdateResponse(state=messages.state_message(state))

    # -- planner control ------------------------------------------------------------------------

    @_rpc
    def SetPlanner(self, request, context):
        self.agent(request.agent_id).set_planner(request.planner,
                                                 convert.settings_dict(request.settings))
        return pb.SetPlannerResponse()

    @_rpc
    def GetPlannerSettings(self, request, context):
        agent = self.agent(request.agent_id)
        return pb.GetPlannerSettingsResponse(
            planner=agent.planner_name,
            settings=messages.settings_message(agent.planner_settings()),
            horizon_steps=agent.settings.horizon_steps)

    @_rpc
    def StartPlanning(self, request, context):
        previous = self.agent(request.agent_id).start_planning()
        return pb.StartPlanningResponse(previous_error=previous)

    @_rpc
    def StopPlanning(self, request, context):
        self.agent(request.agent_id).stop_planning()
        return pb.StopPlanningResponse()

    @_rpc
    def GetPlannerStats(self, request, context):
        agent = self.agent(request.agent_id)
        return pb.GetPlannerStatsResponse(stats=messages.stats_message(
            agent.stats, agent.iterations_per_second, agent.planning_error))
