"""Clients of the recede agent server.

:class:`Agent` mirrors MJPC's Python ``Agent``: it starts a private server when given no address,
or attaches to a running one.
"""

from recede.client.agent import Agent, AgentError, BestTrajectory, PlannerStats, start_server

__all__ = ["Agent", "AgentError", "BestTrajectory", "PlannerStats", "start_server"]
