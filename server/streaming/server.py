"""The Zenoh adapter: streams every agent's state, action, plan, policy, traces, costs and stats.

Thin by design, like the gRPC servicer: an :class:`AgentStreams` is an
:class:`~recede.server.engine.agent.AgentListener` on one agent. After each state change it
publishes the state and the action for it; after each planner iteration the plan, the policy
(everything GetAction evaluates, with the iteration that published it and when, so a plant can
evaluate it itself), traces, costs, stats and the action. Every payload is a ``recede.v1``
protobuf message (``stream.proto``) with the encoding ``application/protobuf;<message name>``.
A stream is serialised only while a subscriber matches it (a publisher's matching status is a
sub-microsecond check), so unwatched streams cost nothing.

States pushed on ``recede/<server>/<agent>/in/state`` are set like ``SetState``; a payload that
does not decode, or whose arrays have the wrong size or non-finite values, is logged and reported
on the agent's ``status`` key, and the agent keeps its last good state.

Publishers use ``CongestionControl.DROP``: a slow subscriber loses samples (every stream is
latest-value) but never stalls a planner.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from recede.protocol import messages
from recede.protocol.streams import (
    INPUT_STATE,
    OUTPUT_STREAMS,
    ROOT,
    STREAM_TYPES,
    agent_key,
    check_chunk,
    encoding_of,
)
from recede.protocol.zenoh_config import SessionSettings, open_session, read_back
from recede.server.engine.agent import Agent
from recede.server.engine.errors import RecedeError
from recede.server.engine.planners import IterationStats
from recede.server.engine.state import State
from recede.server.streaming import payloads
from recede.v1 import agent_pb2 as pb
from recede.v1 import stream_pb2 as spb

log = logging.getLogger("recede.server")

# Streams published after a planner iteration (by the publishing thread).
_ITERATION_STREAMS = ("plan", "policy", "traces", "costs", "stats", "action")


@dataclass(frozen=True)
class _Snapshot:
    """What one iteration published, for the publishing thread."""

    watched: set
    stats: IterationStats
    trajectory: object  # Trajectory | None (immutable)
    candidates: object  # (K, T, ntrace, 3) copy, or None when traces are unwatched
    weights: object
    rate: float
    policy: object = None  # the StampedPolicy when the policy stream is watched


class AgentStreams:
    """One agent's publishers, its state input and its liveliness token.

    Args:
        session: an open Zenoh session.
        key: the agent's key prefix ``recede/<server>/<agent>``.
        agent: the agent to stream.
    """

    def __init__(self, session, key: str, agent: Agent):
        import zenoh

        self.key, self.agent = key, agent
        spec = agent.task.spec
        self._terms = list(spec.term_names)
        self._trace_names = [t.name for t in spec.traces]
        self._pub = {}
        for name in OUTPUT_STREAMS:
            fast = name in ("state", "action", "status")
            self._pub[name] = session.declare_publisher(
                f"{key}/{name}",
                encoding=encoding_of(STREAM_TYPES[name]),
                congestion_control=zenoh.CongestionControl.DROP,
                # State and action carry the control loop: unbatched, ahead of the bulk streams.
                priority=zenoh.Priority.INTERACTIVE_HIGH if fast else zenoh.Priority.DATA,
                express=fast,
            )
        self._closed = False
        self._unsendable = False  # a policy without a message was reported
        self._pending: _Snapshot | None = None
        self._wake = threading.Condition()
        self._thread = threading.Thread(target=self._publish_loop, name=f"recede-publish-{key}",
                                        daemon=True)
        self._thread.start()
        self._input = session.declare_subscriber(f"{key}/{INPUT_STATE}", self._on_input)
        self._token = session.liveliness().declare_token(key)
        agent.add_listener(self)

    def _watched(self, name: str) -> bool:
        return self._pub[name].matching_status.matching

    # -- AgentListener ----------------------------------------------------------------------------

    def on_state(self, agent: Agent, state: State, sequence: int) -> None:
        """Publishes the new state and the action for it, each only if watched."""
        if self._watched("state"):
            self._pub["state"].put(messages.state_message(state).SerializeToString())
        if self._watched("action"):
            self._put_action(state, sequence)

    def on_planning_failed(self, agent: Agent, error: str) -> None:
        """Says on the ``status`` stream that background planning stopped, and why."""
        text = f"{self.key}: background planning stopped: {error}"
        self._pub["status"].put(spb.Status(level=spb.Status.ERROR, message=text,
                                           key=self.key).SerializeToString())

    def on_iteration(self, agent: Agent, stats: IterationStats) -> None:
        """Hands a snapshot of the iteration's watched streams to the publishing thread."""
        # On the planning thread: only take a snapshot (the candidates' buffers are reused by
        # the next iteration) and hand it to the publishing thread, which serialises and puts
        # while the next iteration's rollouts run (they release the GIL).
        watched = {name for name in _ITERATION_STREAMS if self._watched(name)}
        if not watched:
            return
        candidates = agent.candidate_traces() if "traces" in watched else None
        snapshot = _Snapshot(watched, stats, agent.best_trajectory(), candidates,
                             agent.config.weights, agent.iterations_per_second,
                             agent.stamped_policy() if "policy" in watched else None)
        with self._wake:
            self._pending = snapshot  # latest value: a slower publisher skips iterations
            self._wake.notify()

    def _publish_loop(self) -> None:
        while True:
            with self._wake:
                while self._pending is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                snapshot, self._pending = self._pending, None
            try:
                self._publish(snapshot)
            except Exception:  # a bug: keep the server running
                log.exception("%s: publishing failed", self.key)

    def _publish(self, snap: _Snapshot) -> None:
        traj, iteration, pub = snap.trajectory, snap.stats.iteration, self._pub
        if snap.policy is not None:
            try:
                pub["policy"].put(payloads.policy_payload(snap.policy))
            except NotImplementedError as e:  # a plugin planner's own kind of policy
                if not self._unsendable:
                    self._unsendable = True
                    log.warning("%s/policy: not streamed: %s", self.key, e)
        if traj is not None:
            if "plan" in snap.watched:
                pub["plan"].put(payloads.plan_payload(traj, iteration))
            if "traces" in snap.watched:
                pub["traces"].put(payloads.traces_payload(self._trace_names, traj.traces,
                                                      snap.candidates, iteration))
            if "costs" in snap.watched:
                pub["costs"].put(payloads.costs_payload(self._terms, snap.weights, traj, iteration))
        if "stats" in snap.watched:
            pub["stats"].put(messages.stats_message(snap.stats, snap.rate).SerializeToString())
        if "action" in snap.watched:
            # The new policy's action for the latest state.
            self._put_action(*self.agent.versioned_state)

    def _put_action(self, state: State, sequence: int) -> None:
        action = self.agent.get_action()
        stats = self.agent.stats
        self._pub["action"].put(payloads.action_payload(
            state.time, action, sequence, stats.iteration if stats is not None else 0))

    # -- input ------------------------------------------------------------------------------------

    def _on_input(self, sample) -> None:
        """A state pushed on ``in/state`` (runs on a Zenoh thread)."""
        if self._closed:
            return
        try:
            try:
                message = pb.State.FromString(sample.payload.to_bytes())
            except Exception as e:  # protobuf's DecodeError
                raise RecedeError(f"payload is not a serialised recede.v1.State ({e})") from None
            self.agent.set_state(**messages.state_fields(message))
        except RecedeError as e:
            text = f"{self.key}/{INPUT_STATE}: rejected: {e}"
            log.warning("%s", text)
            self._pub["status"].put(spb.Status(level=spb.Status.ERROR, message=text,
                                               key=f"{self.key}/{INPUT_STATE}").SerializeToString())
        except Exception:  # a bug: keep serving
            log.exception("%s/%s failed", self.key, INPUT_STATE)

    def close(self) -> None:
        """Stops streaming: removes the listener, undeclares everything (the token vanishes)."""
        self.agent.remove_listener(self)
        with self._wake:
            self._closed = True
            self._wake.notify()
        self._thread.join()
        self._input.undeclare()
        for publisher in self._pub.values():
            publisher.undeclare()
        self._token.undeclare()


@dataclass(frozen=True)
class StreamInfo:
    """Where a server streams: its id and the session's effective settings."""

    server_id: str
    settings: SessionSettings


class StreamServer:
    """The server's Zenoh side: one session, the server's token, streams per agent.

    Args:
        config: a ``zenoh.Config`` (see :mod:`recede.protocol.zenoh_config`).
        server_id: the ``<server>`` chunk of every key.

    Raises:
        RuntimeError: the session cannot open (endpoint in use, bad config).
        ValueError: ``server_id`` is not a valid key chunk.
    """

    def __init__(self, config, server_id: str):
        self.server_id = check_chunk("server id", server_id)
        self.info = StreamInfo(server_id, read_back(config))
        self.session = open_session(config)
        self._token = self.session.liveliness().declare_token(f"{ROOT}/{server_id}")
        self._agents: dict[str, AgentStreams] = {}
        self._lock = threading.Lock()

    def key(self, agent_id: str) -> str:
        """The key prefix of an agent's streams."""
        return agent_key(self.server_id, agent_id)

    def attach(self, agent_id: str, agent: Agent) -> str:
        """Starts streaming an agent; returns its key prefix."""
        key = self.key(check_chunk("agent id", agent_id))
        streams = AgentStreams(self.session, key, agent)
        with self._lock:
            self._agents[agent_id] = streams
        return key

    def detach(self, agent_id: str) -> None:
        """Stops streaming an agent (no error if it was not streamed)."""
        with self._lock:
            streams = self._agents.pop(agent_id, None)
        if streams is not None:
            streams.close()

    def streams(self, agent_id: str) -> AgentStreams | None:
        """An agent's streams, if attached."""
        with self._lock:
            return self._agents.get(agent_id)

    def close(self) -> None:
        """Detaches every agent, withdraws the server's token and closes the session."""
        with self._lock:
            ids = list(self._agents)
        for agent_id in ids:
            self.detach(agent_id)
        self._token.undeclare()
        self.session.close()
