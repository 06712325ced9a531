"""TLS and bearer tokens on the gRPC server, its Python client and the command line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from pki import make_pki

from recede.client import Agent, AgentError
from recede.client.channel import open_channel, read_token
from recede.server.rpc.auth import (
    InsecureExposureError,
    check_exposure,
    is_loopback,
    load_token,
    server_credentials,
)
from recede.server.tools.cli import main
from recede.server.tools.serve import create_server
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "s3cret-token-for-tests"
# A refused TLS handshake shows as a channel that never becomes ready: wait this long for it.
HANDSHAKE_S = 3.0


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def tls_server(pki):
    server = create_server("127.0.0.1", 0, workers=4, nthread=1, token=TOKEN,
                           tls=server_credentials(pki.server_cert, pki.server_key))
    yield f"localhost:{server.port}"
    server.stop(grace=None)


@pytest.fixture(scope="module")
def mtls_server(pki):
    server = create_server("127.0.0.1", 0, workers=2, nthread=1, token=TOKEN,
                           tls=server_credentials(pki.server_cert, pki.server_key, pki.ca))
    yield f"localhost:{server.port}"
    server.stop(grace=None)


@pytest.fixture(scope="module")
def token_server():
    """Plaintext on loopback, with a token (allowed: nothing leaves the machine)."""
    server = create_server("127.0.0.1", 0, workers=2, nthread=1, token=TOKEN)
    yield f"127.0.0.1:{server.port}"
    server.stop(grace=None)


def _list_tasks(channel: grpc.Channel, metadata=None):
    return agent_pb2_grpc.AgentStub(channel).ListTasks(pb.ListTasksRequest(), timeout=10,
                                                        metadata=metadata)


def test_a_call_without_a_token_is_unauthenticated(tls_server, pki):
    with open_channel(tls_server, root_certificates=pki.ca) as channel:
        with pytest.raises(grpc.RpcError) as e:
            _list_tasks(channel)
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert "authorization: Bearer" in e.value.details()


@pytest.mark.parametrize("header", [f"Bearer {TOKEN}x", "Bearer ", f"Basic {TOKEN}",
                                    f"Bearer {TOKEN[:-1]}"])
def test_a_wrong_token_is_unauthenticated(tls_server, pki, header):
    with open_channel(tls_server, root_certificates=pki.ca) as channel:
        with pytest.raises(grpc.RpcError) as e:
            _list_tasks(channel, metadata=[("authorization", header)])
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_the_client_with_the_wrong_token_gets_agent_error(tls_server, pki):
    with pytest.raises(AgentError) as e:
        Agent("particle", server_address=tls_server, token="nope", root_certificates=pki.ca)
    assert e.value.code == grpc.StatusCode.UNAUTHENTICATED


def test_the_right_token_over_tls_works(tls_server, pki):
    with Agent("particle", server_address=tls_server, token=TOKEN,
               root_certificates=pki.ca.read_bytes()) as agent:
        agent.planner_step()
        assert agent.get_action().shape == (2,)
        assert agent.agent_id in {a.agent_id for a in agent._call(
            "ListAgents", pb.ListAgentsRequest()).agents}


def test_reflection_needs_the_token_too(tls_server, pki):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    request = reflection_pb2.ServerReflectionRequest(list_services="")
    with open_channel(tls_server, root_certificates=pki.ca) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            list(stub.ServerReflectionInfo(iter([request]), timeout=10))
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with open_channel(tls_server, root_certificates=pki.ca, token=TOKEN) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        replies = list(stub.ServerReflectionInfo(iter([request]), timeout=10))
    names = {s.name for s in replies[0].list_services_response.service}
    assert "recede.v1.Agent" in names


def test_health_needs_no_token(tls_server, pki):
    with open_channel(tls_server, root_certificates=pki.ca) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(),
                                                          timeout=10)
    assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_plaintext_to_a_tls_server_never_connects(tls_server):
    with pytest.raises(AgentError) as e:
        Agent("particle", server_address=tls_server, token=TOKEN,
              connect_timeout=HANDSHAKE_S)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE


def test_a_server_certificate_from_another_ca_is_refused(tls_server, tmp_path):
    other = make_pki(tmp_path / "other")
    with pytest.raises(AgentError) as e:
        Agent("particle", server_address=tls_server, token=TOKEN, root_certificates=other.ca,
              connect_timeout=HANDSHAKE_S)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE and "TLS" in e.value.details


def test_mutual_tls_without_a_client_certificate_fails(mtls_server, pki):
    with open_channel(mtls_server, root_certificates=pki.ca, token=TOKEN) as channel:
        with pytest.raises(grpc.RpcError) as e:
            _list_tasks(channel)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    with pytest.raises(AgentError) as e:
        Agent("particle", server_address=mtls_server, token=TOKEN, root_certificates=pki.ca,
              connect_timeout=HANDSHAKE_S)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE


def test_mutual_tls_with_a_client_certificate_works(mtls_server, pki):
    with Agent("particle", server_address=mtls_server, token=TOKEN, root_certificates=pki.ca,
               private_key=pki.client_key, certificate_chain=pki.client_cert) as agent:
        assert agent.get_state().qpos.shape == (2,)


def test_a_token_over_plaintext_loopback_works(token_server):
    with pytest.raises(AgentError) as e:
        Agent("particle", server_address=token_server)
    assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
    with Agent("particle", server_address=token_server, token=TOKEN) as agent:
        assert agent.get_state().qpos.shape == (2,)


# -- the exposure rule -------------------------------------------------------------------------

@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"])
def test_loopback_needs_neither_tls_nor_a_token(host):
    assert is_loopback(host)
    check_exposure(host, tls=False, token=False)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "192.168.1.20", "example.org",
                                  "localhost.example.org"])
@pytest.mark.parametrize(("tls", "token"), [(False, False), (True, False), (False, True)])
def test_beyond_loopback_needs_tls_and_a_token(host, tls, token):
    assert not is_loopback(host)
    with pytest.raises(InsecureExposureError) as e:
        check_exposure(host, tls=tls, token=token)
    assert "--insecure" in str(e.value)
    assert ("--tls-cert" in str(e.value)) != tls and ("--token-file" in str(e.value)) != token
    check_exposure(host, tls=True, token=True)
    check_exposure(host, tls=tls, token=token, insecure=True)


def test_create_server_checks_exposure_before_binding():
    # Checked before any socket opens: nothing binds beyond loopback in this test.
    with pytest.raises(InsecureExposureError):
        create_server("0.0.0.0", 0, token=TOKEN)


def test_serve_beyond_loopback_without_tls_exits_2(capsys, monkeypatch):
    monkeypatch.delenv("RECEDE_TOKEN", raising=False)
    assert main(["serve", "--host", "0.0.0.0", "--port", "0", "--no-zenoh"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("recede: refusing to listen on 0.0.0.0") and "--insecure" in err


# -- tokens and certificates from files ---------------------------------------------------------

def test_tokens_come_from_a_file_or_the_environment(tmp_path):
    path = tmp_path / "token"
    path.write_text(f"  {TOKEN}\n")
    assert load_token(path) == TOKEN == read_token(path)
    assert load_token(environ={"RECEDE_TOKEN": TOKEN}) == TOKEN
    assert load_token(environ={}) is None
    path.write_text("\n")
    with pytest.raises(RuntimeError, match="empty"):
        load_token(path)
    path.write_text("two words\n")
    with pytest.raises(RuntimeError, match="printable ASCII"):
        load_token(path)
    with pytest.raises(RuntimeError, match="cannot read"):
        load_token(tmp_path / "missing")


def test_bad_certificate_files_are_named(pki, tmp_path):
    with pytest.raises(RuntimeError, match="--tls-key .*private key"):
        server_credentials(pki.server_cert, pki.server_cert)
    with pytest.raises(RuntimeError, match="--tls-cert .*cannot read"):
        server_credentials(tmp_path / "none.pem", pki.server_key)


# -- the command line ---------------------------------------------------------------------------

def _recede(*args: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "recede.server.tools.cli", *args],
                          capture_output=True, text=True, timeout=60, env=env)


def test_health_over_tls_from_the_command_line(tls_server, pki):
    ok = _recede("health", tls_server, "--tls-ca", str(pki.ca))
    assert ok.returncode == 0 and "SERVING" in ok.stdout
    plain = _recede("health", tls_server, "--timeout", str(HANDSHAKE_S))
    assert plain.returncode == 2 and "UNAVAILABLE" in plain.stderr


def test_health_with_mutual_tls_from_the_command_line(mtls_server, pki):
    ok = _recede("health", mtls_server, "--tls-ca", str(pki.ca), "--tls-client-cert",
                 str(pki.client_cert), "--tls-client-key", str(pki.client_key))
    assert ok.returncode == 0, ok.stderr
    refused = _recede("health", mtls_server, "--tls-ca", str(pki.ca), "--timeout",
                      str(HANDSHAKE_S))
    assert refused.returncode == 2


def test_demo_against_a_token_server(tls_server, pki, tmp_path):
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    common = ("demo", "particle", "--server", tls_server, "--duration", "0.05",
              "--tls-ca", str(pki.ca))
    ok = _recede(*common, "--token-file", str(token))
    assert ok.returncode in (0, 1), ok.stderr  # ran (0.05 s is too short to reach the goal)
    assert "UNAUTHENTICATED" not in ok.stderr
    refused = _recede(*common, env={k: v for k, v in os.environ.items() if k != "RECEDE_TOKEN"})
    assert refused.returncode == 2 and "UNAUTHENTICATED" in refused.stderr


def test_the_private_server_ignores_the_callers_token_variable(monkeypatch):
    monkeypatch.setenv("RECEDE_TOKEN", "some-other-servers-token")
    with Agent("particle") as agent:
        assert agent.get_state().qpos.shape == (2,)


def test_the_node_example_sends_the_token_over_tls(tls_server, pki):
    example = ROOT / "examples" / "node"
    if shutil.which("node") is None or not (example / "node_modules").is_dir():
        pytest.skip("needs node and `npm ci` in examples/node")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RECEDE_")}
    env["RECEDE_TLS_CA"] = str(pki.ca)
    run = [shutil.which("node"), str(example / "cartpole.js"), tls_server]
    refused = subprocess.run(run, env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 1 and "UNAUTHENTICATED" in refused.stderr
    ok = subprocess.run(run, env={**env, "RECEDE_TOKEN": TOKEN}, capture_output=True, text=True,
                        timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["iterations"] == 5


def test_channels_turn_grpcs_fork_handlers_off_unless_the_user_chose(monkeypatch):
    # With them on, a subprocess forked while a channel is open can die before it executes
    # (grpc/grpc#43055: the remote demo's ffmpeg, 2 runs in 10 under load).
    monkeypatch.delenv("GRPC_ENABLE_FORK_SUPPORT", raising=False)
    open_channel("127.0.0.1:1").close()
    assert os.environ["GRPC_ENABLE_FORK_SUPPORT"] == "false"
    monkeypatch.setenv("GRPC_ENABLE_FORK_SUPPORT", "true")
    open_channel("127.0.0.1:1").close()
    assert os.environ["GRPC_ENABLE_FORK_SUPPORT"] == "true"
