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

import bisect

import enum

import numpy as np


class Interpolation(enum.IntEnum):
    """Spline representations, numbered as MJPC's ``*_representation`` settings."""

    ZERO = 0
    LINEAR = 1
    CUBIC = 2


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


def slopes(times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``(S, nu)`` finite-difference slopes of node values: one-sided at the ends, else the mean
    of the two neighbouring segment slopes (S >= 2)."""
    g = (values[1:] - values[:-1]) / (times[1:] - times[:-1])[:, None]
    m = np.empty_like(values, dtype=float)
    m[0], m[-1] = g[0], g[-1]
    m[1:-1] = 0.5 * (g[:-1] + g[1:])
    return m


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
        """``(B, T, nu)`` clamped knot actions of node values ``(B, S, nu)``; the terminal knot
        repeats the last action (as MJPC)."""
        out = np.empty((values.shape[0], self.steps, values.shape[2]))
        head = out[:, :-1]
        np.matmul(self.matrix, values, out=head)
        np.maximum(head, self.lower, out=head)
        np.minimum(head, self.upper, out=head)
        out[:, -1] = out[:, -2]
        return out


class SplinePolicy:
    """An open-loop plan: a time spline of actions, clamped to the control range. Immutable.

    Args:
        times: ``(S,)`` node times (s); may be empty (then actions are zeros, clamped).
        values: ``(S, nu)`` node actions.
        kind: the interpolation.
        lower: ``(nu,)`` lower action bounds.
        upper: ``(nu,)`` upper action bounds.
    """

    uses_state = False

    def __init__(
        self,
        times: np.ndarray,
        values: np.ndarray,
        kind: Interpolation | int,
        lower: np.ndarray,
        upper: np.ndarray,
    ):
        self.times = np.array(times, dtype=float)
        self.values = np.array(values, dtype=float).reshape(len(self.times), len(lower))
        self.kind = Interpolation(kind)
        self.lower, self.upper = lower, upper
        # Cubic slopes depend only on the nodes: computed once, here.
        self._slopes = (
            slopes(self.times, self.values)
            if self.kind is Interpolation.CUBIC and len(self.times) > 1 else None
        )
        for a in (self.times, self.values):
            a.flags.writeable = False
        self._node_list = self.times.tolist()  # for bisect in the scalar path

    @classmethod
    def initial(
        cls, action: np.ndarray | None, kind: Interpolation | int, lower: np.ndarray,
        upper: np.ndarray,
    ) -> SplinePolicy:
        """The plan before any planning: ``action`` held forever, or zeros (clamped) if None."""
        if action is None:
            return cls([], np.zeros((0, len(lower))), kind, lower, upper)
        return cls([0.0], np.asarray(action, dtype=float)[None], kind, lower, upper)

    def actions(self, times: np.ndarray) -> np.ndarray:
        """``(K, nu)`` actions at ``(K,)`` times (the same values as ``interpolation_matrix``)."""
        q = np.atleast_1d(np.asarray(times, dtype=float))  # no copy of a float vector
        t, p = self.times, self.values
        S = t.shape[0]
        if S < 2:
            out = np.zeros((q.shape[0], p.shape[1])) if S == 0 else np.repeat(p, len(q), axis=0)
        elif self.kind is Interpolation.ZERO:
            out = p[np.maximum(t.searchsorted(q, side="right") - 1, 0)]  # <= S - 1 always
        else:
            i = np.minimum(np.maximum(t.searchsorted(q, side="right") - 1, 0), S - 2)
            span = t[i + 1] - t[i]
            s = np.minimum(np.maximum((q - t[i]) / span, 0.0), 1.0)[:, None]
            if self.kind is Interpolation.LINEAR:
                out = (1.0 - s) * p[i] + s * p[i + 1]
            else:
                s2, s3 = s * s, s * s * s
                m, h = self._slopes, span[:, None]
                out = ((2 * s3 - 3 * s2 + 1) * p[i] + (s3 - 2 * s2 + s) * h * m[i]
                       + (-2 * s3 + 3 * s2) * p[i + 1] + (s3 - s2) * h * m[i + 1])
        np.maximum(out, self.lower, out=out)
        return np.minimum(out, self.upper, out=out)

    def action(self, time: float, state: object = None) -> np.ndarray:
        """``(nu,)`` the action at ``time`` (``state`` is ignored: the plan is open loop).

        The same arithmetic as :meth:`actions`, in scalars: this is every GetAction's path.
        """
        t, p = self._node_list, self.values
        S = len(t)
        if S < 2:
            return self.actions(np.array([time]))[0]
        i = bisect.bisect_right(t, time) - 1
        if self.kind is Interpolation.ZERO:
            out = p[max(i, 0)].copy()  # i <= S - 1 always
        else:
            i = min(max(i, 0), S - 2)
            span = t[i + 1] - t[i]
            s = min(max((time - t[i]) / span, 0.0), 1.0)
            if self.kind is Interpolation.LINEAR:
                out = (1.0 - s) * p[i] + s * p[i + 1]
            else:
                s2, s3 = s * s, s * s * s
                m = self._slopes
                out = ((2 * s3 - 3 * s2 + 1) * p[i] + (s3 - 2 * s2 + s) * span * m[i]
                       + (-2 * s3 + 3 * s2) * p[i + 1] + (s3 - s2) * span * m[i + 1])
        np.maximum(out, self.lower, out=out)
        return np.minimum(out, self.upper, out=out)
