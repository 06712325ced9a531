"""Quadruped flat: a 12-actuator quadruped walks after a goal that moves around a loop.

Terms: Upright (trunk z axis off vertical, x and y), Height (trunk height above the mean foot
height minus ``Height Goal``), Position (trunk minus goal, horizontally), Heading (trunk x axis
in the plane minus the unit direction to the goal), Posture (joint angles from home), Effort
(joint-angle targets minus joint angles: the position actuators' force over their gain). Modes:
Loop (the transition moves the goal to the next corner of ``loop`` once the trunk is within
``goal_tolerance`` of it; userdata[0] holds the corner, userdata[1] counts goals reached) and
Stay. Success: at least 2 goals reached, the trunk never lower than 0.12 m.
"""

from __future__ import annotations

from recede.tasks.quadruped_flat.quadruped import Quadruped


class QuadrupedFlat(Quadruped):
    """A quadruped on flat ground walking after a goal."""

    name = "quadruped_flat"
    demo_duration = 12.0
