"""Errors the engine raises for bad requests, one class per kind of failure.

Each maps to one gRPC status code in the server adapter, so the engine stays transport-free:
``InvalidArgumentError`` -> INVALID_ARGUMENT, ``NotFoundError`` -> NOT_FOUND,
``OutOfRangeError`` -> OUT_OF_RANGE, ``FailedPreconditionError`` -> FAILED_PRECONDITION.
Messages name the field, what was expected and what was received.
"""

from __future__ import annotations

from collections.abc import Iterable


class RecedeError(Exception):
    """Base class of the engine's request errors."""


class InvalidArgumentError(RecedeError, ValueError):
    """A value has the wrong size, is not finite, or is malformed."""


class OutOfRangeError(InvalidArgumentError):
    """A value lies outside its declared range."""


class FailedPreconditionError(RecedeError, RuntimeError):
    """The request is valid but cannot run in the current state."""


class NotFoundError(RecedeError, KeyError):
    """A name (task, planner, cost term, parameter, mode, body) does not exist."""

    def __init__(self, kind: str, name: str, available: Iterable[str]):
        self.kind, self.name, self.available = kind, name, tuple(available)
        super().__init__(
            f"{kind} '{name}' not found; available: {', '.join(self.available) or '(none)'}"
        )

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])
