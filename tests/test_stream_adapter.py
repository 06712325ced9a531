"""The Zenoh adapter's own logic, in process: what it declares, publishes and accepts.

``test_stream.py`` runs the adapter for real (a server subprocess, Zenoh on loopback). Here the
same :class:`~recede.server.streaming.server.AgentStreams` runs against a recording stand-in for
the Zenoh session, so every branch (watched or not, good and bad input, closing) is checked
exactly and in this process, with the real agent behind it.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest
import zenoh
from conftest import make_task, point_xml, wait_until

from recede.protocol import messages
from recede.protocol.streams import INPUT_STATE, OUTPUT_STREAMS, STREAM_TYPES
from recede.server.engine.agent import Agent
from recede.server.streaming import payloads
from recede.server.streaming.server import AgentStreams
from recede.v1 import agent_pb2 as pb
from recede.v1 import stream_pb2 as spb

KEY = "recede/test/a1"
# A hang guard for the publishing thread (it publishes within milliseconds).
DEADLINE_S = 30.0


class _Matching:
    def __init__(self):
        self.matching = False


class _Publisher:
    """Records what is put, and whether anyone is (said to be) subscribed."""

    def __init__(self, key: str, options: dict):
        self.key, self.options = key, options
        self.matching_status = _Matching()
        self.payloads: list[bytes] = []
        self.undeclared = False
        self.put_event = threading.Condition()

    def put(self, payload: bytes) -> None:
        assert isinstance(payload, bytes)
        with self.put_event:
            self.payloads.append(payload)
            self.put_event.notify_all()

    def undeclare(self) -> None:
        self.undeclared = True

    def wait_for(self, count: int) -> list[bytes]:
        with self.put_event:
            assert self.put_event.wait_for(lambda: len(self.payloads) >= count, DEADLINE_S), (
                f"{self.key}: {len(self.payloads)} of {count} payloads")
            return list(self.payloads)


class _Declared:
    def __init__(self, key: str, callback=None):
        self.key, self.callback, self.undeclared = key, callback, False

    def undeclare(self) -> None:
        self.undeclared = True


class _Liveliness:
    def __init__(self, session):
        self._session = session

    def declare_token(self, key: str) -> _Declared:
        token = _Declared(key)
        self._session.tokens.append(token)
        return token


class _Session:
    """The part of ``zenoh.Session`` the adapter uses, recording every declaration."""

    def __init__(self):
        self.publishers: dict[str, _Publisher] = {}
        self.subscribers: list[_Declared] = []
        self.tokens: list[_Declared] = []

    def declare_publisher(self, key: str, **options) -> _Publisher:
        self.publishers[key] = _Publisher(key, options)
        return self.publishers[key]

    def declare_subscriber(self, key: str, callback) -> _Declared:
        sub = _Declared(key, callback)
        self.subscribers.append(sub)
        return sub

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self)


class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, data: bytes):
        self.payload = _Payload(data)


@pytest.fixture
def streamed():
    session = _Session()
    agent = Agent(make_task(point_xml()), nthread=0)
    streams = AgentStreams(session, KEY, agent)
    yield session, agent, streams
    if not streams._closed:
        streams.close()
    agent.close()


def _pub(session: _Session, name: str) -> _Publisher:
    return session.publishers[f"{KEY}/{name}"]


def _watch(session: _Session, *names: str) -> None:
    for name in names:
        _pub(session, name).matching_status.matching = True


def _push(session: _Session, data: bytes) -> None:
    (sub,) = session.subscribers
    sub.callback(_Sample(data))


def test_declarations(streamed):
    session, agent, streams = streamed
    assert set(session.publishers) == {f"{KEY}/{name}" for name in OUTPUT_STREAMS}
    for name in OUTPUT_STREAMS:
        options = _pub(session, name).options
        assert str(options["encoding"]) == (
            f"application/protobuf;{STREAM_TYPES[name].DESCRIPTOR.full_name}")
        assert options["congestion_control"] == zenoh.CongestionControl.DROP
        fast = name in ("state", "action", "status")
        assert options["express"] is fast, name
        assert options["priority"] == (zenoh.Priority.INTERACTIVE_HIGH if fast
                                       else zenoh.Priority.DATA), name
    assert [s.key for s in session.subscribers] == [f"{KEY}/{INPUT_STATE}"]
    assert [t.key for t in session.tokens] == [KEY]


def test_unwatched_streams_publish_nothing(streamed):
    session, agent, _ = streamed
    agent.set_state(qvel=[0.1, 0.0])
    agent.planner_step()
    agent.step()
    assert all(not p.payloads for p in session.publishers.values())


def test_state_and_action_after_each_state_change(streamed):
    session, agent, _ = streamed
    _watch(session, "state", "action")
    state = agent.set_state(qpos=[0.1, 0.2])
    (payload,) = _pub(session, "state").payloads
    assert payload == messages.state_message(state).SerializeToString()
    (action,) = _pub(session, "action").payloads
    sample = spb.ActionSample.FromString(action)
    assert sample.time == state.time and sample.iteration == 0
    assert sample.sequence == agent.sequence
    np.testing.assert_array_equal(sample.action, agent.get_action())
    # Only the action watched: the state is not built.
    _pub(session, "state").matching_status.matching = False
    agent.step()
    assert len(_pub(session, "state").payloads) == 1 and len(_pub(session, "action").payloads) == 2


def test_iteration_streams(streamed, caplog):
    session, agent, streams = streamed
    assert streams._thread.name == f"recede-publish-{KEY}" and streams._thread.daemon
    _watch(session, "plan", "traces", "costs", "stats", "action")
    stats = agent.planner_step()
    plan = spb.Plan.FromString(_pub(session, "plan").wait_for(1)[0])
    traj = agent.best_trajectory()
    assert plan.iteration == stats.iteration == 1 and plan.total_return == traj.total_return
    np.testing.assert_array_equal(messages.array(plan.actions), traj.actions)
    traces = spb.Traces.FromString(_pub(session, "traces").wait_for(1)[0])
    assert list(traces.names) == ["trace0"] and traces.iteration == 1
    np.testing.assert_array_equal(messages.array(traces.best), traj.traces)
    np.testing.assert_array_equal(messages.array(traces.candidates),
                                  agent.planner.candidate_traces())
    costs = spb.Costs.FromString(_pub(session, "costs").wait_for(1)[0])
    assert list(costs.terms) == ["Position", "Control"] and costs.iteration == 1
    assert costs.total_return == traj.total_return
    np.testing.assert_array_equal(messages.array(costs.term_values), traj.term_values)
    np.testing.assert_array_equal(costs.weights, agent.config.weights)
    got = pb.PlannerStats.FromString(_pub(session, "stats").wait_for(1)[0])
    assert got.iterations == 1 and got.best_return == stats.best_return
    action = spb.ActionSample.FromString(_pub(session, "action").wait_for(1)[0])
    assert action.iteration == 1 and action.time == agent.state.time
    assert action.sequence == agent.sequence
    np.testing.assert_array_equal(action.action, agent.get_action())
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_stats_carry_the_background_rate(streamed):
    session, agent, _ = streamed
    _watch(session, "stats")
    agent.start_planning()
    try:
        payloads = _pub(session, "stats").wait_for(3)
    finally:
        agent.stop_planning()
    # The snapshot is taken right after an iteration ended: the rate counts at least that one.
    assert pb.PlannerStats.FromString(payloads[2]).iterations_per_second >= 1.0


def test_a_publishing_bug_is_logged_and_the_thread_survives(streamed, monkeypatch, caplog):
    session, agent, _ = streamed
    _watch(session, "plan", "stats")
    calls = [0]
    original = payloads.plan_payload

    def broken_once(*args):
        calls[0] += 1
        if calls[0] == 1:
            raise RuntimeError("payload bug")
        return original(*args)

    monkeypatch.setattr(payloads, "plan_payload", broken_once)
    with caplog.at_level(logging.ERROR, logger="recede.server"):
        agent.planner_step()  # its snapshot fails to publish
        # Snapshots are latest-value: the next iteration only after this one was taken.
        wait_until(lambda: calls[0] >= 1, DEADLINE_S, "the failing publish")
        agent.planner_step()
        _pub(session, "plan").wait_for(1)  # the next iteration is published
    assert any(r.getMessage() == f"{KEY}: publishing failed" and r.exc_info
               for r in caplog.records)


def test_iteration_streams_only_when_watched(streamed):
    session, agent, _ = streamed
    _watch(session, "stats")
    agent.planner_step()
    _pub(session, "stats").wait_for(1)
    agent.planner_step()
    _pub(session, "stats").wait_for(2)
    for name in ("plan", "traces", "costs", "action", "state", "status"):
        assert not _pub(session, name).payloads, name


def test_a_pushed_state_is_set(streamed):
    session, agent, _ = streamed
    _push(session, pb.State(time=2.5, qpos=[0.3, -0.1], qvel=[1.0, 2.0]).SerializeToString())
    assert agent.state.time == 2.5
    np.testing.assert_array_equal(agent.state.qpos, [0.3, -0.1])
    np.testing.assert_array_equal(agent.state.qvel, [1.0, 2.0])
    assert not _pub(session, "status").payloads


@pytest.mark.parametrize("data,message", [
    (b"\xff\xff\xff", "payload is not a serialised recede.v1.State"),
    (pb.State(qpos=[1.0, 2.0, 3.0]).SerializeToString(), "qpos: expected 2 values"),
    (pb.State(qvel=[float("nan"), 0.0]).SerializeToString(), "qvel: values must be finite"),
])
def test_bad_input_is_reported_and_the_state_kept(streamed, data, message, caplog):
    session, agent, _ = streamed
    before = agent.state
    with caplog.at_level(logging.WARNING, logger="recede.server"):
        _push(session, data)
    assert agent.state is before
    (payload,) = _pub(session, "status").payloads
    status = spb.Status.FromString(payload)
    assert status.level == spb.Status.ERROR and status.key == f"{KEY}/{INPUT_STATE}"
    assert (status.message.startswith(f"{KEY}/{INPUT_STATE}: rejected: ")
            and message in status.message)
    assert [r.getMessage() for r in caplog.records if r.name == "recede.server"] == [
        status.message]


def test_a_bug_behind_the_input_is_logged_and_survived(streamed, monkeypatch, caplog):
    session, agent, _ = streamed

    def broken(**kwargs):
        raise RuntimeError("set_state bug")

    monkeypatch.setattr(agent, "set_state", broken)
    with caplog.at_level(logging.ERROR, logger="recede.server"):
        _push(session, pb.State(qpos=[0.0, 0.0]).SerializeToString())
    (record,) = [r for r in caplog.records if r.name == "recede.server"]
    assert record.getMessage() == f"{KEY}/{INPUT_STATE} failed" and "set_state bug" in caplog.text
    assert not _pub(session, "status").payloads  # not the client's fault: no status


def test_close_undeclares_everything_and_stops_listening(streamed):
    session, agent, streams = streamed
    _watch(session, *OUTPUT_STREAMS)
    streams.close()
    assert all(p.undeclared for p in session.publishers.values())
    assert all(s.undeclared for s in session.subscribers + session.tokens)
    assert not streams._thread.is_alive()
    agent.set_state(qvel=[0.5, 0.5])
    agent.planner_step()
    assert all(not p.payloads for p in session.publishers.values())
    # Input that was already in flight when closing is ignored.
    before = agent.state
    session.subscribers[0].callback(_Sample(pb.State(qpos=[0.2, 0.2]).SerializeToString()))
    assert agent.state is before


def test_stream_server_in_process():
    # The server's Zenoh side on a real session (loopback, explicit endpoint only).
    from recede.protocol.zenoh_config import free_loopback_port, loopback_config
    from recede.server.streaming.server import StreamServer

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with pytest.raises(ValueError, match="server id: 'bad id' cannot be a Zenoh key chunk"):
        StreamServer(loopback_config(listen=[endpoint]), "bad id")
    server = StreamServer(loopback_config(listen=[endpoint]), "srv")
    agents = [Agent(make_task(point_xml()), nthread=0) for _ in range(2)]
    try:
        assert server.info.server_id == "srv" and endpoint in server.info.settings.listen
        assert server.key("a1") == "recede/srv/a1"
        with pytest.raises(ValueError, match="agent id: 'a/1' cannot be a Zenoh key chunk"):
            server.attach("a/1", agents[0])
        assert server.attach("a1", agents[0]) == "recede/srv/a1"
        assert server.attach("a2", agents[1]) == "recede/srv/a2"
        first = server.streams("a1")
        assert isinstance(first, AgentStreams) and first.key == "recede/srv/a1"
        assert first.agent is agents[0] and server.streams("a2").agent is agents[1]
        assert server.streams("nope") is None
        server.detach("a1")
        assert server.streams("a1") is None and first._closed
        assert first not in agents[0]._listeners
        server.detach("a1")  # not streamed any more: no error
        second = server.streams("a2")
    finally:
        server.close()
        for agent in agents:
            agent.close()
    assert second._closed and server.streams("a2") is None


def test_a_failed_background_iteration_is_said_on_status(streamed, monkeypatch):
    # Background planning that stops on an error says so to the agent's users, once.
    session, agent, _ = streamed

    def broken(state, config):
        raise RuntimeError("residual exploded")

    monkeypatch.setattr(agent.planner, "optimize", broken)
    agent.start_planning()
    (payload,) = _pub(session, "status").wait_for(1)
    wait_until(lambda: not agent.planning, DEADLINE_S, "planning to stop")
    status = spb.Status.FromString(payload)
    assert status.level == spb.Status.ERROR and status.key == KEY
    assert status.message == (f"{KEY}: background planning stopped: "
                              "RuntimeError: residual exploded")
    assert agent.planning_error == "RuntimeError: residual exploded"
    assert len(_pub(session, "status").payloads) == 1
