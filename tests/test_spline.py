"""Time splines: MJPC's TimeSpline semantics, as interpolation matrices."""

from __future__ import annotations

import numpy as np
import pytest

from recede.server.spline import (
    Interpolation,
    SplinePolicy,
    interpolation_matrix,
    node_times,
    slope_matrix,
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
    np.testing.assert_allclose(node_times(1.0, 1.0, 5, Interpolation.CUBIC), [1, 1.25, 1.5, 1.75, 2])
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
