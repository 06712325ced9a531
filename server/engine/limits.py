"""Upper bounds on the work one request, or one configuration, may ask of the engine.

A server reached over a network must answer every request in bounded time and memory, so each
quantity a client chooses that multiplies work has a ceiling here, checked where the value is
read and answered with ``OutOfRangeError`` (OUT_OF_RANGE) naming the field and the bound. Each
ceiling sits far above what MJPC's tasks use; the comment says why it is where it is.
"""

from __future__ import annotations

# PlannerStep iterations in one call. The largest default iteration (humanoid-sized iLQG) takes
# about 0.1 s on the project's machine, so 10,000 is under twenty minutes of work, and a
# deadline or a closing agent stops it between iterations anyway.
MAX_ITERATIONS_PER_CALL = 10_000

# Step physics steps in one call: an hour of simulated time at a 4 ms timestep.
MAX_STEPS_PER_CALL = 1_000_000

# Planning seconds one PlannerStep may ask for with ``deadline_seconds``.
MAX_PLANNING_SECONDS = 600.0

# Rollout steps one planner iteration may simulate: candidates x knots. MJPC's largest defaults
# (quadruped, 64 x 100) simulate 6,400; 2^18 allows 40 times that. Beyond it one iteration of
# a humanoid takes minutes (4,096 candidates x 512 knots took 46 s), and no request can
# interrupt an iteration halfway.
MAX_ROLLOUT_STEPS = 1 << 18

# |time| of a state (s): about 32 years. A double then still resolves 0.1 us, so knots a
# timestep apart stay distinct; from about 1e13 s they merge and splines divide by zero.
MAX_TIME = 1e9

# Largest cost-term weight. Weights multiply norms of about 1 to 1e6; 1e12 keeps every cost
# finite, where a weight of 1e308 made every rollout's cost overflow to inf (all "failed").
MAX_WEIGHT = 1e12

# Plant steps one averaged GetAction may simulate.
MAX_AVERAGING_STEPS = 100_000
