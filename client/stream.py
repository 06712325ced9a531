"""Subscribing to what a recede server streams over Zenoh, decoded to numpy.

    with Streams(connect="tcp/127.0.0.1:7447") as streams:
        plans = streams.subscribe("cartpole-1", "plan")        # latest value
        plan = plans.get(timeout=5.0)                           # a Plan: plan.states (T, n)
        policy = streams.subscribe("cartpole-1", "policy").get(timeout=5.0)
        action = policy.action(time, state)                     # as GetAction, no round trip
        for stats in streams.subscribe("cartpole-1", "stats", latest=False):   # every sample
            print(stats.iterations, stats.best_return)

Streams and message types are listed in ``proto/recede/v1/stream.proto``. Each subscription
decodes samples as they arrive (on a Zenoh thread) into the dataclasses below. ``latest=True``
keeps only the newest value (state and plan readers never fall behind); ``latest=False`` queues
up to ``depth`` samples and drops the oldest beyond. A ``callback`` form calls a function with
each decoded message instead (on a Zenoh thread: it must return quickly and not call Zenoh).
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time as _time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recede.protocol.messages import (
    array,
    policy_from_message,
    state_fields_message,
    state_from_message,
    stats_from_message,
)
from recede.protocol.streams import INPUT_STATE, OUTPUT_STREAMS, ROOT, encoding_of, stream_of
from recede.protocol.zenoh_config import client_config, open_session
from recede.v1 import agent_pb2 as pb
from recede.v1 import stream_pb2 as spb


@dataclass(frozen=True)
class ActionSample:
    """``action``: the policy's action for the state at ``time``.

    Attributes:
        time: s, the state's time.
        action: ``(nu,)``.
        sequence: which state change of the agent it answers.
        iteration: the planner iteration whose policy gave it.
    """

    time: float
    action: np.ndarray
    sequence: int
    iteration: int


@dataclass(frozen=True)
class Plan:
    """``plan``: the best trajectory of an iteration.

    Attributes:
        iteration: since the last reset.
        times: ``(T,)`` s.
        states: ``(T, nq + nv + na)``.
        actions: ``(T - 1, nu)``.
        total_return: mean risk-transformed stage cost.
    """

    iteration: int
    times: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    total_return: float

    @property
    def horizon(self) -> float:
        """Time spanned by the plan (s)."""
        return float(self.times[-1] - self.times[0]) if len(self.times) else 0.0


@dataclass(frozen=True)
class Traces:
    """``traces``: trace-sensor paths.

    Attributes:
        iteration: planner iteration.
        names: ``(ntrace,)`` sensor names.
        best: ``(T, ntrace, 3)`` m, along the best trajectory.
        candidates: ``(K, T, ntrace, 3)`` m, along the candidates the iteration rolled out.
    """

    iteration: int
    names: tuple[str, ...]
    best: np.ndarray
    candidates: np.ndarray


@dataclass(frozen=True)
class Costs:
    """``costs``: costs along the plan.

    Attributes:
        iteration: planner iteration.
        terms: ``(M,)`` term names.
        weights: ``(M,)``.
        term_values: ``(T, M)`` unweighted norms.
        stage_costs: ``(T,)`` risk-transformed.
        total_return: mean of ``stage_costs``.
        total: weighted sum of the term values at the current state.
    """

    iteration: int
    terms: tuple[str, ...]
    weights: np.ndarray
    term_values: np.ndarray
    stage_costs: np.ndarray
    total_return: float
    total: float


@dataclass(frozen=True)
class Status:
    """``status``: a message from the server about this agent (e.g. a rejected input).

    Attributes:
        level: ``"INFO"`` or ``"ERROR"``.
        message: what happened, naming the field.
        key: the key expression it is about.
    """

    level: str
    message: str
    key: str


def decode(stream: str, payload: bytes):
    """Decodes one stream's payload into its dataclass.

    Args:
        stream: ``state``, ``action``, ``plan``, ``policy``, ``traces``, ``costs``, ``stats``,
            ``status`` or ``in/state``.
        payload: the sample's bytes.

    Returns:
        The stream's dataclass; for ``policy`` a :class:`recede.client.agent.Policy`, evaluable
        (``action(time, state)``), as ``Agent.get_policy`` returns it.

    Raises:
        KeyError: an unknown stream.
    """
    if stream in ("state", INPUT_STATE):
        return state_from_message(pb.State.FromString(payload))
    if stream == "action":
        m = spb.ActionSample.FromString(payload)
        return ActionSample(m.time, np.asarray(m.action), m.sequence, m.iteration)
    if stream == "plan":
        m = spb.Plan.FromString(payload)
        return Plan(m.iteration, array(m.times), array(m.states), array(m.actions),
                    m.total_return)
    if stream == "policy":
        return policy_from_message(pb.Policy.FromString(payload))
    if stream == "traces":
        m = spb.Traces.FromString(payload)
        return Traces(m.iteration, tuple(m.names), array(m.best), array(m.candidates))
    if stream == "costs":
        m = spb.Costs.FromString(payload)
        return Costs(m.iteration, tuple(m.terms), np.asarray(m.weights), array(m.term_values),
                     array(m.stage_costs), m.total_return, m.total)
    if stream == "stats":
        return stats_from_message(pb.PlannerStats.FromString(payload))
    if stream == "status":
        m = spb.Status.FromString(payload)
        return Status(spb.Status.Level.Name(m.level), m.message, m.key)
    raise KeyError(f"unknown stream '{stream}'; streams: {', '.join(OUTPUT_STREAMS)}")


@dataclass(frozen=True)
class Received:
    """One decoded sample: where it came from and its message."""

    server: str
    agent: str
    stream: str
    message: object
    received: float  # time.perf_counter() on arrival


class Subscription:
    """Decoded samples of one key expression; iterate, ``get`` or pass a callback.

    Args:
        session: an open Zenoh session.
        key: key expression (wildcards allowed).
        latest: keep only the newest sample (else a queue of ``depth``).
        depth: queue length when ``latest`` is False.
        callback: called with each :class:`Received` instead of queueing.
        with_meta: ``get`` and iteration yield :class:`Received` instead of the message.
    """

    def __init__(self, session, key: str, *, latest: bool = True, depth: int = 256,
                 callback: Callable[[Received], None] | None = None, with_meta: bool = False):
        self.key = key
        self._queue: collections.deque = collections.deque(maxlen=1 if latest else depth)
        self._ready = threading.Condition()
        self._callback = callback
        self._with_meta = with_meta
        self.received = 0
        self.errors = 0
        self._closed = False
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            server, agent, stream = stream_of(str(sample.key_expr))
            item = Received(server, agent, stream, decode(stream, sample.payload.to_bytes()),
                            _time.perf_counter())
        except Exception:  # a foreign or malformed sample: count it, keep listening
            self.errors += 1
            return
        self.received += 1
        if self._callback is not None:
            self._callback(item)
            return
        with self._ready:
            self._queue.append(item)
            self._ready.notify_all()

    def get(self, timeout: float | None = None, *, newer_than: float | None = None):
        """The next (or, with ``latest``, the newest) sample; waits up to ``timeout`` s.

        Args:
            timeout: seconds to wait; None waits forever.
            newer_than: only a sample received after this ``time.perf_counter()`` value.

        Raises:
            TimeoutError: nothing arrived in time.
        """
        end = None if timeout is None else _time.perf_counter() + timeout
        with self._ready:
            while True:
                while self._queue:
                    item = self._queue.popleft()
                    if newer_than is None or item.received > newer_than:
                        return item if self._with_meta else item.message
                if self._closed:
                    raise TimeoutError(f"{self.key}: subscription closed")
                left = None if end is None else end - _time.perf_counter()
                if left is not None and left <= 0:
                    raise TimeoutError(f"{self.key}: nothing received in {timeout:g} s")
                self._ready.wait(left)

    def __iter__(self) -> Iterator:
        while True:
            try:
                yield self.get()
            except TimeoutError:
                return

    def close(self) -> None:
        """Stops receiving (iterators end)."""
        if not self._closed:
            self._closed = True
            self._sub.undeclare()
            with self._ready:
                self._ready.notify_all()


class Streams(contextlib.AbstractContextManager):
    """A Zenoh session for following (and feeding) a recede server's agents.

    Args:
        connect: the server's (or a router's) Zenoh endpoint, default ``tcp/127.0.0.1:7447``.
        config_file: a Zenoh JSON5 config instead (e.g. client mode to a router).
        server: the server id (default ``*``: any server).
        session: an already open session to use (not closed by :meth:`close`).
        tls_ca: CA certificates (PEM file) that signed a ``tls/`` endpoint's certificate.
        user: the Zenoh user name, for a router that authenticates users (``usrpwd``).
        password: that user's password.
    """

    def __init__(self, connect: str | None = None, *, config_file: str | Path | None = None,
                 server: str = "*", session=None, tls_ca: str | Path | None = None,
                 user: str | None = None, password: str | None = None):
        self._own = session is None
        if session is None:
            config = client_config(connect, config_file)
            secure_client_config(config, tls_ca=tls_ca, user=user, password=password)
            session = open_session(config)
        self.session = session
        self.server = server
        self._subscriptions: list[Subscription] = []
        self._publishers: dict[str, object] = {}

    def key(self, agent: str, stream: str) -> str:
        """The key expression of an agent's stream (``*`` wildcards allowed)."""
        if stream not in OUTPUT_STREAMS and stream not in (INPUT_STATE, "*", "**"):
            raise KeyError(f"unknown stream '{stream}'; streams: {', '.join(OUTPUT_STREAMS)}")
        return f"{ROOT}/{self.server}/{agent}/{stream}"

    def subscribe(self, agent: str, stream: str, *, latest: bool | None = None,
                  depth: int = 256, callback: Callable | None = None,
                  with_meta: bool = False) -> Subscription:
        """Subscribes to one agent's stream (or ``agent="*"`` for all).

        Args:
            agent: agent id, or ``*``.
            stream: see ``OUTPUT_STREAMS``; ``*`` for all of them.
            latest: keep only the newest sample; default True for state, plan and policy, else
                False.
            depth: queue length when not ``latest``.
            callback: called with each :class:`Received` (on a Zenoh thread) instead of queueing.
            with_meta: yield :class:`Received` (with stream and agent) instead of messages.
        """
        if latest is None:
            latest = stream in ("state", "plan", "policy")
        sub = Subscription(self.session, self.key(agent, stream), latest=latest, depth=depth,
                           callback=callback, with_meta=with_meta)
        self._subscriptions.append(sub)
        return sub

    def publish_state(self, agent: str, state: pb.State | bytes | None = None, **fields) -> None:
        """Pushes a state to ``recede/<server>/<agent>/in/state`` (as SetState).

        Args:
            agent: agent id (the server id must not be ``*``).
            state: a ``recede.v1.State`` (or its bytes); or None to build one from ``fields``.
            **fields: with ``state`` None, the state's fields (``time``, ``qpos``, ``qvel``, ...;
                arrays are flattened).
        """
        if state is None:
            state = state_fields_message(**fields)
        self._input(agent).put(state if isinstance(state, bytes) else state.SerializeToString())

    def _input(self, agent: str):
        import zenoh

        publisher = self._publishers.get(agent)
        if publisher is None:
            if "*" in self.server or "*" in agent:
                raise ValueError("publishing a state needs exact server and agent ids, "
                                 f"got server '{self.server}', agent '{agent}'")
            publisher = self.session.declare_publisher(
                self.key(agent, INPUT_STATE), encoding=encoding_of(pb.State),
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
            self._publishers[agent] = publisher
        return publisher

    def wait_for_input(self, agent: str, timeout: float = 5.0) -> None:
        """Waits until the agent's state input is reachable (a state put before is lost).

        Raises:
            TimeoutError: the server's input subscriber did not appear in time.
        """
        publisher = self._input(agent)
        end = _time.perf_counter() + timeout
        while not publisher.matching_status.matching:
            if _time.perf_counter() > end:
                raise TimeoutError(f"{publisher.key_expr}: no server subscribed within "
                                   f"{timeout:g} s (wrong endpoint, server id or agent id?)")
            _time.sleep(0.005)

    def agents(self, timeout: float = 1.0) -> list[str]:
        """Agent keys ``recede/<server>/<agent>`` alive now (by liveliness)."""
        replies = self.session.liveliness().get(f"{ROOT}/{self.server}/*", timeout=timeout)
        out = []
        for reply in replies:
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr))
        return sorted(out)

    def close(self) -> None:
        """Closes subscriptions, publishers and (if it opened it) the session."""
        for sub in self._subscriptions:
            sub.close()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._subscriptions, self._publishers = [], {}
        if self._own:
            self.session.close()

    def __exit__(self, *exc) -> None:
        self.close()


def secure_client_config(config, *, tls_ca: str | Path | None = None, user: str | None = None,
                         password: str | None = None):
    """Adds a TLS root CA and Zenoh user credentials to a ``zenoh.Config`` (in place).

    Args:
        config: the config (``recede.protocol.zenoh_config.client_config``'s).
        tls_ca: CA certificates (PEM file) to trust for ``tls/`` endpoints.
        user: user name for a router's ``usrpwd`` authentication (with ``password``).
        password: its password.

    Returns:
        ``config``.

    Raises:
        ValueError: ``user`` without ``password`` or the other way round, or no such CA file.
    """
    import json

    if (user is None) != (password is None):
        raise ValueError("Zenoh credentials need both a user and a password")
    if tls_ca is not None:
        if not Path(tls_ca).is_file():
            raise ValueError(f"--tls-ca: no such file: {tls_ca}")
        config.insert_json5("transport/link/tls/root_ca_certificate",
                            json.dumps(str(Path(tls_ca).resolve())))
    if user is not None:
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return config
