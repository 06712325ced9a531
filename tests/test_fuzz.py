"""Fuzzing every RPC of a real server (issue 13): random field values and random client models.

Requests are drawn from each method's protobuf descriptor: every field may be set, numbers lean
to the edges (NaN, infinities, 1e308, huge integers), names are known ones or junk, arrays have
random lengths, and client models are MJCF templates with random sizes or damaged compiled
models. Whatever arrives, the server must answer with a precise status (never INTERNAL or
UNKNOWN), end within a second of the call's deadline, stay alive and keep its memory bounded.

CI runs ``FUZZ_EXAMPLES`` requests (about a minute on 2 cores). Off CI, the same at 10,000:
``RECEDE_FUZZ_EXAMPLES=10000 RECEDE_FUZZ_REPORT=benchmarks/results/fuzz.json python -m pytest
tests/test_fuzz.py`` writes the figures (codes, latency, memory) to the report.
"""

from __future__ import annotations

import collections
import json
import os
import time
from pathlib import Path

import grpc
import mujoco
import numpy as np
import pytest
from google.protobuf.descriptor import FieldDescriptor
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recede.client import start_server
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

FUZZ_EXAMPLES = int(os.environ.get("RECEDE_FUZZ_EXAMPLES", "400"))
CALL_TIMEOUT = 5.0  # each fuzzed call's deadline (s)
LATE_S = 1.0  # how long after its deadline a call may end
RSS_LIMIT_MB = 1500.0  # the server's resident memory at any point of the run
KEEP_AGENTS = 2  # agents kept alive for the requests to aim at
MAX_AGENTS = 6

SERVICE = pb.DESCRIPTOR.services_by_name["Agent"]
METHODS = sorted(m.name for m in SERVICE.methods)

_EDGE_FLOATS = [0.0, -0.0, 1e-300, 5e-324, 1e13, 1e17, -1e300, 1.7976931348623157e308,
                float("inf"), float("-inf"), float("nan"), 1e9, -1e9, 0.01, 1.0]
_EDGE_INTS = [0, 1, 2, 3, 511, 512, 4096, 10_000, 10_001, 1_000_000, 2**31 - 1, 2**32 - 1,
              2**63 - 1]
_NAMES = ["cartpole", "particle", "Vertical", "Control", "Goal", "default_mode", "sampling",
          "gradient", "ilqg", "sampling_trajectories", "sampling_spline_points",
          "agent_horizon", "agent_timestep", "ilqg_num_rollouts", "ilqg_fd_epsilon",
          "task_risk", "cart", "nope", ""]

# Small client models with random sizes: the knobs that made ~1 KB of MJCF cost gigabytes.
_TEMPLATES = [
    '<mujoco><size nuserdata="{n}"/><worldbody><body><joint/><geom size="0.1"/></body>'
    "</worldbody></mujoco>",
    '<mujoco><asset><texture name="t" builtin="checker" width="{n}" height="{m}"/></asset>'
    "<worldbody/></mujoco>",
    '<mujoco><asset><hfield name="h" nrow="{n}" ncol="{m}" size="1 1 1 1"/></asset>'
    "<worldbody/></mujoco>",
    '<mujoco><size nkey="{n}"/><worldbody/></mujoco>',
    '<mujoco><option timestep="{x}" integrator="{n}"/><worldbody><body><joint/>'
    '<geom size="{y}"/></body></worldbody></mujoco>',
    '<mujoco><asset><texture type="cube" fileright="{s}"/></asset><worldbody/></mujoco>',
    '<mujoco><include file="{s}"/></mujoco>',
    '<mujoco><worldbody><body name="{s}"><joint/><geom size="0.1"/></body></worldbody>'
    '<sensor><user name="c" dim="1" user="0 {x} 0 1"/></sensor></mujoco>',
]


def _cartpole_mjb() -> bytes:
    from recede.server.engine.registry import load_task

    model = load_task("cartpole").model
    buffer = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


@st.composite
def _damaged(draw, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 8))):
        i = draw(st.integers(0, len(out) - 1))
        out[i] = draw(st.integers(0, 255))
    return bytes(out[: draw(st.integers(0, len(out)))])


def _floats():
    return st.one_of(st.sampled_from(_EDGE_FLOATS), st.floats(allow_nan=True,
                                                              allow_infinity=True))


def _ints(field: FieldDescriptor):
    unsigned = field.type in (FieldDescriptor.TYPE_UINT32, FieldDescriptor.TYPE_UINT64,
                              FieldDescriptor.TYPE_FIXED32, FieldDescriptor.TYPE_FIXED64)
    bits = 64 if field.type in (FieldDescriptor.TYPE_INT64, FieldDescriptor.TYPE_UINT64,
                                FieldDescriptor.TYPE_SINT64, FieldDescriptor.TYPE_FIXED64,
                                FieldDescriptor.TYPE_SFIXED64) else 32
    lo, hi = (0, 2**bits - 1) if unsigned else (-(2**(bits - 1)), 2**(bits - 1) - 1)
    edges = [v for v in _EDGE_INTS + [-1, lo, hi] if lo <= v <= hi]
    return st.one_of(st.sampled_from(edges), st.integers(lo, hi))


def _text(ids: list[str]):
    return st.one_of(st.sampled_from(_NAMES), st.text(max_size=40), st.just("x" * 100_000))


def _scalar(field: FieldDescriptor, ids: list[str], mjb: bytes):
    t = field.type
    if t in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
        return _floats()
    if t == FieldDescriptor.TYPE_BOOL:
        return st.booleans()
    if t == FieldDescriptor.TYPE_ENUM:
        return st.sampled_from([v.number for v in field.enum_type.values])
    if t == FieldDescriptor.TYPE_STRING:
        if field.name == "xml":
            return st.one_of(
                st.builds(lambda tpl, n, m, x, y, s: tpl.format(n=n, m=m, x=x, y=y, s=s),
                          st.sampled_from(_TEMPLATES), st.sampled_from([1, 4, 100, 20000,
                                                                        100_000_000, -5]),
                          st.sampled_from([1, 8, 20000]), _floats(), _floats(),
                          st.sampled_from(["/etc/passwd", "x.png", "\u00ff\u4e00", "a" * 300])),
                st.text(max_size=200))
        if field.name == "agent_id":
            # Mostly a live agent (read when drawn: the env replaces closed ones), else junk.
            return st.integers(0, 9).flatmap(
                lambda k: st.just(ids[k % KEEP_AGENTS]) if k < 8 else _text(ids))
        if field.name == "task_id":  # mostly a real (small) task, so the model and settings count
            return st.integers(0, 9).flatmap(
                lambda k: st.sampled_from(["cartpole", "particle"]) if k < 8 else _text(ids))
        return _text(ids)
    if t == FieldDescriptor.TYPE_BYTES:
        return st.one_of(st.binary(max_size=300), _damaged(mjb), st.just(mjb))
    return _ints(field)


def _is_map(field: FieldDescriptor) -> bool:
    return (field.type == FieldDescriptor.TYPE_MESSAGE
            and field.message_type.GetOptions().map_entry)


def _message(descriptor, ids: list[str], mjb: bytes, depth: int = 0):
    """A strategy for messages of ``descriptor``: any subset of fields, each drawn at random."""
    cls = _message_class(descriptor)
    if depth > 3:
        return st.builds(cls)
    options, required = {}, {}
    for field in descriptor.fields:
        if field.name in ("agent_id", "task_id"):  # requests name one: always set it
            required[field.name] = _scalar(field, ids, mjb)
            continue
        if _is_map(field):
            key_field = field.message_type.fields_by_name["key"]
            value_field = field.message_type.fields_by_name["value"]
            value = (_message(value_field.message_type, ids, mjb, depth + 1)
                     if value_field.type == FieldDescriptor.TYPE_MESSAGE
                     else _scalar(value_field, ids, mjb))
            options[field.name] = st.dictionaries(_scalar(key_field, ids, mjb), value,
                                                  max_size=4)
        elif field.type == FieldDescriptor.TYPE_MESSAGE:
            one = _message(field.message_type, ids, mjb, depth + 1)
            options[field.name] = (st.lists(one, max_size=3)
                                   if field.is_repeated else one)
        elif field.is_repeated:
            options[field.name] = st.lists(_scalar(field, ids, mjb), max_size=9)
        else:
            options[field.name] = _scalar(field, ids, mjb)
    return st.fixed_dictionaries(required, optional=options).map(lambda kw: _build(cls, kw))


def _message_class(descriptor):
    from google.protobuf import message_factory

    return message_factory.GetMessageClass(descriptor)


def _build(cls, values: dict):
    message = cls()
    for name, value in values.items():
        field = cls.DESCRIPTOR.fields_by_name[name]
        target = getattr(message, name)
        if _is_map(field):
            for k, v in value.items():
                if field.message_type.fields_by_name["value"].type == FieldDescriptor.TYPE_MESSAGE:
                    target[k].CopyFrom(v)
                else:
                    target[k] = v
        elif field.is_repeated:
            target.extend(value)
        elif field.type == FieldDescriptor.TYPE_MESSAGE:
            target.CopyFrom(value)
        else:
            setattr(message, name, value)
    return message


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class _Env:
    def __init__(self):
        self.process, address = start_server("--no-zenoh", "--max-agents", str(MAX_AGENTS))
        self.channel = grpc.insecure_channel(address)
        self.stub = agent_pb2_grpc.AgentStub(self.channel)
        self.ids: list[str] = []
        self.codes: collections.Counter[str] = collections.Counter()
        self.seconds: list[float] = []
        self.rss_max = 0.0
        self.mjb = _cartpole_mjb()
        self.refill()

    def refill(self) -> None:
        """Keeps KEEP_AGENTS agents to aim at, and room to create more."""
        listed = [a.agent_id for a in self.stub.ListAgents(pb.ListAgentsRequest(),
                                                           timeout=30).agents]
        for extra in listed[KEEP_AGENTS:]:
            self.stub.CloseAgent(pb.CloseAgentRequest(agent_id=extra), timeout=30)
        listed = listed[:KEEP_AGENTS]
        while len(listed) < KEEP_AGENTS:
            task = ("cartpole", "particle")[len(listed) % 2]
            listed.append(self.stub.CreateAgent(pb.CreateAgentRequest(task_id=task),
                                                timeout=30).agent_id)
        self.ids[:] = listed

    def close(self) -> None:
        self.channel.close()
        self.process.terminate()
        self.process.wait(timeout=10)


@pytest.fixture(scope="module")
def env():
    e = _Env()
    yield e
    report = os.environ.get("RECEDE_FUZZ_REPORT")
    if report and e.seconds:
        ordered = sorted(e.seconds)
        Path(report).parent.mkdir(parents=True, exist_ok=True)
        Path(report).write_text(json.dumps({
            "requests": len(ordered), "codes": dict(e.codes),
            "p50_ms": 1e3 * ordered[len(ordered) // 2],
            "p99_ms": 1e3 * ordered[int(0.99 * (len(ordered) - 1))],
            "max_ms": 1e3 * ordered[-1], "rss_max_mb": e.rss_max,
            "date": time.strftime("%Y-%m-%d"),
        }, indent=2) + "\n")
    e.close()


def test_every_rpc_answers_random_requests_precisely(env):
    # One strategy per method, built once; agent ids are read from the env when drawn.
    strategies = {
        name: _message(SERVICE.methods_by_name[name].input_type, env.ids, env.mjb)
        for name in METHODS}

    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def one_request(data):
        method = data.draw(st.sampled_from(METHODS), label="method")
        request = data.draw(strategies[method], label="request")
        t0 = time.monotonic()
        try:
            if SERVICE.methods_by_name[method].client_streaming:  # Control: the request, then end
                list(getattr(env.stub, method)(iter([request]), timeout=CALL_TIMEOUT))
            else:
                getattr(env.stub, method)(request, timeout=CALL_TIMEOUT)
            code = "OK"
        except grpc.RpcError as e:
            code = e.code().name
            assert e.code() not in (grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN), (
                method, str(request)[:2000], e.details())
        took = time.monotonic() - t0
        env.codes[code] += 1
        env.seconds.append(took)
        assert took <= CALL_TIMEOUT + LATE_S, (method, str(request)[:2000], took)
        assert env.process.poll() is None, "the server died"
        env.rss_max = max(env.rss_max, _rss_mb(env.process.pid))
        assert env.rss_max < RSS_LIMIT_MB, f"server holds {env.rss_max:.0f} MB"
        env.refill()

    one_request()
    # Still serving, and every kind of answer came up (the fuzzing reached past the checks).
    env.refill()
    env.stub.PlannerStep(pb.PlannerStepRequest(agent_id=env.ids[0]), timeout=30)
    assert env.codes["OK"] > 0 and env.codes["INVALID_ARGUMENT"] > 0, env.codes
