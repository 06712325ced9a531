"""A plant's side of the ``Control`` call: states out, the agent's newest policy in.

:meth:`recede.client.RemoteAgent.control` opens one. The plant sends its state whenever it has
one (:meth:`ControlStream.send`, which never waits) and reads the newest policy the server sent
(:meth:`ControlStream.newest`, which never waits either): no round trip per step. A thread of
its own receives the responses.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Iterator

import grpc
import numpy as np

from recede.protocol.messages import policy_from_message, state_fields_message, state_from_message
from recede.protocol.policy import PublishedPolicy
from recede.protocol.state import State
from recede.v1 import agent_pb2 as pb

#: Seconds :meth:`ControlStream.close` waits for the server to end the call before cancelling it.
CLOSE_TIMEOUT_S = 5.0


class ControlStream(contextlib.AbstractContextManager):
    """One Control call on an agent (see ``rpc Control`` in ``agent.proto``).

    Args:
        stub: the agent service's stub.
        agent_id: the agent.
        error: makes the client's error of a gRPC error (``AgentError``).

    Attributes:
        received: responses received so far.
        sent: states sent so far.
    """

    def __init__(self, stub, agent_id: str, error):
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._error_of = error
        self._lock = threading.Lock()
        self._newest: tuple[PublishedPolicy, State] | None = None
        self._arrived = threading.Event()  # a response arrived, or the call ended
        self._failure: Exception | None = None
        self._ended = False
        self.received = self.sent = 0
        self._call = stub.Control(self._stream(pb.ControlRequest(agent_id=agent_id)))
        self._reader = threading.Thread(target=self._read, name="recede-control", daemon=True)
        self._reader.start()

    def _stream(self, first: pb.ControlRequest) -> Iterator[pb.ControlRequest]:
        yield first
        while (request := self._requests.get()) is not None:
            yield request

    def _read(self) -> None:
        try:
            for response in self._call:
                newest = (policy_from_message(response.policy), state_from_message(response.state))
                with self._lock:
                    self._newest = newest
                    self.received += 1
                self._arrived.set()
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.CANCELLED or not self._ended:
                self._failure = self._error_of(e.code(), e.details())
        finally:
            self._ended = True
            self._arrived.set()

    def send(self, state: pb.State | None = None, *, time: float | None = None,
             **fields: np.ndarray) -> None:
        """Sends a state (a ``recede.v1.State``, or its fields: ``time``, ``qpos``, ...).

        Never waits. Raises the call's error (``AgentError``) once it has failed.
        """
        self._raise()
        if state is None:
            state = state_fields_message(time, **fields)
        self._requests.put(pb.ControlRequest(state=state))
        self.sent += 1

    def newest(self) -> tuple[PublishedPolicy, State] | None:
        """The newest policy received and the agent's state sent with it (None before the first).

        Never waits. Raises the call's error (``AgentError``) once it has failed.
        """
        self._raise()
        with self._lock:
            return self._newest

    def wait(self, timeout: float) -> tuple[PublishedPolicy, State]:
        """The newest response, waiting up to ``timeout`` s for the first.

        Raises:
            AgentError: the call failed.
            TimeoutError: nothing arrived in time.
        """
        self._arrived.wait(timeout)
        newest = self.newest()
        if newest is None:
            raise TimeoutError(f"Control: no policy within {timeout:g} s")
        return newest

    def _raise(self) -> None:
        if self._failure is not None:
            raise self._failure

    def close(self) -> None:
        """Ends the call: closes the request side, then waits for the server to finish."""
        if self._ended and not self._reader.is_alive():
            return
        self._ended = True
        self._requests.put(None)
        self._reader.join(CLOSE_TIMEOUT_S)
        if self._reader.is_alive():
            self._call.cancel()
            self._reader.join(CLOSE_TIMEOUT_S)

    def __exit__(self, *exc) -> None:
        self.close()
