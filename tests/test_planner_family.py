"""The planner family beyond the first three, and MJPC's acceptance cases for every planner.

Cross entropy, MPPI, sample gradient, predictive sampling's sliding plan, the averaging template,
iLQS; then the particle from rest (MJPC's planner tests) and the cartpole swing-up in closed loop
for every registered planner.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import make_task, point_xml

from recede.protocol.policy import SplinePolicy
from recede.server.engine.agent import Agent
from recede.server.engine.errors import InvalidArgumentError, OutOfRangeError
from recede.server.engine.limits import MAX_ROLLOUT_STEPS
from recede.server.engine.planners import (
    PLANNERS,
    IterationStats,
    SamplingBasedPlanner,
    documented_settings,
)
from recede.server.engine.planners.cross_entropy import CrossEntropySettings
from recede.server.engine.planners.mppi import mppi_weights
from recede.server.engine.planners.sample_gradient import nes_utilities
from recede.server.tools.demo import run_closed_loop, seeded_start

NAMES = sorted(PLANNERS)
SAMPLING_BASED = [n for n in NAMES if issubclass(PLANNERS[n], SamplingBasedPlanner)]
AVERAGING = [n for n in SAMPLING_BASED if PLANNERS[n].averages]

# Float64 arithmetic on the same numbers in another order (sums, matrix products).
_TOL = 1e-12


def _agent(planner, seed=0, task=None, **settings):
    return Agent(task or make_task(point_xml()), planner=planner, seed=seed, nthread=0,
                 settings=settings or None)


# -- the averaging template -----------------------------------------------------------------------


@pytest.mark.parametrize("planner", SAMPLING_BASED)
def test_the_published_trajectory_is_the_published_plans(planner):
    # Oracle: the published policy read at the trajectory's knot times gives its actions. (Cubic
    # plans: a zero-order hold switches at node times, where the knot times' rounding decides.)
    cls = PLANNERS[planner]
    owner = next(p for p in (cls.prefix, *cls.shared_prefixes)
                 if f"{p}_representation" in {d.name for d in documented_settings(cls)})
    agent = _agent(planner, **{f"{owner}_representation": 2})
    for _ in range(4):
        agent.planner_step()
        for _ in range(2):
            agent.step()
    agent.planner_step()
    traj = agent.best_trajectory()
    np.testing.assert_allclose(agent.planner.policy.actions(traj.times[:-1]), traj.actions,
                               rtol=0, atol=_TOL)


@pytest.mark.parametrize("planner", AVERAGING)
def test_a_new_plan_is_published_with_its_own_rollout(planner):
    agent = _agent(planner)
    stats = agent.planner_step()
    K = agent.planner.settings.trajectories
    assert stats.rollouts == K + 1 and stats.winner == K  # one past the candidates: the plan
    traces = agent.planner.candidate_traces()
    assert traces.shape[0] == K + 1
    np.testing.assert_array_equal(traces[K], agent.best_trajectory().traces)
    assert stats.best_return <= stats.nominal_return


@pytest.mark.parametrize("planner", AVERAGING)
def test_a_new_plan_worse_than_the_nominal_gives_way_to_the_best_candidate(planner, monkeypatch):
    agent = _agent(planner)
    seen = {}

    def worst(candidates, returns):  # a "mean" that is the worst candidate
        seen["returns"] = returns.copy()
        return candidates[int(np.argmax(returns))], None

    monkeypatch.setattr(agent.planner, "update_nominal", worst)
    stats = agent.planner_step()
    returns = seen["returns"]
    assert stats.winner == int(np.argmin(returns)) and stats.best_return == returns.min()
    assert stats.rollouts == len(returns) + 1
    assert stats.best_return < stats.nominal_return


@pytest.mark.parametrize("planner", AVERAGING)
def test_a_non_finite_new_plan_is_never_rolled_out_or_published(planner, monkeypatch):
    agent = _agent(planner)
    monkeypatch.setattr(agent.planner, "update_nominal",
                        lambda c, r: (np.full_like(c[0], np.nan), None))
    stats = agent.planner_step()
    assert stats.rollouts == agent.planner.settings.trajectories
    assert np.isfinite(agent.planner.policy.values).all()
    assert stats.best_return == agent.best_trajectory().total_return <= stats.nominal_return


@pytest.mark.parametrize("planner", NAMES)
def test_a_warm_start_never_gets_worse_at_a_fixed_state(planner):
    # Each iteration starts from the last plan (resampled, or re-simulated with its feedback):
    # with state and cost fixed, the published return only falls, and each iteration's nominal
    # is the last published plan's return (to rounding: a re-simulated feedback policy).
    agent = _agent(planner)
    stats = [agent.planner_step() for _ in range(15)]
    returns = [s.best_return for s in stats]
    assert all(b <= a + _TOL for a, b in zip(returns[:-1], returns[1:], strict=True)), returns
    assert returns[-1] < returns[0]
    for last, this in zip(stats[:-1], stats[1:], strict=True):
        assert this.nominal_return == pytest.approx(last.best_return, rel=1e-9, abs=1e-12)


def test_the_work_bound_counts_the_new_plans_rollout():
    # 512 knots: N candidates and the plan's rollout must fit MAX_ROLLOUT_STEPS.
    fits = MAX_ROLLOUT_STEPS // 512 - 1
    settings = {"agent_horizon": 5.11, "agent_timestep": 0.01}
    _agent("mppi", **settings, mppi_trajectories=fits).close()
    with pytest.raises(OutOfRangeError, match=f"{fits + 2} candidates x 512 knots"):
        _agent("mppi", **settings, mppi_trajectories=fits + 1)
    assert PLANNERS["sample_gradient"].candidates(PLANNERS["sample_gradient"].settings_type(
        samples=7, trajectories=3)) == 7
    from recede.server.engine.planners.robust import RobustSettings

    sg = PLANNERS["sample_gradient"]
    copies = RobustSettings(repetitions=3, mass=(0.9, 1.1))
    assert sg.candidates(sg.settings_type(samples=7, trajectories=3), copies) == 21
    assert sg.candidates(sg.settings_type(samples=7), RobustSettings(repetitions=1)) == 7
    # Copies asked for but nothing perturbed: robust mode is off, one rollout per candidate.
    assert sg.candidates(sg.settings_type(samples=7), RobustSettings(repetitions=3)) == 7


def test_the_work_bound_counts_every_robust_copy():
    # K copies: each of the N candidates (and the averaged plan) runs K times, at the boundary.
    settings = {"agent_horizon": 5.11, "agent_timestep": 0.01, "robust_mass": [0.9, 1.1]}
    K = 4
    fits = MAX_ROLLOUT_STEPS // 512 // K - 1  # (N + 1) K rollouts of 512 knots
    _agent("mppi", **settings, robust_repetitions=K, mppi_trajectories=fits).close()
    with pytest.raises(OutOfRangeError, match=f"{(fits + 2) * K} candidates x 512 knots"):
        _agent("mppi", **settings, robust_repetitions=K, mppi_trajectories=fits + 1)
    # Robust sampling: N candidates, and its n re-ranked ones on its K copies.
    cls = PLANNERS["robust_sampling"]
    from recede.server.engine.planners.sampling import SamplingSettings

    robust = cls.settings_type(repetitions=3, candidates=5, sampling=SamplingSettings(
        trajectories=20))
    assert cls.candidates(robust) == 20 + 5 * 3


# -- cross entropy --------------------------------------------------------------------------------


def test_cross_entropy_refits_mean_and_variance_to_the_elites():
    agent = _agent("cross_entropy", cross_entropy_trajectories=6, cross_entropy_n_elite=3)
    planner = agent.planner
    candidates = np.random.default_rng(0).normal(size=(6, 10, 2))
    plan, index = planner.update_nominal(candidates, np.array([5, 1, np.inf, 2, 0.5, 9.0]))
    elites = candidates[[4, 1, 3]]
    assert index is None
    np.testing.assert_allclose(plan, elites.mean(axis=0), rtol=0, atol=_TOL)
    np.testing.assert_allclose(planner.variance, elites.var(axis=0, ddof=1), rtol=0, atol=_TOL)
    # Failed candidates are never elites, even when fewer than n_elite did not fail.
    plan, _ = planner.update_nominal(candidates, np.array([np.inf, 3, np.inf, np.inf, 2, np.inf]))
    np.testing.assert_allclose(plan, candidates[[1, 4]].mean(axis=0), rtol=0, atol=_TOL)
    np.testing.assert_allclose(planner.variance, candidates[[1, 4]].var(axis=0, ddof=1),
                               rtol=0, atol=_TOL)
    # Ties are broken by the candidate's index (the nominal first), whatever the batch's size.
    many = _agent("cross_entropy", cross_entropy_trajectories=64, cross_entropy_n_elite=3).planner
    tied = np.random.default_rng(1).normal(size=(64, 10, 2))
    plan, _ = many.update_nominal(tied, np.tile([1.0, 2.0], 32))
    np.testing.assert_allclose(plan, tied[[0, 2, 4]].mean(axis=0), rtol=0, atol=_TOL)
    # Every candidate failed: the plan is the nominal (row 0), reported as candidate 0.
    before = planner.variance.copy()
    plan, index = planner.update_nominal(candidates, np.full(6, np.inf))
    np.testing.assert_array_equal(plan, candidates[0])
    assert index == 0
    np.testing.assert_array_equal(planner.variance, before)
    # One elite: the mean is that candidate and the variance is kept.
    before = planner.variance.copy()
    plan, _ = planner.update_nominal(candidates, np.array([np.inf] * 5 + [1.0]))
    np.testing.assert_array_equal(plan, candidates[5])
    np.testing.assert_array_equal(planner.variance, before)


def test_cross_entropy_noise_is_the_elite_std_floored_per_candidate():
    # Candidates 1..999 explore (floor 0.2 = exploration), the rest have floor std_min = 0.05.
    # Noise is in action units: actuator 1's range is twice actuator 0's, its std is not.
    agent = _agent("cross_entropy", cross_entropy_trajectories=4000, cross_entropy_exploration=0.2,
                   cross_entropy_std_min=0.05, cross_entropy_explore_fraction=0.25)
    planner = agent.planner
    planner.variance = np.tile([0.15**2, 0.01**2], (planner.settings.spline_points, 1))
    values = planner.sample_candidates(np.zeros((planner.settings.spline_points, 2)))
    np.testing.assert_array_equal(values[0], 0.0)
    # About 10^4 draws per group and actuator: the sample std is within 3 % (4 sigma).
    np.testing.assert_allclose(values[1:1000].std(axis=(0, 1)), [0.2, 0.2], rtol=0.03)
    np.testing.assert_allclose(values[1000:].std(axis=(0, 1)), [0.15, 0.05], rtol=0.03)


def test_cross_entropy_settings():
    # MJPC's, but for the noise (0.1 and 0.01) and the interpolation (zero-order): with those
    # the cart-pole failed on 10 of 10 seeds.
    s = CrossEntropySettings()
    assert (s.trajectories, s.exploration, s.std_min, s.explore_fraction, s.representation) == (
        10, 0.3, 0.3, 0.0, 2)
    assert s.elites == 2  # max(N / 10, 2)
    assert CrossEntropySettings(trajectories=50).elites == 5
    assert CrossEntropySettings(trajectories=10, n_elite=30).elites == 10  # at most N


def test_cross_entropy_reset_restarts_the_variance():
    agent = _agent("cross_entropy", cross_entropy_exploration=0.3)
    np.testing.assert_array_equal(agent.planner.variance, 0.09)
    for _ in range(3):
        agent.planner_step()
    assert not np.allclose(agent.planner.variance, 0.09)
    agent.planner.reset()
    np.testing.assert_array_equal(agent.planner.variance, 0.09)


# -- MPPI -----------------------------------------------------------------------------------------


def test_mppi_weights_follow_the_normalised_formula():
    returns = np.array([1.0, 2.0, np.inf, 4.0])
    spread = np.sqrt(((1 - 7 / 3) ** 2 + (2 - 7 / 3) ** 2 + (4 - 7 / 3) ** 2) / 3)  # of 1, 2, 4
    raw = np.exp(-np.array([0.0, 1.0, 3.0]) / (0.5 * spread))
    expected = np.insert(raw / raw.sum(), 2, 0.0)  # the failed candidate weighs nothing
    np.testing.assert_allclose(mppi_weights(returns, 0.5), expected, rtol=1e-14)


def test_mppi_weights_ignore_the_scale_and_offset_of_the_cost():
    returns = np.random.default_rng(1).exponential(size=12)
    for scale, offset in ((1e-4, 0.0), (3.0, 50.0), (1e5, -7.0)):
        np.testing.assert_allclose(mppi_weights(scale * returns + offset, 0.5),
                                   mppi_weights(returns, 0.5), rtol=1e-9)


def test_mppi_weights_limits():
    returns = np.array([3.0, 1.0, 2.0, np.inf])
    np.testing.assert_allclose(mppi_weights(returns, 1e-3), [0, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(mppi_weights(returns, 1e6), [1 / 3, 1 / 3, 1 / 3, 0], rtol=1e-5)
    np.testing.assert_array_equal(mppi_weights(np.full(4, 2.0), 0.5), 0.25)
    np.testing.assert_array_equal(mppi_weights(np.full(3, np.inf), 0.5), 0.0)


def test_mppi_plan_is_the_weighted_average_of_the_candidates():
    agent = _agent("mppi", mppi_temperature=0.7)
    candidates = np.random.default_rng(2).normal(size=(5, 10, 2))
    returns = np.array([4.0, 1.0, np.inf, 2.0, 3.0])
    plan, index = agent.planner.update_nominal(candidates, returns)
    w = mppi_weights(returns, 0.7)
    assert index is None
    np.testing.assert_allclose(plan, sum(w[i] * candidates[i] for i in range(5)), atol=_TOL)
    # Every candidate failed: the nominal stays.
    plan, index = agent.planner.update_nominal(candidates, np.full(5, np.inf))
    assert index == 0 and np.array_equal(plan, candidates[0])


def test_mppi_noise_scales_with_half_the_control_range():
    agent = _agent("mppi", mppi_trajectories=4000, mppi_exploration=0.1)
    values = agent.planner.sample_candidates(np.zeros((10, 2)))
    # 40000 draws per actuator: within 2 % (about 6 sigma) of 0.1 * 1 and 0.1 * 2.
    np.testing.assert_allclose(values[1:].std(axis=(0, 1)), [0.1, 0.2], rtol=0.02)


# -- sample gradient ------------------------------------------------------------------------------


def test_nes_utilities():
    # n = 4: max(0, log 3 - log k) for k = 1..4, normalised, less 1/4.
    raw = np.array([np.log(3), np.log(1.5), 0.0, 0.0])
    np.testing.assert_allclose(nes_utilities(4), raw / raw.sum() - 0.25, rtol=1e-14)
    for n in (1, 2, 7, 30):
        u = nes_utilities(n)
        assert abs(u.sum()) < 1e-12 and np.all(np.diff(u) <= 0)


def test_sample_gradient_steps_toward_the_better_samples():
    # Returns linear in the perturbation, J = g . delta: better samples lie along -g, and the
    # gradient candidates must move that way, by step / sigma times the shaped direction.
    agent = _agent("sample_gradient", sample_gradient_samples=12, sample_gradient_trajectories=2,
                   sample_gradient_exploration=0.05)
    planner = agent.planner
    rng = np.random.default_rng(3)
    theta = np.full((10, 2), 0.1)
    candidates = theta + 0.5 * rng.normal(size=(12, 10, 2))  # wide: the longest step leaves
    candidates[0] = theta                                      # the control range
    g = rng.normal(size=(10, 2))
    returns = np.einsum("ksu,su->k", candidates - theta, g)
    plan, index = planner.update_nominal(candidates, returns)
    assert index == int(np.argmin(returns))
    d = planner._direction
    assert np.sum(d * g) < 0  # a descent direction
    n = 10  # noisy candidates, the nominal included
    ranks = np.argsort(np.argsort(returns[:n], kind="stable"), kind="stable")
    expected = np.tensordot(nes_utilities(n)[ranks], candidates[:n] - theta, axes=1) / n
    np.testing.assert_allclose(d, expected, atol=_TOL)
    steps = np.array([2.0, 1e-3])[:, None, None] / 0.05
    np.testing.assert_allclose(planner._gradient_values,
                               np.clip(theta + steps * expected, [-1, -2], [1, 2]), atol=_TOL)
    # The longest step leaves the control range on both sides: the candidates stay inside it.
    unclipped = theta + steps[0] * expected
    assert (unclipped < [-1, -2]).any() and (unclipped > [1, 2]).any()
    assert (planner._gradient_values[0] == [-1, -2]).any()
    assert (planner._gradient_values[0] == [1, 2]).any()


def test_sample_gradient_ranks_tied_returns_by_candidate_index():
    # 40 samples (beyond numpy's small-array insertion sort): tied returns are ranked in the
    # candidates' order, so the direction does not depend on the sort's algorithm.
    agent = _agent("sample_gradient", sample_gradient_samples=41, sample_gradient_trajectories=1,
                   sample_gradient_exploration=0.05)
    planner = agent.planner
    rng = np.random.default_rng(5)
    theta = np.zeros((10, 2))
    candidates = theta + 0.05 * rng.normal(size=(41, 10, 2))
    candidates[0] = theta
    returns = np.tile([1.0, 2.0], 21)[:41]
    planner.update_nominal(candidates, returns)
    n = 40
    ranks = np.empty(n, dtype=int)
    ranks[[*range(0, n, 2), *range(1, n, 2)]] = np.arange(n)  # the 1.0s first, in order
    expected = np.tensordot(nes_utilities(n)[ranks], candidates[:n] - theta, axes=1) / n
    np.testing.assert_allclose(planner._direction, expected, atol=_TOL)


def test_sample_gradient_with_no_exploration_builds_no_gradient():
    agent = _agent("sample_gradient", sample_gradient_samples=6, sample_gradient_trajectories=2,
                   sample_gradient_exploration=0.0)
    agent.planner_step()
    agent.planner_step()
    assert agent.planner._gradient_values is None and agent.planner._direction is None
    assert np.isfinite(agent.stats.best_return)


def test_sample_gradient_filter_mixes_the_previous_direction():
    agent = _agent("sample_gradient", sample_gradient_samples=6, sample_gradient_trajectories=1,
                   sample_gradient_filter=0.25, sample_gradient_exploration=0.1)
    planner = agent.planner
    rng = np.random.default_rng(4)
    theta = np.zeros((10, 2))
    first = theta + 0.01 * rng.normal(size=(6, 10, 2))
    second = theta + 0.01 * rng.normal(size=(6, 10, 2))
    first[0] = second[0] = theta
    planner.update_nominal(first, rng.normal(size=6))
    d1 = planner._direction.copy()
    planner.update_nominal(second, rng.normal(size=6))
    d2 = planner._direction
    np.testing.assert_allclose(planner._gradient_values[0],
                               theta + 2.0 / 0.1 * (0.25 * d2 + 0.75 * d1), atol=_TOL)


@pytest.mark.parametrize(("samples", "trajectories", "G"), [(8, 3, 3), (6, 1, 1), (4, 10, 3)])
def test_gradient_candidates_are_resampled_into_the_next_iteration(monkeypatch, samples,
                                                                   trajectories, G):
    # G = min(trajectories, samples - 1) gradient candidates, the last of the batch.
    agent = _agent("sample_gradient", sample_gradient_samples=samples,
                   sample_gradient_trajectories=trajectories)
    planner = agent.planner
    built_at = agent.state.time
    agent.planner_step()
    # They were built at the nodes of the iteration's start.
    nodes = built_at + planner._knots.node_offsets
    np.testing.assert_allclose(planner._gradient_nodes, nodes, atol=_TOL)
    values = planner._gradient_values.copy()
    assert len(values) == G
    for _ in range(3):
        agent.step()
    seen = {}
    original = planner.update_nominal

    def spy(candidates, returns):
        seen["candidates"] = candidates.copy()
        return original(candidates, returns)

    monkeypatch.setattr(planner, "update_nominal", spy)
    agent.planner_step()
    # Oracle: each old gradient candidate as a spline policy, read at the new nodes.
    new_nodes = agent.state.time + planner._knots.node_offsets
    lo, hi = planner.problem.ctrl_lower, planner.problem.ctrl_upper
    for j in range(G):
        resampled = SplinePolicy(nodes, values[j], 2, lo, hi).actions(new_nodes)
        np.testing.assert_allclose(seen["candidates"][samples - G + j], resampled, atol=_TOL)


def test_sample_gradient_without_gradient_candidates_is_sampling_in_action_units():
    agent = _agent("sample_gradient", sample_gradient_samples=4000,
                   sample_gradient_trajectories=0, sample_gradient_exploration=0.1)
    values = agent.planner.sample_candidates(np.zeros((10, 2)))
    np.testing.assert_allclose(values[1:].std(axis=(0, 1)), [0.1, 0.1], rtol=0.02)
    agent.planner_step()
    assert agent.planner._gradient_values is None


# -- predictive sampling's sliding plan -----------------------------------------------------------


def _sliding(representation, points):
    return _agent("sampling", sampling_sliding_plan=1, sampling_representation=representation,
                  sampling_spline_points=points)


def _set_plan(planner, times, values):
    p = planner.problem
    planner._adopt(SplinePolicy(times, values, planner.settings.representation,
                                p.ctrl_lower, p.ctrl_upper))


def test_sliding_plan_from_no_plan_starts_with_a_zero_node():
    # Cubic, 6 nodes over a 0.5 s horizon: 4 extra nodes, so 0.5 / (6 - 4) = 0.25 s apart.
    planner = _sliding(2, 6).planner
    _set_plan(planner, [], np.zeros((0, 2)))
    offsets, values = planner.nominal(0.3)
    np.testing.assert_allclose(offsets, [0, 0.25, 0.5, 0.75, 1.0, 1.25], atol=_TOL)
    np.testing.assert_array_equal(values, 0.0)
    # After a reset the held action is one node at t = 0 (as MJPC's home action): it is kept.
    planner.reset(np.array([0.2, -0.4]))
    offsets, values = planner.nominal(0.3)
    np.testing.assert_allclose(offsets + 0.3, [0, 0.25, 0.5, 0.75, 1.0, 1.25], atol=_TOL)
    np.testing.assert_array_equal(values, np.tile([0.2, -0.4], (6, 1)))


@pytest.mark.parametrize(("representation", "time", "kept", "spacing"), [
    (2, 0.6, [0.25, 0.5, 0.75, 1.0, 1.25], 0.25),  # cubic keeps one node before the last <= t
    (1, 0.6, [0.5, 0.75, 1.0, 1.25], 0.5 / 4),
    (0, 0.6, [0.5, 0.75, 1.0, 1.25], 0.5 / 5),
    (2, 0.2, [0.0, 0.25, 0.5, 0.75, 1.0, 1.25], 0.25),  # nothing to discard
])
def test_sliding_plan_keeps_nodes_and_appends_copies_of_the_last(representation, time, kept,
                                                                 spacing):
    planner = _sliding(representation, 6).planner
    times = np.array([0.0, 0.25, 0.5, 0.75, 1.0, 1.25])
    values = np.random.default_rng(5).uniform(-0.5, 0.5, (6, 2))
    _set_plan(planner, times, values)
    offsets, nominal = planner.nominal(time)
    first = 6 - len(kept)
    appended = kept[-1] + spacing * np.arange(1, 7 - len(kept))
    np.testing.assert_allclose(offsets + time, np.concatenate([kept, appended]), atol=_TOL)
    np.testing.assert_array_equal(nominal[:len(kept)], values[first:])
    np.testing.assert_array_equal(nominal[len(kept):], np.repeat(values[-1:], first, axis=0))


def test_sliding_plan_shifts_a_plan_from_the_future_to_now():
    planner = _sliding(2, 4).planner
    values = np.random.default_rng(6).uniform(-0.5, 0.5, (4, 2))
    _set_plan(planner, [1.0, 1.2, 1.4, 1.6], values)
    offsets, nominal = planner.nominal(0.3)
    np.testing.assert_allclose(offsets, [0, 0.2, 0.4, 0.6], atol=_TOL)
    np.testing.assert_array_equal(nominal, values)


def test_sliding_plan_with_too_few_nodes_spaces_them_a_horizon_apart():
    planner = _sliding(2, 3).planner  # 3 <= 4 extra nodes: spaced by the horizon, 0.5 s
    offsets, _ = planner.nominal(0.0)
    np.testing.assert_allclose(offsets, [0, 0.5, 1.0], atol=_TOL)


def test_sliding_plan_publishes_on_its_kept_nodes():
    agent = _sliding(2, 6)
    agent.planner_step()
    before = agent.planner.policy.times.copy()
    for _ in range(30):  # to t = 0.3: nodes 0 and 0.25 still shape the cubic plan
        agent.step()
    agent.planner_step()
    np.testing.assert_allclose(agent.planner.policy.times, before, atol=_TOL)
    for _ in range(30):  # to t = 0.6: node 0 is dropped, one is appended
        agent.step()
    agent.planner_step()
    np.testing.assert_allclose(agent.planner.policy.times, np.append(before[1:], 1.5), atol=_TOL)


# -- iLQS -----------------------------------------------------------------------------------------


def test_ilqs_reads_sampling_and_ilqg_settings_and_no_others():
    agent = _agent("ilqs", ilqg_num_rollouts=3, sampling_exploration=0.2)
    settings = agent.planner.settings
    assert settings.sampling.trajectories == 8  # the task file's sampling_trajectories
    assert settings.sampling.exploration == (0.2,) and settings.ilqg.num_rollouts == 3
    assert agent.planner.sampling.settings is settings.sampling
    assert agent.planner.ilqg.settings is settings.ilqg
    assert type(agent.planner).candidates(settings) == 8 + 1 + 2 * 3
    with pytest.raises(InvalidArgumentError, match="belongs to the 'gradient_.' settings, but "
                       "the planner is 'ilqs' .settings 'ilqs_.', 'sampling_.', 'ilqg_.'."):
        _agent("ilqs", gradient_trajectories=3)
    with pytest.raises(InvalidArgumentError, match="the planner is 'sampling'"):
        _agent("sampling", ilqg_num_rollouts=3)


def test_ilqs_fits_ilqgs_actions_onto_samplings_spline():
    # A plan the spline represents exactly comes back node for node; any other is the
    # least-squares fit (the normal equations hold where no node is clamped).
    agent = _agent("ilqs")
    planner, p = agent.planner, agent.planner.problem
    nodes = agent.state.time + planner.sampling._knots.node_offsets
    values = np.random.default_rng(7).uniform(-0.5, 0.5, (len(nodes), 2))
    planner.ilqg._adopt(SplinePolicy(nodes, values, 2, p.ctrl_lower, p.ctrl_upper))
    planner._ilqg_as_spline(agent.state, agent.config)
    np.testing.assert_allclose(planner.sampling.policy.values, values, atol=1e-9)
    times = agent.state.time + np.arange(p.horizon_steps) * p.timestep
    wiggle = SplinePolicy(times, 0.3 * np.sin(7 * times)[:, None] * [1, 1], 1, p.ctrl_lower,
                          p.ctrl_upper)
    planner.ilqg._adopt(wiggle)
    planner._ilqg_as_spline(agent.state, agent.config)
    M, u = planner.sampling._knots.matrix, wiggle.actions(times[:-1])
    theta = planner.sampling.policy.values
    np.testing.assert_allclose(M.T @ (M @ theta - u), 0.0, atol=1e-9)


def test_ilqs_previous_policy_in_all_four_switches():
    # MJPC's case: use_previous returns the policy before the last iteration, whichever of the
    # two planners was active before and after it. Sampling with no noise cannot improve, so
    # iLQG takes over; when the position stops counting, sampling's wider noise beats iLQG's
    # plan (its control effort) and takes over, and then iLQG again (seen at seed 1).
    agent = _agent("ilqs", seed=1)
    planner = agent.planner
    seen = []
    times = (0.0, 0.07, 0.21, 0.6)
    quiet, loud = np.zeros_like(planner.sampling._noise_scale), planner.sampling._noise_scale * 3
    for k in range(10):
        if k == 3:
            planner.sampling._noise_scale = quiet
        if k == 7:
            planner.sampling._noise_scale = loud
            agent.set_cost_weights({"Position": 0.0})
        before = [agent.get_action(time=agent.state.time + t) for t in times]
        previous = planner.active
        agent.planner_step()
        seen.append((previous, planner.active))
        for t, a in zip(times, before, strict=True):
            np.testing.assert_array_equal(
                agent.get_action(time=agent.state.time + t, use_previous_policy=True), a)
        inner = planner.sampling if planner.active == "sampling" else planner.ilqg
        assert planner.policy is inner.policy
        for _ in range(2):
            agent.step()
    assert set(seen) == {("sampling", "sampling"), ("sampling", "ilqg"), ("ilqg", "ilqg"),
                         ("ilqg", "sampling")}, seen


def _scripted(inner, best: float, nominal: float, winner: int, publish: bool):
    """Makes ``inner.optimize`` report the given returns (publishing a fresh copy of its plan)."""
    def optimize(start, config):
        if publish:
            inner._publish(copy.copy(inner.policy), None, None)
        return IterationStats(iteration=1, best_return=best, nominal_return=nominal,
                              improvement=max(nominal - best, 0.0), winner=winner, failed=0,
                              rollouts=1, rollout_seconds=0.0, total_seconds=0.0, phases={})
    inner.optimize = optimize


@pytest.mark.parametrize(("sampling", "ilqg", "active"), [
    # (sampling's best, nominal, winner), (iLQG's best, nominal): which planner ends active.
    ((0.9, 1.0, 2), (0.5, 1.0), "sampling"),  # a noisy candidate beat the nominal: sampling
    ((1.0, 1.0, 2), (0.5, 1.0), "ilqg"),      # a tie is no improvement: iLQG runs, and wins
    ((0.9, 1.0, 0), (0.5, 1.0), "ilqg"),      # the nominal won: iLQG runs
    ((1.0, 1.0, 0), (1.0, 1.0), "sampling"),  # iLQG tying sampling's best does not switch
    ((1.0, 1.0, 0), (0.999, 1.0), "ilqg"),    # beating it does
])
def test_ilqs_switches_from_sampling_at_its_boundaries(sampling, ilqg, active):
    agent = _agent("ilqs")
    planner = agent.planner
    assert planner.active == "sampling"
    _scripted(planner.sampling, *sampling, publish=True)
    _scripted(planner.ilqg, *ilqg, 0, publish=True)
    agent.planner_step()
    assert planner.active == active
    inner = planner.sampling if active == "sampling" else planner.ilqg
    assert planner.policy is inner.policy  # the active planner's policy is the published one


def test_ilqs_keeps_ilqg_active_unless_it_fails_to_improve_its_own_nominal():
    agent = _agent("ilqs")
    planner = agent.planner
    planner.active = "ilqg"
    planner._ilqg_as_spline = lambda start, config: 1.0  # the reference: iLQG's plan as a spline
    _scripted(planner.sampling, 1.0, 1.0, 0, publish=True)  # sampling no better
    _scripted(planner.ilqg, 0.8, 0.9, 0, publish=True)
    agent.planner_step()
    assert planner.active == "ilqg"
    _scripted(planner.sampling, 0.7, 1.0, 3, publish=True)  # a noisy candidate beats 1.0
    agent.planner_step()
    assert planner.active == "sampling"


# -- MJPC's particle test: from rest, horizon 2.5 s at 0.1 s -------------------------------------

# MJPC's sampling test plans 1000 iterations from a fixed state with 0.01 exploration and 11
# spline points; its derivative tests reach the goal within about a centimetre in tens.
PARTICLE = {"agent_horizon": 2.5, "agent_timestep": 0.1}
PARTICLE_SETTINGS = {
    "sampling": {"sampling_spline_points": 11, "sampling_exploration": 0.01},
    "cross_entropy": {"cross_entropy_spline_points": 11, "cross_entropy_exploration": 0.1,
                      "cross_entropy_std_min": 0.01},  # MJPC's noise, for the fine search
    "mppi": {"mppi_spline_points": 11, "mppi_exploration": 0.01},
    "sample_gradient": {"sample_gradient_spline_points": 11,
                        "sample_gradient_exploration": 0.01},
    "ilqs": {"sampling_spline_points": 11, "sampling_exploration": 0.01},
    # Robust sampling's default wrenches (0.1 N on a 1 kg particle) push its re-ranked plans
    # about; the fine search is sampling's, as MJPC's test runs it without perturbations.
    "robust_sampling": {"sampling_spline_points": 11, "sampling_exploration": 0.01,
                        "robust_xfrc": 0.01},
}
DERIVATIVE = [n for n in NAMES if PLANNERS[n].differentiable and n != "ilqs"]
SAMPLING_TYPE = [n for n in NAMES if n not in DERIVATIVE and n != "ilqs"]


def _particle(planner):
    agent = Agent("particle", planner=planner, seed=0, nthread=0,
                  settings=PARTICLE | PARTICLE_SETTINGS.get(planner, {}))
    agent.set_state(qvel=[0.0, 0.0])  # from rest at the home position
    return agent


def _final_error(agent):
    traj = agent.best_trajectory()
    goal = agent.state.mocap_pos[0, :2]
    nq = agent.model.nq
    return max(np.abs(traj.states[-1, :nq] - goal).max(), np.abs(traj.states[-1, nq:]).max())


@pytest.mark.slow
@pytest.mark.parametrize("planner", SAMPLING_TYPE)
def test_sampling_planners_reach_the_particle_goal(planner):
    agent = _particle(planner)
    assert agent.settings.horizon_steps == 26
    agent.planner_step(1000)
    assert _final_error(agent) < 0.1


@pytest.mark.parametrize("planner", DERIVATIVE)
def test_derivative_planners_reach_the_particle_goal(planner):
    agent = _particle(planner)
    agent.planner_step(50)
    assert _final_error(agent) < 1e-2


@pytest.mark.slow
def test_ilqs_reaches_the_particle_goal():
    # Sampling first, then iLQG once sampling stops improving: within 1e-2 after 250
    # iterations (4e-4 when this test was written; 0.06 after 50).
    agent = _particle("ilqs")
    agent.planner_step(250)
    assert _final_error(agent) < 1e-2


# -- cartpole swing-up in closed loop --------------------------------------------------------------

# The task's own planner (sampling) is covered in test_closed_loop; cross entropy, MPPI and iLQS
# run at their defaults (iLQS reads the task's sampling_* settings), sample gradient with the
# task's sampling settings translated (16 candidates, noise 0.5 of the range's half; the range is
# [-1, 1], so 0.5 in action units). Gradient descent and iLQG are not suited: hanging straight
# down at rest is a stationary point of the return (the gradient is zero by symmetry), and they
# never move. The planner bench runs these over 10 seeds; here two of them.
CARTPOLE = {
    "cross_entropy": {},
    "mppi": {},
    "sample_gradient": {"sample_gradient_samples": 16, "sample_gradient_exploration": 0.5},
    "ilqs": {},
}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("planner", sorted(CARTPOLE))
def test_cartpole_swings_up_in_closed_loop(planner, seed):
    agent = Agent("cartpole", planner=planner, seed=seed, settings=CARTPOLE[planner] or None)
    seeded_start(agent, seed)
    result = run_closed_loop(agent, duration=6.0)
    assert result.success.success, result.success.reason
    assert result.final_cost < 0.01 * result.log.cost[0]


def test_a_plugin_may_share_only_registered_settings_prefixes():
    from recede.server.engine.planners import BUILTIN_PLANNERS, NO_INDEX, _check_plugin

    def plugin(shared):
        return type("Shared", (PLANNERS["mppi"],), dict(
            name="shared", prefix="shared", index=NO_INDEX, shared_prefixes=shared))

    assert _check_plugin(plugin(("sampling",)), BUILTIN_PLANNERS).shared_prefixes == ("sampling",)
    for bad in (("nosuch",), ("shared",)):
        with pytest.raises(ValueError, match=f"shared settings prefix '{bad[0]}' is no other"):
            _check_plugin(plugin(bad), BUILTIN_PLANNERS)


def test_shared_settings_are_reported_where_settings_are_listed():
    # iLQS has no ilqs_* settings of its own: GetPlannerSettings and ListPlanners list the
    # sampling_* and ilqg_* ones it reads, with their values and docs.
    from recede.server.engine.agent import Agent
    from recede.server.engine.planners import documented_settings

    with Agent("cartpole", planner="ilqs", settings={"sampling_trajectories": 7}) as agent:
        listed = agent.planner_settings()
    assert listed["sampling_trajectories"] == (7.0,) and "ilqg_num_rollouts" in listed
    names = {d.name for d in documented_settings(PLANNERS["ilqs"])}
    assert {"sampling_trajectories", "ilqg_num_rollouts"} <= names


@pytest.mark.parametrize(("trajectories", "n_elite", "elites"), [
    (10, 0, 2),    # max(10 // 10, 2)
    (19, 0, 2),    # 19 // 10 = 1: at least 2
    (20, 0, 2),
    (30, 0, 3),
    (35, 0, 3),    # whole candidates: 35 // 10
    (2, 0, 2),     # as many as the candidates
    (10, 1, 1),    # one, as given
    (10, 4, 4),    # given
    (10, 11, 10),  # at most N
    (3, 5, 3),
])
def test_the_elite_count_at_its_boundaries(trajectories, n_elite, elites):
    got = CrossEntropySettings(trajectories=trajectories, n_elite=n_elite).elites
    assert got == elites and isinstance(got, int)


def test_a_kept_policy_keeps_the_stamp_of_the_iteration_that_published_it():
    # An iteration that publishes nothing (iLQS when neither part improved) leaves the record
    # as it was: the policy streams and GetPolicy then report the publishing iteration and
    # time, not the later iteration's.
    agent = _agent("ilqs")
    planner = agent.planner
    _scripted(planner.sampling, 0.9, 1.0, 2, publish=True)
    agent.planner_step()
    first = agent.stamped_policy()
    assert first.iteration == 1 and first.published > 0
    _scripted(planner.sampling, 1.0, 1.0, 0, publish=False)
    _scripted(planner.ilqg, 1.0, 1.0, 0, publish=False)
    stats = agent.planner_step()
    assert stats.iteration == 2
    assert agent.stamped_policy() is first


def test_a_new_plans_rollout_is_stacked_after_the_candidates_whole():
    # CE and MPPI publish a plan none of the candidates is; its own rollout joins the batch the
    # candidate traces are read from: every per-knot array concatenated, the constant task state
    # the first batch's, all of it copied.
    from recede.server.engine.planners.base import stack_rollouts
    from recede.server.engine.task import Rollout

    rng = np.random.default_rng(0)
    T = 4

    def batch(B: int, mocap_pos: np.ndarray) -> Rollout:
        return Rollout(time=rng.random((B, T)), qpos=rng.random((B, T, 2)),
                       qvel=rng.random((B, T, 2)), act=rng.random((B, T, 1)),
                       ctrl=rng.random((B, T, 2)), sensordata=rng.random((B, T, 5)),
                       mocap_pos=mocap_pos, mocap_quat=rng.random((1, 4)),
                       userdata=rng.random(2), sensor_slices={"s": slice(1, 3)})

    goal = rng.random((1, 3))
    first, second = batch(3, goal), batch(1, rng.random((1, 3)))
    stacked = stack_rollouts(first, second)
    assert stacked.shape == (4, T)
    for name in ("time", "qpos", "qvel", "act", "ctrl", "sensordata"):
        np.testing.assert_array_equal(getattr(stacked, name), np.concatenate(
            [getattr(first, name), getattr(second, name)]), err_msg=name)
    for name in ("mocap_pos", "mocap_quat", "userdata"):
        np.testing.assert_array_equal(getattr(stacked, name)[3, T - 1],
                                      getattr(first, name)[0, 0], err_msg=name)
    np.testing.assert_array_equal(stacked.sensor("s"), stacked.sensordata[..., 1:3])
    first.qpos[0, 0, 0] = -7.0  # the first batch's buffers, reused by the next iteration
    goal[0, 0] = -7.0  # and its constant task state
    assert stacked.qpos[0, 0, 0] != -7.0 and stacked.mocap_pos[0, 0, 0, 0] != -7.0
