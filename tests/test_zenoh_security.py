"""The shipped secure Zenoh configs (docker/zenoh/secure/): TLS, user/password, access rules.

A router runs in a subprocess from ``router.json5``, the server streams through it as a Zenoh
client from ``server.json5``, and clients follow from ``client.json5``; only the endpoints, the
certificate paths and the passwords are replaced, so the access rules tested are the shipped
ones. Everything stays on 127.0.0.1 with TLS.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import wait_until
from pki import make_pki

from recede.client import Agent
from recede.client.stream import Streams, secure_client_config
from recede.protocol.zenoh_config import free_loopback_port, load_config
from recede.server.tools.serve import create_server

zenoh = pytest.importorskip("zenoh")

CONFIGS = Path(__file__).resolve().parent.parent / "docker" / "zenoh" / "secure"
SERVER_ID = "server"  # the id the shipped access rules name
PASSWORDS = {"recede-server": "server-pw-for-tests", "recede-client": "client-pw-for-tests"}
WAIT_S = 30.0  # a hang guard for awaited samples, not a speed requirement
# How long a sample the rules drop is waited for, after one they let through arrived.
DENIED_WAIT_S = 1.5

ROUTER = """
import json, sys, zenoh
config = zenoh.Config.from_file(sys.argv[1])
for key, value in json.loads(sys.argv[2]).items():
    config.insert_json5(key, json.dumps(value))
session = zenoh.open(config)
print("ready", flush=True)
sys.stdin.read()  # until the test closes our stdin
session.close()
"""


def _set(config, values: dict) -> object:
    for key, value in values.items():
        config.insert_json5(key, json.dumps(value))
    return config


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("zenoh-pki"))


@pytest.fixture(scope="module")
def router(pki, tmp_path_factory):
    users = tmp_path_factory.mktemp("zenoh-users") / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    overrides = {"listen/endpoints": [endpoint],
                 "transport/link/tls/listen_certificate": str(pki.server_cert),
                 "transport/link/tls/listen_private_key": str(pki.server_key),
                 "transport/auth/usrpwd/dictionary_file": str(users)}
    proc = subprocess.Popen(
        [sys.executable, "-c", ROUTER, str(CONFIGS / "router.json5"), json.dumps(overrides)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        pytest.fail(f"the router did not start: {line}{proc.stderr.read()}")
    yield endpoint
    proc.stdin.close()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def server(router, pki):
    config = _set(load_config(CONFIGS / "server.json5"), {
        "connect/endpoints": [router],
        "transport/link/tls/root_ca_certificate": str(pki.ca),
        "transport/auth/usrpwd/password": PASSWORDS["recede-server"]})
    srv = create_server("127.0.0.1", 0, workers=2, nthread=1, zenoh_config=config,
                        server_id=SERVER_ID)
    yield f"127.0.0.1:{srv.port}"
    srv.stop(grace=None)


def _client_config(router: str, pki, **credentials):
    config = _set(load_config(CONFIGS / "client.json5"), {"connect/endpoints": [router]})
    config.insert_json5("transport/auth", json.dumps({"usrpwd": {}}))  # the file's own user off
    return secure_client_config(config, tls_ca=pki.ca, **credentials)


def _streams(router: str, pki, **credentials) -> Streams:
    from recede.protocol.zenoh_config import open_session

    return Streams(session=open_session(_client_config(router, pki, **credentials)),
                   server=SERVER_ID)


def test_a_client_with_credentials_follows_and_feeds_the_server(router, server, pki):
    with Agent("particle", server_address=server) as agent, \
            _streams(router, pki, user="recede-client",
                     password=PASSWORDS["recede-client"]) as streams:
        try:
            stats = streams.subscribe(agent.agent_id, "stats")
            wait_until(lambda: agent.planner_step() and stats.received, WAIT_S,
                       "a stats sample through the router", interval=0.1)
            assert f"recede/{SERVER_ID}/{agent.agent_id}" in streams.agents(timeout=5.0)
            streams.wait_for_input(agent.agent_id, timeout=WAIT_S)
            streams.publish_state(agent.agent_id, time=0.0, qpos=[0.05, -0.07], qvel=[0, 0])
            wait_until(lambda: list(agent.get_state().qpos) == [0.05, -0.07], WAIT_S,
                       "the state sent over Zenoh on the server", interval=0.05)
        finally:
            streams.session.close()


@pytest.mark.parametrize("credentials", [
    {}, {"user": "recede-client", "password": "wrong"}, {"user": "nobody", "password": "x"}])
def test_a_client_without_valid_credentials_is_refused(router, pki, credentials):
    with pytest.raises(RuntimeError, match="cannot open a session"):
        _streams(router, pki, **credentials)


def test_a_plaintext_client_is_refused(router):
    plain = router.replace("tls/", "tcp/")
    config = _set(load_config(CONFIGS / "client.json5"), {
        "connect/endpoints": [plain], "transport/link/protocols": ["tcp"],
        "transport/auth/usrpwd/password": PASSWORDS["recede-client"]})
    from recede.protocol.zenoh_config import open_session

    with pytest.raises(RuntimeError, match="cannot open a session"):
        open_session(config)


def test_clients_cannot_forge_the_servers_streams(router, server, pki):
    client = {"user": "recede-client", "password": PASSWORDS["recede-client"]}
    with Agent("particle", server_address=server) as agent, \
            _streams(router, pki, **client) as viewer, _streams(router, pki, **client) as rogue:
        try:
            plans = []
            viewer.subscribe(agent.agent_id, "plan", callback=lambda item: plans.append(
                item.message))
            key = viewer.key(agent.agent_id, "plan")
            forged = b"\x08\x07"  # a Plan of iteration 7 without knots
            rogue.session.put(key, forged)
            # The server's own plans arrive; the forged one, sent before and after, never does.
            wait_until(lambda: agent.planner_step() and plans, WAIT_S,
                       "the server's plan through the router", interval=0.1)
            rogue.session.put(key, forged)
            time.sleep(DENIED_WAIT_S)
            assert plans and all(plan.times.size > 0 for plan in plans)
        finally:
            viewer.session.close()
            rogue.session.close()


def test_watch_over_tls_with_a_password_file(router, server, pki, tmp_path):
    password = tmp_path / "password"
    password.write_text(PASSWORDS["recede-client"] + "\n")
    with Agent("particle", server_address=server) as agent:
        out = subprocess.run(
            [sys.executable, "-m", "recede.server.tools.cli", "watch", "--connect", router,
             "--tls-ca", str(pki.ca), "--zenoh-user", "recede-client", "--zenoh-password-file",
             str(password), "--server", SERVER_ID, "--duration", "2", "--interval", "1"],
            capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert f"{SERVER_ID}/{agent.agent_id}" in out.stdout
