"""Clients of the recede agent server.

:class:`Agent` mirrors MJPC's Python ``Agent``: it starts a private server when given no address,
or attaches to a running one. :class:`Streams` follows what a server streams over Zenoh (and
pushes states to it); :class:`ZenohPlant` closes the loop over Zenoh with a local simulation.
"""

from recede.client.agent import Agent, AgentError, BestTrajectory, PlannerStats, start_server
from recede.client.bridge import ZenohPlant
from recede.client.stream import Streams, Subscription

__all__ = ["Agent", "AgentError", "BestTrajectory", "PlannerStats", "Streams", "Subscription",
           "ZenohPlant", "start_server"]
