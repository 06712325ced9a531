"""Time splines: MJPC's TimeSpline semantics, as interpolation matrices."""

from __future__ import annotations

import numpy as np
import pytest

from recede.server.engine.spline import (
    Interpolation,
    KnotSchedule,
    SplinePolicy,
    interpolation_matrix,
    node_times,
    slope_matrix,
    slopes,
)

ALL = list(Interpolation)


def _eval(times, values, query, kind):
    return interpolation_matrix(np.array(times, float), np.atleast_1d(query), kind) @ np.array(
        values, float)


@pytest.mark.parametrize("kind", [Interpolation.LINEAR, Interpolation.CUBIC])
def test_two_nodes_midpoint(kind):
    # MJPC spline test: Sample(1.5) between (1, [1, 2]) and (2, [3, 4]) is [2, 3], linear or cubic.
    np.testing.assert_allclose(_eval([1, 2], [[1, 2], [3, 4]], 1.5, kind)[0], [2, 3])


def test_cubic_matches_the_polynomial_through_three_nodes():
    # Nodes (-1, 1), (0, 0), (1, 1): on [0, 1] the Hermite spline is -x^3 + 2x^2.
    x = np.linspace(0, 1, 11)
    got = _eval([-1, 0, 1], [[1], [0], [1]], x, Interpolation.CUBIC)[:, 0]
    np.testing.assert_allclose(got, -(x**3) + 2 * x**2, atol=1e-14)


def test_zero_order_holds_the_lower_node():
    got = _eval([0, 1, 2], [[10], [20], [30]], [0, 0.5, 0.999, 1.0, 1.7, 2.5], Interpolation.ZERO)
    np.testing.assert_array_equal(got[:, 0], [10, 10, 10, 20, 20, 30])


def test_linear_interpolates():
    got = _eval([0, 1, 3], [[0], [2], [6]], [0.25, 1.0, 2.0], Interpolation.LINEAR)
    np.testing.assert_allclose(got[:, 0], [0.5, 2.0, 4.0])


@pytest.mark.parametrize("kind", ALL)
def test_constant_extrapolation_and_exact_nodes(kind):
    times, values = [1.0, 2.0, 4.0], [[1.0, -1.0], [3.0, 0.0], [2.0, 5.0]]
    got = _eval(times, values, [-5.0, 0.99, 1.0, 2.0, 4.0, 4.01, 100.0], kind)
    np.testing.assert_allclose(got[:2], [values[0]] * 2)
    np.testing.assert_allclose(got[2:5], values)
    np.testing.assert_allclose(got[5:], [values[2]] * 2)


@pytest.mark.parametrize("kind", ALL)
def test_empty_and_single_node(kind):
    assert interpolation_matrix(np.array([]), np.array([0.0, 1.0]), kind).shape == (2, 0)
    np.testing.assert_array_equal(_eval([3.0], [[7.0]], [0.0, 3.0, 9.0], kind)[:, 0], [7, 7, 7])


@pytest.mark.parametrize("kind", ALL)
def test_rows_sum_to_one(kind):
    # Interpolating a constant gives the constant: every row of W sums to 1.
    W = interpolation_matrix(np.array([0.0, 0.3, 0.5, 1.2]), np.linspace(-1, 2, 50), kind)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-14)


def test_slopes_are_finite_differences():
    t = np.array([0.0, 1.0, 3.0, 4.0])
    p = np.array([0.0, 2.0, 4.0, 1.0])
    m = slope_matrix(t) @ p
    np.testing.assert_allclose(m, [2.0, 0.5 * (2.0 + 1.0), 0.5 * (1.0 - 3.0), -3.0])


def test_node_times():
    np.testing.assert_allclose(node_times(1.0, 1.0, 5, Interpolation.CUBIC),
                               [1, 1.25, 1.5, 1.75, 2])
    np.testing.assert_allclose(node_times(1.0, 1.0, 4, Interpolation.ZERO), [1, 1.25, 1.5, 1.75])
    np.testing.assert_array_equal(node_times(2.0, 1.0, 1, Interpolation.LINEAR), [2.0])


def test_policy_clamps_and_is_immutable():
    policy = SplinePolicy([0.0, 1.0], [[-3.0], [3.0]], Interpolation.LINEAR,
                          np.array([-1.0]), np.array([2.0]))
    np.testing.assert_array_equal(policy.actions([0.0, 0.5, 1.0])[:, 0], [-1.0, 0.0, 2.0])
    np.testing.assert_array_equal(policy.action(0.75), [1.5])
    with pytest.raises(ValueError):
        policy.values[0, 0] = 1.0
    empty = SplinePolicy([], np.zeros((0, 1)), Interpolation.CUBIC, np.array([0.5]),
                         np.array([1.0]))
    np.testing.assert_array_equal(empty.action(3.0), [0.5])  # zeros, clamped into range


@pytest.mark.parametrize("kind", ALL)
def test_scalar_action_is_exactly_the_vectorised_one(kind):
    # GetAction's scalar path must give bit-identical actions to the batch path.
    rng = np.random.default_rng(3)
    t = np.sort(rng.random(7))
    policy = SplinePolicy(t, rng.standard_normal((7, 3)), kind, np.full(3, -1.5), np.full(3, 1.5))
    query = np.concatenate([rng.random(200) * 1.4 - 0.2, t])  # inside, outside and at nodes
    np.testing.assert_array_equal(np.array([policy.action(q) for q in query]),
                                  policy.actions(query))
    single = SplinePolicy([0.5], [[0.2, 3.0, -3.0]], kind, np.full(3, -1.5), np.full(3, 1.5))
    np.testing.assert_array_equal(single.action(0.0), [0.2, 1.5, -1.5])


@pytest.mark.parametrize("kind", ALL)
def test_policy_actions_equal_the_interpolation_matrix(kind):
    # Two independent paths to the same numbers: the policy's own arithmetic (what GetAction and
    # the planners' resampling use) and the matrix W (what the gradient planner differentiates).
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.1, 0.5, size=6))
    values = rng.standard_normal((6, 2))
    wide = np.full(2, 1e3)  # no clamping, so the comparison sees the interpolation itself
    policy = SplinePolicy(t, values, kind, -wide, wide)
    query = np.concatenate([np.linspace(t[0] - 0.3, t[-1] + 0.3, 97), t])
    expected = interpolation_matrix(t, query, kind) @ values
    np.testing.assert_allclose(policy.actions(query), expected, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose([policy.action(q) for q in query], expected, rtol=1e-13,
                               atol=1e-13)


def test_cubic_policy_hand_values():
    # Nodes (0, 0), (1, 1), (3, 0): slopes m = (1, (1 - 0.5) / 2, -0.5) = (1, 0.25, -0.5).
    # At s = 1/2 of the first segment (span 1): h00 = 1/2, h10 = 1/8, h01 = 1/2, h11 = -1/8, so
    # p = 0 + 1/8 * 1 + 1/2 * 1 - 1/8 * 0.25 = 0.59375. Second segment (span 2) at s = 1/2:
    # p = 1/2 * 1 + 1/8 * 2 * 0.25 + 0 - 1/8 * 2 * (-0.5) = 0.6875. Without the slope terms both
    # would be 0.5 (the linear midpoint).
    policy = SplinePolicy([0.0, 1.0, 3.0], [[0.0], [1.0], [0.0]], Interpolation.CUBIC,
                          np.array([-5.0]), np.array([5.0]))
    np.testing.assert_allclose(policy.actions(np.array([0.5, 2.0]))[:, 0], [0.59375, 0.6875],
                               atol=1e-15)
    assert policy.action(0.5)[0] == pytest.approx(0.59375, abs=1e-15)
    assert policy.action(2.0)[0] == pytest.approx(0.6875, abs=1e-15)
    # At s = 1/4 of the first segment: h00 = 27/32, h10 = 9/64, h01 = 5/32, h11 = -3/64.
    expected = 9 / 64 * 1 + 5 / 32 * 1 - 3 / 64 * 0.25
    assert policy.action(0.25)[0] == pytest.approx(expected, abs=1e-15)
    np.testing.assert_allclose(policy.actions(np.array([0.25]))[:, 0], [expected], atol=1e-15)


def test_linear_and_zero_policy_hand_values():
    lo, hi = np.array([-5.0]), np.array([5.0])
    linear = SplinePolicy([0.0, 1.0, 3.0], [[0.0], [1.0], [0.0]], Interpolation.LINEAR, lo, hi)
    np.testing.assert_allclose(linear.actions(np.array([0.25, 2.0, 2.5]))[:, 0],
                               [0.25, 0.5, 0.25], atol=1e-15)
    assert linear.action(2.5)[0] == pytest.approx(0.25, abs=1e-15)
    zero = SplinePolicy([0.0, 1.0, 3.0], [[0.0], [1.0], [2.0]], Interpolation.ZERO, lo, hi)
    np.testing.assert_array_equal(zero.actions(np.array([-1.0, 0.5, 1.0, 2.9, 3.0, 9.0]))[:, 0],
                                  [0.0, 0.0, 1.0, 1.0, 2.0, 2.0])
    assert [zero.action(q)[0] for q in (-1.0, 0.5, 1.0, 2.9, 3.0, 9.0)] == [0, 0, 1, 1, 2, 2]


def test_knot_schedule_actions():
    # Linear nodes at 0, 0.5, 1 over 5 knots of 0.25 s: knots 0..3 interpolate, the terminal
    # knot repeats the last action, and everything is clamped into [-1, 1].
    sched = KnotSchedule(1.0, 5, 0.25, 3, Interpolation.LINEAR, np.array([-1.0]), np.array([1.0]))
    np.testing.assert_allclose(sched.node_offsets, [0.0, 0.5, 1.0])
    values = np.array([[[0.0], [2.0], [-6.0]]])  # 2 and -2 between nodes: both bounds bind
    np.testing.assert_allclose(sched.actions(values)[0, :, 0], [0.0, 1.0, 1.0, -1.0, -1.0])


def test_integer_inputs_are_read_as_floats():
    # Plans may be built from integer lists (a client's JSON, a keyframe): no truncation.
    m = slopes(np.array([0, 1, 3]), np.array([[0], [1], [0]]))
    np.testing.assert_array_equal(m[:, 0], [1.0, 0.25, -0.5])
    for kind in ALL:
        policy = SplinePolicy([0, 1, 3], [[0], [1], [0]], kind, np.array([-5.0]),
                              np.array([5.0]))
        got = policy.actions([0.5, 2])
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, interpolation_matrix(np.array([0.0, 1.0, 3.0]),
                                                             np.array([0.5, 2.0]), kind)
                                   @ np.array([[0.0], [1.0], [0.0]]), atol=1e-15)
        assert policy.action(0.5).dtype == np.float64


def test_two_node_cubic_policy():
    # Two nodes: both slopes are the segment's, so the cubic is the straight line.
    policy = SplinePolicy([0.0, 2.0], [[0.0, 1.0], [2.0, -1.0]], Interpolation.CUBIC,
                          np.full(2, -5.0), np.full(2, 5.0))
    np.testing.assert_allclose(policy.actions(np.array([0.5, 1.0])), [[0.5, 0.5], [1.0, 0.0]],
                               atol=1e-15)
    np.testing.assert_allclose(policy.action(1.5), [1.5, -0.5], atol=1e-15)


def test_knot_schedule_writes_every_knot():
    # The output buffer is fresh memory each call: every knot must be written, for every row.
    sched = KnotSchedule(0.3, 4, 0.1, 2, Interpolation.LINEAR, np.full(2, -9.0), np.full(2, 9.0))
    rng = np.random.default_rng(5)
    values = rng.normal(size=(6, 2, 2))
    expected = np.einsum("ks,bsu->bku", sched.matrix, values)
    for _ in range(3):
        out = sched.actions(values)
        np.testing.assert_allclose(out[:, :-1], expected, atol=1e-15)
        np.testing.assert_array_equal(out[:, -1], out[:, -2])
        values = rng.normal(size=(6, 2, 2))
        expected = np.einsum("ks,bsu->bku", sched.matrix, values)
