"""The ``Control`` call: a plant's states in, the agent's policies out, on one stream.

A plant on its own clock (a robot, a simulator in real time) streams its state as often as it
has one and waits for nothing; the server sets each as ``SetState`` does, and sends every policy
the agent publishes as soon as it is published (the current one first), with the agent's state
then (the task's transition may have moved a goal). There is no round trip per step: what the
plant applies is the newest policy it has, evaluated at its own time.

A call holds one RPC worker thread (the response stream) and one thread of its own (reading the
requests); :class:`~recede.server.rpc.service.AgentService` bounds how many run at once.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Iterator

import grpc

from recede.protocol import messages
from recede.server.engine.agent import Agent
from recede.server.engine.errors import InvalidArgumentError
from recede.server.rpc import convert
from recede.v1 import agent_pb2 as pb

#: How often a call with nothing to send checks that its client and its agent are still there
#: (s): a new policy wakes it at once.
CHECK_PERIOD_S = 0.1


class _Wake:
    """An agent listener that wakes a Control call when a policy is published."""

    def __init__(self) -> None:
        self.event = threading.Event()

    def on_state(self, agent: Agent, state, sequence: int) -> None:  # noqa: D102
        pass

    def on_iteration(self, agent: Agent, stats) -> None:  # noqa: D102
        self.event.set()


def control_responses(agent: Agent, agent_id: str, first: pb.ControlRequest,
                      requests: Iterator[pb.ControlRequest], context: grpc.ServicerContext,
                      still_there: Callable[[], object]) -> Iterator[bytes]:
    """The responses of one Control call, serialised (sent as they are).

    Args:
        agent: the agent the first request named.
        agent_id: its id.
        first: the first request (its state, if any, is set first).
        requests: the rest of the requests.
        context: the call's context (the call ends when it is no longer active).
        still_there: looks the agent up again; raises NotFoundError once it is closed.

    Raises:
        InvalidArgumentError: a request named another agent or carried a bad state.
        NotFoundError: the agent was closed.
    """
    wake = _Wake()
    failure: list[BaseException] = []
    ended = threading.Event()

    def read() -> None:
        try:
            for request in itertools.chain((first,), requests):
                if request.agent_id and request.agent_id != agent_id:
                    raise InvalidArgumentError(
                        f"agent_id: a Control call stays with its first agent '{agent_id}', "
                        f"got '{request.agent_id}'")
                if request.HasField("state"):
                    agent.set_state(**messages.state_fields(request.state))
        except grpc.RpcError:  # the client went away: the response loop sees it too
            pass
        except Exception as e:  # noqa: BLE001 - reported on the call (its status)
            failure.append(e)
        finally:
            ended.set()
            wake.event.set()

    agent.add_listener(wake)
    reader = threading.Thread(target=read, name=f"recede-control-{agent_id}", daemon=True)
    reader.start()
    try:
        sent = None
        while context.is_active():
            still_there()
            stamped = agent.stamped_policy()
            if stamped is not sent:  # a new record: each policy is published once, whole
                sent = stamped
                yield convert.control_response(stamped, agent.state)
            if failure:
                raise failure[0]
            if ended.is_set():
                return
            wake.event.wait(CHECK_PERIOD_S)
            wake.event.clear()
    finally:
        agent.remove_listener(wake)
