"""Errors the engine raises for bad requests, one class per kind of failure.

Each maps to one gRPC status code in the server adapter, so the engine stays transport-free:
``InvalidArgumentError`` -> INVALID_ARGUMENT, ``NotFoundError`` -> NOT_FOUND,
``OutOfRangeError`` -> OUT_OF_RANGE, ``FailedPreconditionError`` -> FAILED_PRECONDITION,
``CancelledError`` -> CANCELLED (or DEADLINE_EXCEEDED when its reason is the deadline).
Messages name the field, what was expected and what was received.
"""

from __future__ import annotations

from collections.abc import Iterable

# Characters of a client's text an error message quotes: a name of a megabyte must not make the
# answer too large for gRPC's metadata (it came back as RESOURCE_EXHAUSTED, not NOT_FOUND).
QUOTE_CHARS = 100


def quoted(text: str) -> str:
    """``text`` cut to :data:`QUOTE_CHARS` characters for an error message, saying how much."""
    text = str(text)
    if len(text) <= QUOTE_CHARS:
        return text
    return f"{text[:QUOTE_CHARS]}... ({len(text)} characters)"


class RecedeError(Exception):
    """Base class of the engine's request errors."""


class InvalidArgumentError(RecedeError, ValueError):
    """A value has the wrong size, is not finite, or is malformed."""


class OutOfRangeError(InvalidArgumentError):
    """A value lies outside its declared range."""


class FailedPreconditionError(RecedeError, RuntimeError):
    """The request is valid but cannot run in the current state."""


class CancelledError(RecedeError):
    """Long work (planner iterations, physics steps) stopped before it was done.

    Attributes:
        reason: ``"deadline"`` (the request's deadline passed), ``"cancelled"`` (its client went
            away) or ``"closed"`` (the agent or the server is closing).
        done: how many iterations or steps had finished.
    """

    def __init__(self, reason: str, message: str, done: int = 0):
        self.reason, self.done = reason, done
        super().__init__(message)


class NotFoundError(RecedeError, KeyError):
    """A name (task, planner, cost term, parameter, mode, body) does not exist."""

    def __init__(self, kind: str, name: str, available: Iterable[str]):
        self.kind, self.name, self.available = kind, name, tuple(available)
        super().__init__(
            f"{kind} '{quoted(name)}' not found; available: "
            f"{', '.join(self.available) or '(none)'}"
        )

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])
