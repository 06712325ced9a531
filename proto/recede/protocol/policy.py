"""Evaluating an action plan: the time spline every planner publishes, clamped to the controls.

Shared by the engine (its planners publish :class:`SplinePolicy`) and clients that evaluate a
plan themselves; numpy only. Semantics follow MJPC's ``TimeSpline``: times before the first node
take the first node's value and times at or after the last take the last's (constant
extrapolation); cubic slopes are finite differences, one-sided at the ends and the mean of the two
neighbouring slopes inside.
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


def slopes(times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``(S, nu)`` finite-difference slopes of node values.

    One-sided at the ends, else the mean of the two neighbouring segment slopes (S >= 2).
    """
    g = (values[1:] - values[:-1]) / (times[1:] - times[:-1])[:, None]
    m = np.empty_like(values, dtype=float)
    m[0], m[-1] = g[0], g[-1]
    m[1:-1] = 0.5 * (g[:-1] + g[1:])
    return m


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
