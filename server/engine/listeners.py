"""Listeners of an agent: who hears of its state changes and planner iterations."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from recede.server.engine.agent import Agent
    from recede.server.engine.planners import IterationStats
    from recede.server.engine.state import State

log = logging.getLogger("recede.server")


class AgentListener(Protocol):
    """Hears of an agent's state changes and planner iterations (e.g. to stream them).

    Both calls run on the thread that caused the event while the agent holds the matching lock,
    so they arrive in order and see a consistent agent; they must return quickly and must not
    change the agent. An exception is logged and does not reach the agent's caller.
    """

    def on_state(self, agent: Agent, state: State, sequence: int) -> None:
        """After ``state`` became the agent's state (``sequence`` counts state changes)."""

    def on_iteration(self, agent: Agent, stats: IterationStats) -> None:
        """After a planner iteration published its policy (candidate traces are still valid)."""

    def on_planning_failed(self, agent: Agent, error: str) -> None:
        """After a background iteration raised ``error`` (type and message): planning stops.

        Optional: a listener without this method is not told.
        """


class Listeners:
    """An agent's listeners.

    They are an immutable tuple swapped whole, so a notification in progress iterates a
    consistent set while listeners are added or removed.
    """

    def __init__(self) -> None:
        self.all: tuple[AgentListener, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.all)

    def __iter__(self) -> Iterator[AgentListener]:
        return iter(self.all)

    def __contains__(self, listener: object) -> bool:
        return any(x is listener for x in self.all)

    def add(self, listener: AgentListener) -> None:
        """Adds a listener (the caller holds the agent's locks)."""
        self.all = self.all + (listener,)

    def remove(self, listener: AgentListener) -> None:
        """Removes a listener if present (the caller holds the agent's locks)."""
        self.all = tuple(x for x in self.all if x is not listener)

    def notify(self, agent: Agent, method: str, *args: object) -> None:
        """Calls ``method`` on every listener; a listener's exception is logged, not raised."""
        for listener in self.all:
            call = getattr(listener, method, None)
            if call is None:  # an optional method the listener does not have
                continue
            try:
                call(agent, *args)
            except Exception:  # a listener's bug must not break planning or requests
                log.exception("agent listener %s.%s failed", type(listener).__name__, method)
