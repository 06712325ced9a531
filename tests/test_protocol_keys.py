"""The shared key and endpoint helpers of recede.protocol: one parser for every caller."""

from __future__ import annotations

import pytest

from recede.protocol.streams import agent_key, agent_of, stream_of
from recede.protocol.zenoh_config import reachable_endpoint


def test_an_agent_key_parses_back_to_its_server_and_agent():
    assert agent_of(agent_key("lab-1", "cartpole-ab12")) == ("lab-1", "cartpole-ab12")
    assert stream_of(agent_key("lab-1", "a") + "/in/state") == ("lab-1", "a", "in/state")


@pytest.mark.parametrize("key", ["recede/lab-1", "recede/lab-1/a/state", "other/lab-1/a",
                                 "recede//a", ""])
def test_what_is_not_an_agent_key_is_refused_by_name(key):
    with pytest.raises(ValueError, match="not a recede agent key"):
        agent_of(key)


@pytest.mark.parametrize(("listen", "grpc", "expected"), [
    ("tcp/0.0.0.0:7447", "10.1.2.3:50051", "tcp/10.1.2.3:7447"),
    ("tcp/[::]:7447", "[::1]:50051", "tcp/[::1]:7447"),
    ("tcp/127.0.0.1:7447", "localhost:50051", "tcp/127.0.0.1:7447"),  # explicit: kept
])
def test_a_wildcard_listener_is_reached_where_grpc_was(listen, grpc, expected):
    assert reachable_endpoint(listen, grpc) == expected
