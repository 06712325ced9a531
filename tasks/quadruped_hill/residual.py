"""Quadruped hill: the quadruped of ``quadruped_flat`` walks over hills through waypoints.

The hills are primitive ellipsoids; the waypoints are visited in sequence.

Terms as ``quadruped_flat`` (Upright, Height above the feet, so it follows the terrain,
Position, Heading, Posture, Effort). Modes: Loop (the transition moves the goal to the next
waypoint once the trunk is within ``goal_tolerance`` of it, horizontally) and Stay. Success: at
least 2 waypoints reached, the trunk never lower than 0.12 m.
"""

from __future__ import annotations

from recede.tasks.quadruped_flat.quadruped import Quadruped


class QuadrupedHill(Quadruped):
    """A quadruped on hilly terrain following waypoints."""

    name = "quadruped_hill"
    demo_duration = 15.0
    waypoint_numeric, waypoint_dim = "waypoints", 3
