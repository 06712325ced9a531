"""Evaluating a published policy: the same code on the server and where the plant runs.

Shared by the engine (its planners publish these objects) and clients that evaluate a plan
themselves (``recede.client.Agent.get_policy``, the ``policy`` stream); numpy only.

* :class:`SplinePolicy`: an open-loop time spline of actions, clamped to the controls (the
  sampling and gradient planners). Semantics follow MJPC's ``TimeSpline``: times before the first
  node take the first node's value and times at or after the last take the last's (constant
  extrapolation); cubic slopes are finite differences, one-sided at the ends and the mean of the
  two neighbouring slopes inside.
* :class:`FeedbackPolicy`: a nominal trajectory with time-varying feedback gains (iLQG). Its
  state difference is taken on the configuration manifold described by a :class:`JointLayout`
  (which ``qpos`` blocks are quaternions), as ``mj_differentiatePos``.
* :class:`PublishedPolicy`: either of them with the iteration that published it and when, as a
  client receives it.
"""

from __future__ import annotations

import bisect
import enum
import time as _time
from collections.abc import Mapping

import numpy as np

from recede.protocol import quat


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


# -- the configuration manifold ------------------------------------------------------------------

_CONJUGATE = np.array([1.0, -1.0, -1.0, -1.0])


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class JointLayout:
    """Which ``qpos`` blocks of a model are unit quaternions, and the dofs that rotate them.

    Free joints hold a position and then a quaternion ``(w, x, y, z)``, ball joints a quaternion;
    each quaternion's 4 positions have 3 rotational dofs. Every other position (hinges, slides,
    a free joint's position) maps one to one, in order, to the remaining dofs, as in MuJoCo.

    Args:
        nq: positions.
        nv: dofs.
        quaternions: ``(Q,)`` first ``qpos`` index of each quaternion.
        quaternion_dofs: ``(Q,)`` first dof index of each quaternion's 3 rotational dofs.

    Raises:
        ValueError: the blocks overlap, leave the bounds, or leave unequal numbers of other
            positions and dofs.
    """

    def __init__(self, nq: int, nv: int, quaternions=(), quaternion_dofs=()):
        qadr = np.asarray(quaternions, dtype=np.int64).reshape(-1)
        vadr = np.asarray(quaternion_dofs, dtype=np.int64).reshape(-1)
        if qadr.shape != vadr.shape:
            raise ValueError(f"joint layout: {len(qadr)} quaternions but {len(vadr)} dof blocks")
        order = np.argsort(qadr, kind="stable")
        qadr, vadr = qadr[order], vadr[order]
        self.nq, self.nv = int(nq), int(nv)
        positions, dofs = np.ones(self.nq, dtype=bool), np.ones(self.nv, dtype=bool)
        for what, starts, width, free in (("qpos", qadr, 4, positions), ("dof", vadr, 3, dofs)):
            for a in starts:
                if a < 0 or a + width > len(free) or not free[a:a + width].all():
                    raise ValueError(f"joint layout: the quaternion {what} block at {a} overlaps "
                                     f"another or leaves 0..{len(free) - 1}")
                free[a:a + width] = False
        if positions.sum() != dofs.sum():
            raise ValueError(f"joint layout: {positions.sum()} non-quaternion positions but "
                             f"{dofs.sum()} other dofs")
        #: First ``qpos`` index of every quaternion, ascending.
        self.quaternions = _read_only(qadr)
        #: First dof of every quaternion's rotation, in the order of :attr:`quaternions`.
        self.quaternion_dofs = _read_only(vadr)
        self._linear_qpos = np.flatnonzero(positions)
        self._linear_dofs = np.flatnonzero(dofs)
        self._quat_dofs = [a + np.arange(3) for a in vadr]

    def difference(self, qpos_ref: np.ndarray, qpos: np.ndarray) -> np.ndarray:
        """``qpos - qpos_ref`` in the tangent space, as ``mj_differentiatePos`` with dt = 1.

        Args:
            qpos_ref: ``(..., nq)`` reference positions.
            qpos: ``(..., nq)`` positions (broadcast against ``qpos_ref``).

        Returns:
            ``(..., nv)`` differences; rotations as local-frame rotation vectors.
        """
        if not len(self.quaternions):  # hinges and slides only: a plain difference
            return qpos - qpos_ref
        shape = np.broadcast_shapes(qpos_ref.shape, qpos.shape)[:-1]
        out = np.empty(shape + (self.nv,))
        out[..., self._linear_dofs] = (qpos - qpos_ref)[..., self._linear_qpos]
        for a, dofs in zip(self.quaternions, self._quat_dofs):
            ref = qpos_ref[..., a:a + 4] * _CONJUGATE
            out[..., dofs] = quat.log(quat.mul(ref, qpos[..., a:a + 4]))
        return out

    def __repr__(self) -> str:
        return (f"JointLayout(nq={self.nq}, nv={self.nv}, "
                f"quaternions={self.quaternions.tolist()}, "
                f"quaternion_dofs={self.quaternion_dofs.tolist()})")


# -- feedback policies ---------------------------------------------------------------------------


def feedback(layout: JointLayout, u, ref_qpos, ref_qvel, ref_act, gain, qpos, qvel, act, scale,
             lower, upper) -> np.ndarray:
    """``clip(u + scale K (x - x_ref))`` for a batch of states ``(B, .)``: ``(B, nu)``.

    Args:
        layout: the joint layout (the position difference is taken on the manifold).
        u: ``(nu,)`` or ``(B, nu)`` feed-forward actions.
        ref_qpos: ``(nq,)`` reference positions.
        ref_qvel: ``(nv,)`` reference velocities.
        ref_act: ``(na,)`` reference activations.
        gain: ``(nu, 2 nv + na)`` the gain ``K``.
        qpos: ``(B, nq)`` positions of the states.
        qvel: ``(B, nv)`` their velocities.
        act: ``(B, na)`` their activations.
        scale: scalar or ``(B,)`` feedback scale.
        lower: ``(nu,)`` lower action bounds.
        upper: ``(nu,)`` upper action bounds.
    """
    dx = np.concatenate([layout.difference(ref_qpos, qpos), qvel - ref_qvel, act - ref_act],
                        axis=-1)
    out = u + np.asarray(scale)[..., None] * (dx @ gain.T)
    return np.minimum(np.maximum(out, lower), upper)


class FeedbackPolicy:
    """A nominal trajectory with time-varying feedback gains (iLQG's policy). Immutable.

    At time ``t`` with state ``x``: ``clip(u(t) + feedback_scale K(t) (x - x_ref(t)))``, where
    ``u`` is the nominal action spline (on the first ``T - 1`` knots, clamped), ``x_ref`` the
    knot states interpolated linearly (quaternions renormalised), ``K`` the gains interpolated
    alike (on the ``T - 1`` action knots, the last held), and ``x - x_ref`` is taken on the
    manifold of ``layout``. Without a state, the nominal action.

    Args:
        layout: the model's :class:`JointLayout` (the engine passes its ``DofPerturbation``).
        times: ``(T,)`` knot times (s).
        qpos, qvel, act: ``(T, .)`` nominal knot states.
        actions: ``(T-1, nu)`` nominal actions.
        gains: ``(T-1, nu, nx)`` feedback gains, ``nx = 2 nv + na``.
        kind: interpolation of the nominal actions.
        lower, upper: ``(nu,)`` action bounds.
        feedback_scale: multiplies the feedback term in :meth:`action` (1: iLQG's own policy).
    """

    uses_state = True

    def __init__(self, layout: JointLayout, times, qpos, qvel, act, actions, gains, kind,
                 lower, upper, feedback_scale: float = 1.0):
        self.layout = layout
        self.times = np.array(times, dtype=float)
        self.qpos, self.qvel, self.act = (np.array(a, dtype=float) for a in (qpos, qvel, act))
        self.gains = np.array(gains, dtype=float)
        self.nominal = SplinePolicy(self.times[:-1], actions, kind, lower, upper)
        self.lower, self.upper = lower, upper
        self.feedback_scale = float(feedback_scale)
        for a in (self.times, self.qpos, self.qvel, self.act, self.gains):
            a.flags.writeable = False
        self._knot_list = self.times.tolist()  # for bisect in the one-time path

    def actions(self, times: np.ndarray) -> np.ndarray:
        """``(K, nu)`` nominal actions (no feedback)."""
        return self.nominal.actions(times)

    def schedule(self, times: np.ndarray) -> tuple[np.ndarray, ...]:
        """The policy's terms at ``(K,)`` times, interpolated linearly between knots.

        Returns:
            ``u_nominal (K, nu)``, reference ``qpos (K, nq)`` (quaternions renormalised),
            ``qvel (K, nv)``, ``act (K, na)`` and gains ``(K, nu, nx)``.
        """
        t = self.times
        T = len(t)
        i = np.minimum(np.maximum(t.searchsorted(times, side="right") - 1, 0), T - 2)
        s = np.minimum(np.maximum((times - t[i]) / (t[i + 1] - t[i]), 0.0), 1.0)[:, None]
        qpos = (1 - s) * self.qpos[i] + s * self.qpos[i + 1]
        for a in self.layout.quaternions:
            qpos[:, a:a + 4] /= np.linalg.norm(qpos[:, a:a + 4], axis=1, keepdims=True)
        qvel = (1 - s) * self.qvel[i] + s * self.qvel[i + 1]
        act = (1 - s) * self.act[i] + s * self.act[i + 1]
        # Gains live on the T-1 action knots (i <= T-2 already): interpolate there, holding the
        # last.
        j1 = np.minimum(i + 1, T - 2)
        gains = (1 - s[:, :, None]) * self.gains[i] + s[:, :, None] * self.gains[j1]
        return self.nominal.actions(times), qpos, qvel, act, gains

    def _at(self, time: float) -> tuple[np.ndarray, ...]:
        """:meth:`schedule` at one time, with scalar weights: the same arithmetic, 3x faster.

        This is every GetAction's path (and a plant's); tests check it against ``schedule``
        bit for bit.
        """
        t = self._knot_list
        T = len(t)
        i = min(max(bisect.bisect_right(t, time) - 1, 0), T - 2)
        s = min(max((time - t[i]) / (t[i + 1] - t[i]), 0.0), 1.0)
        qpos = (1 - s) * self.qpos[i] + s * self.qpos[i + 1]
        for a in self.layout.quaternions:
            # The norm as schedule() takes it (over an axis), so the rounding is the same.
            qpos[a:a + 4] /= np.linalg.norm(qpos[None, a:a + 4], axis=1)
        qvel = (1 - s) * self.qvel[i] + s * self.qvel[i + 1]
        act = (1 - s) * self.act[i] + s * self.act[i + 1]
        j1 = min(i + 1, T - 2)
        gains = (1 - s) * self.gains[i] + s * self.gains[j1]
        return self.nominal.action(time), qpos, qvel, act, gains

    def feedback_actions(
        self, time: float, qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray,
        scale: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """``(B, nu)`` actions for a batch of states at one time, feedback scaled per row.

        Args:
            time: s.
            qpos: ``(B, nq)`` positions of the states.
            qvel: ``(B, nv)`` their velocities.
            act: ``(B, na)`` their activations.
            scale: scalar or ``(B,)``; None: :attr:`feedback_scale`.
        """
        u, ref_qpos, ref_qvel, ref_act, gain = self._at(float(time))
        return feedback(self.layout, u, ref_qpos, ref_qvel, ref_act, gain, qpos, qvel, act,
                        self.feedback_scale if scale is None else scale, self.lower, self.upper)

    def action(self, time: float, state: object = None) -> np.ndarray:
        """``(nu,)`` the action at ``time``; with a state, the feedback term is added.

        ``state`` has ``qpos``, ``qvel`` and ``act`` arrays (a ``State`` record).
        """
        if state is None:
            return self.nominal.action(time)
        return self.feedback_actions(time, state.qpos[None], state.qvel[None], state.act[None])[0]


# -- as a client receives it ---------------------------------------------------------------------


class _StateArrays:
    """The three arrays the feedback term reads, from whatever the caller holds."""

    __slots__ = ("qpos", "qvel", "act")

    def __init__(self, qpos, qvel, act):
        self.qpos, self.qvel, self.act = qpos, qvel, act


class PublishedPolicy:
    """A policy as the server published it, evaluable where the plant runs.

    ``action(time, state)`` is exactly what the server's ``GetAction`` answers for the same
    policy, time and state; ``action(time)`` what it answers with ``nominal_action``.

    Args:
        policy: a :class:`SplinePolicy` or :class:`FeedbackPolicy`.
        iteration: the planner iteration that published it (0: not planned yet).
        published: server wall-clock time (s since the Unix epoch) of its publication (0: never).

    Attributes:
        policy: the evaluable policy.
        iteration: as above.
        published: as above.
    """

    def __init__(self, policy: SplinePolicy | FeedbackPolicy, iteration: int = 0,
                 published: float = 0.0):
        self.policy = policy
        self.iteration = int(iteration)
        self.published = float(published)
        feedback = isinstance(policy, FeedbackPolicy)
        self._nq = policy.qpos.shape[1] if feedback else 0
        self._nv = policy.qvel.shape[1] if feedback else 0
        self._na = policy.act.shape[1] if feedback else 0

    @property
    def kind(self) -> str:
        """``"feedback"`` or ``"spline"``."""
        return "feedback" if isinstance(self.policy, FeedbackPolicy) else "spline"

    @property
    def uses_state(self) -> bool:
        """Whether :meth:`action` reads the state (feedback)."""
        return self.policy.uses_state

    @property
    def nu(self) -> int:
        """Actions per call."""
        return len(self.policy.lower)

    def age(self, now: float | None = None) -> float:
        """Seconds since publication, by this machine's wall clock (or ``now``, Unix time)."""
        return (_time.time() if now is None else now) - self.published

    def _state(self, state: object) -> object:
        if hasattr(state, "qpos"):  # a State record, an MjData, anything with the three arrays
            fields = (state.qpos, state.qvel, getattr(state, "act", ()))
        elif isinstance(state, Mapping):
            fields = (state["qpos"], state["qvel"], state.get("act", ()))
        else:  # one vector (qpos, qvel, act), as a trajectory's states
            x = np.asarray(state, dtype=float).reshape(-1)
            if x.shape != (self._nq + self._nv + self._na,):
                raise ValueError(f"state: expected {self._nq + self._nv + self._na} values "
                                 f"(qpos, qvel, act), got {x.size}")
            fields = (x[:self._nq], x[self._nq:self._nq + self._nv], x[self._nq + self._nv:])
        arrays = [np.asarray(a, dtype=float).reshape(-1) for a in fields]
        for name, a, n in zip(("qpos", "qvel", "act"), arrays, (self._nq, self._nv, self._na)):
            if a.shape != (n,):
                raise ValueError(f"state.{name}: expected {n} values, got {a.size}")
        return _StateArrays(*arrays)

    def action(self, time: float, state: object = None) -> np.ndarray:
        """``(nu,)`` the action at ``time`` (s), within the control range.

        Args:
            time: absolute (simulation) time.
            state: None for the nominal (open-loop) action; else a ``State`` record, an
                ``MjData``, a mapping with ``qpos``, ``qvel`` (and ``act``), or one vector
                ``(nq + nv + na,)``. A spline policy ignores it.

        Raises:
            ValueError: a state of the wrong size.
        """
        if state is None or not self.policy.uses_state:
            return self.policy.action(time)
        return self.policy.action(time, self._state(state))

    def actions(self, times: np.ndarray) -> np.ndarray:
        """``(K, nu)`` nominal (open-loop) actions at ``(K,)`` times."""
        return self.policy.actions(np.asarray(times, dtype=float))

    def __repr__(self) -> str:
        return (f"PublishedPolicy({self.kind}, iteration={self.iteration}, "
                f"published={self.published:.6f})")
