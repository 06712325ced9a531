"""Time splines for action plans: zero-order, linear and cubic Hermite interpolation.

Interpolation is linear in the node values, so it is written as a matrix ``W`` with
``actions(times) = W @ values``: built once per iteration from the node and query times, then
applied to every candidate of a batch with one ``einsum``. The same matrix is the exact mapping
from spline parameters to per-step actions that gradient-based planners need.

Semantics follow MJPC's ``TimeSpline``: times before the first node take the first node's value
and times at or after the last take the last's (constant extrapolation); cubic slopes are finite
differences, one-sided at the ends and the mean of the two neighbouring slopes inside.
"""

from __future__ import annotations

import numpy as np

from recede.protocol.policy import Interpolation, SplinePolicy, slopes

__all__ = [
    "Interpolation", "KnotSchedule", "SplinePolicy", "interpolation_matrix", "node_times",
    "slope_matrix", "slopes",
]


def interpolation_matrix(
    node_times: np.ndarray, query_times: np.ndarray, kind: Interpolation | int
) -> np.ndarray:
    """The matrix that maps node values to values at query times.

    Args:
        node_times: ``(S,)`` strictly increasing node times.
        query_times: ``(K,)`` times to evaluate at.
        kind: the interpolation.

    Returns:
        ``(K, S)`` weights ``W``; ``values_at(query) = W @ node_values``.
    """
    kind = Interpolation(kind)
    t = np.asarray(node_times, dtype=float)
    q = np.asarray(query_times, dtype=float)
    S, K = t.shape[0], q.shape[0]
    W = np.zeros((K, S))
    if S == 0:
        return W
    if S == 1:
        W[:, 0] = 1.0
        return W
    rows = np.arange(K)
    # Index of the last node at or before each query; clamping the segment index into [0, S-2]
    # and the segment fraction into [0, 1] gives constant extrapolation at both ends.
    lower = np.searchsorted(t, q, side="right") - 1
    if kind is Interpolation.ZERO:
        W[rows, np.maximum(lower, 0)] = 1.0  # lower <= S - 1 always
        return W
    i = np.clip(lower, 0, S - 2)
    span = t[i + 1] - t[i]
    s = np.clip((q - t[i]) / span, 0.0, 1.0)
    if kind is Interpolation.LINEAR:
        W[rows, i] = 1.0 - s  # each row has these two entries only
        W[rows, i + 1] = s
        return W
    # Cubic Hermite: p(s) = h00 p_i + h10 span m_i + h01 p_{i+1} + h11 span m_{i+1}, slopes m = D p.
    s2, s3 = s * s, s * s * s
    h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
    h01, h11 = -2 * s3 + 3 * s2, s3 - s2
    W[rows, i] = h00
    W[rows, i + 1] = h01
    D = slope_matrix(t)
    W += (h10 * span)[:, None] * D[i] + (h11 * span)[:, None] * D[i + 1]
    return W


def slope_matrix(node_times: np.ndarray) -> np.ndarray:
    """``(S, S)`` matrix ``D`` with finite-difference slopes ``m = D @ values`` (S >= 2)."""
    t = np.asarray(node_times, dtype=float)
    return slopes(t, np.eye(t.shape[0]))


def node_times(start: float, duration: float, count: int, kind: Interpolation | int) -> np.ndarray:
    """Evenly spaced node times for a plan that starts at ``start`` and spans ``duration``.

    Zero-order plans space ``count`` nodes ``duration / count`` apart (each holds for one
    interval); linear and cubic plans put the last node at the end, ``duration / (count - 1)``
    apart. The spacing is at least 1e-5 s, as in MJPC.

    Returns:
        ``(count,)`` times.
    """
    if count == 1:
        return np.array([float(start)])
    divisor = count if Interpolation(kind) is Interpolation.ZERO else count - 1
    return start + np.arange(count) * max(duration / divisor, 1e-5)


class KnotSchedule:
    """The fixed map from a plan's spline nodes to the actions at a trajectory's knots.

    Nodes and knots keep their offsets from the start time, so the interpolation matrix is the
    same every iteration: built once per planner.

    Args:
        duration: time the knots span, ``(T - 1) * dt`` (s).
        steps: knots ``T``.
        dt: knot spacing (s).
        count: spline nodes ``S``.
        kind: the interpolation.
        lower, upper: ``(nu,)`` action bounds.
    """

    def __init__(self, duration: float, steps: int, dt: float, count: int,
                 kind: Interpolation | int, lower: np.ndarray, upper: np.ndarray):
        self.kind = Interpolation(kind)
        self.node_offsets = node_times(0.0, duration, count, self.kind)
        self.matrix = interpolation_matrix(self.node_offsets, np.arange(steps - 1) * dt,
                                           self.kind)  # (T-1, S)
        self.steps, self.lower, self.upper = steps, lower, upper

    def actions(self, values: np.ndarray) -> np.ndarray:
        """``(B, T, nu)`` clamped knot actions of node values ``(B, S, nu)``.

        The terminal knot repeats the last action (as MJPC).
        """
        out = np.empty((values.shape[0], self.steps, values.shape[2]))
        head = out[:, :-1]
        np.matmul(self.matrix, values, out=head)
        np.maximum(head, self.lower, out=head)
        np.minimum(head, self.upper, out=head)
        out[:, -1] = out[:, -2]
        return out


