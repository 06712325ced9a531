"""The stream key scheme and the message type and encoding of every stream.

Key scheme (see ``proto/recede/v1/stream.proto``)::

    recede/<server>/<agent>/{state,action,plan,policy,traces,costs,stats,status}   published
    recede/<server>/<agent>/in/state                                         accepted
    liveliness: recede/<server> and recede/<server>/<agent>
"""

from __future__ import annotations

import re
import socket

from recede.v1 import agent_pb2 as pb
from recede.v1 import stream_pb2 as spb

#: First chunk of every recede key expression.
ROOT = "recede"

#: What the server publishes per agent, in the order ``recede watch`` shows them.
OUTPUT_STREAMS = ("state", "action", "plan", "policy", "traces", "costs", "stats", "status")

#: Where the server accepts a state per agent.
INPUT_STATE = "in/state"

_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")

def check_chunk(what: str, value: str) -> str:
    """Validates one key-expression chunk (a server or agent id).

    Raises:
        ValueError: naming ``what``, if the value is empty or holds ``/ * $ ? #`` or spaces.
    """
    if not _CHUNK.fullmatch(value):
        raise ValueError(
            f"{what}: '{value}' cannot be a Zenoh key chunk; use letters, digits, '_', '.', '-'"
        )
    return value

def default_server_id() -> str:
    """The host name, made a valid key chunk (a server's default id)."""
    name = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname()) or "recede"
    return name

def agent_key(server_id: str, agent_id: str) -> str:
    """``recede/<server>/<agent>``: the prefix of one agent's streams."""
    return f"{ROOT}/{server_id}/{agent_id}"


# Message type of each stream.
STREAM_TYPES = {
    "state": pb.State,
    "action": spb.ActionSample,
    "plan": spb.Plan,
    "policy": pb.Policy,
    "traces": spb.Traces,
    "costs": spb.Costs,
    "stats": pb.PlannerStats,
    "status": spb.Status,
    INPUT_STATE: pb.State,
}


def encoding_of(message_type) -> object:
    """The Zenoh encoding of a message type: ``application/protobuf;recede.v1.<Name>``."""
    import zenoh

    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(message_type.DESCRIPTOR.full_name)


def agent_of(key: str) -> tuple[str, str]:
    """``(server, agent)`` of an agent's key ``recede/<server>/<agent>``.

    The key is an agent's stream key and its liveliness token.

    Raises:
        ValueError: the key is not an agent's.
    """
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != ROOT or not all(parts[1:]):
        raise ValueError(f"'{key}' is not a recede agent key (recede/<server>/<agent>)")
    return parts[1], parts[2]


def stream_of(key: str) -> tuple[str, str, str]:
    """``(server, agent, stream)`` of a key ``recede/<server>/<agent>/<stream>``."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ValueError(f"'{key}' is not a recede stream key")
    return parts[1], parts[2], "/".join(parts[3:])
