"""The Zenoh adapter's payloads: engine objects serialised straight to ``stream.proto`` bytes."""

from __future__ import annotations

import numpy as np

from recede.protocol.messages import policy_bytes, serialize
from recede.server.engine.planners import Trajectory
from recede.v1 import stream_pb2 as spb


def action_payload(time: float, action: np.ndarray, sequence: int, iteration: int) -> bytes:
    """A serialised ActionSample: the action for the state at ``time``."""
    return spb.ActionSample(time=time, action=action.tolist(), sequence=sequence,
                            iteration=iteration).SerializeToString()


def policy_payload(stamped) -> bytes:
    """A serialised Policy of a stamped policy: what GetAction evaluates, and its provenance.

    Raises:
        NotImplementedError: a kind of policy that has no message.
    """
    return policy_bytes(stamped.policy, stamped.iteration, stamped.published)


def plan_payload(traj: Trajectory, iteration: int) -> bytes:
    """A serialised Plan of the published trajectory."""
    return serialize(spb.Plan(iteration=iteration, steps=len(traj.times),
                              total_return=traj.total_return),
                     times=traj.times, states=traj.states, actions=traj.actions)


def traces_payload(names: list[str], best: np.ndarray, candidates: np.ndarray,
                   iteration: int) -> bytes:
    """A serialised Traces: ``best`` ``(T, ntrace, 3)``, ``candidates`` ``(K, T, ntrace, 3)``."""
    return serialize(spb.Traces(iteration=iteration, names=names), best=best,
                     candidates=candidates)


def costs_payload(terms: list[str], weights: np.ndarray, traj: Trajectory,
                  iteration: int) -> bytes:
    """A serialised Costs of the published trajectory under the current weights."""
    return serialize(spb.Costs(iteration=iteration, terms=terms, weights=weights.tolist(),
                               total_return=traj.total_return,
                               total=float(np.dot(weights, traj.term_values[0]))),
                     term_values=traj.term_values, stage_costs=traj.costs)

