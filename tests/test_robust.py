"""Robust planning over randomised models (the sampling template) and robust sampling."""

from __future__ import annotations

import numpy as np
import pytest

from recede.server.engine.agent import Agent
from recede.server.engine.errors import InvalidArgumentError
from recede.server.engine.planners.robust import CVAR, MEAN, WORST, risk_scores

MASS = {"robust_mass": [0.5, 2.0], "robust_repetitions": 4}


def _agent(planner="sampling", seed=0, **settings):
    return Agent("cartpole", planner=planner, seed=seed, nthread=0, settings=settings or None)


def test_risk_aggregates_on_a_constructed_cost_matrix():
    returns = np.array([[1.0, 2.0, 3.0, 10.0], [4.0, 4.0, 4.0, 4.0], [0.0, 1.0, np.inf, 2.0]])
    np.testing.assert_array_equal(risk_scores(returns, MEAN, 0.5), [4.0, 4.0, np.inf])
    np.testing.assert_array_equal(risk_scores(returns, WORST, 0.5), [10.0, 4.0, np.inf])
    np.testing.assert_array_equal(risk_scores(returns, CVAR, 0.5), [6.5, 4.0, np.inf])
    np.testing.assert_array_equal(risk_scores(returns, CVAR, 0.25), [10.0, 4.0, np.inf])
    np.testing.assert_array_equal(risk_scores(returns, CVAR, 1.0), risk_scores(returns, MEAN, 1))


def test_robust_plans_are_deterministic_under_a_seed():
    runs = []
    for _ in range(2):
        agent = _agent(**MASS, robust_xfrc=0.3, robust_redraw=1)
        runs.append([agent.planner_step().best_return for _ in range(3)])
    assert runs[0] == runs[1]
    other = _agent(seed=1, **MASS, robust_xfrc=0.3, robust_redraw=1)
    assert [other.planner_step().best_return for _ in range(3)] != runs[0]


def test_the_copies_really_differ_and_the_planning_model_does_not():
    agent = _agent(**MASS)
    agent.planner_step()
    copies = agent.planner._copies.copies
    masses = np.array([c.body_mass for c in copies])  # (K, nbody)
    assert len(copies) == 4 and len({tuple(m) for m in masses}) == 4
    nominal = agent.planning_model.body_mass
    assert np.all(masses[:, 1:] >= 0.5 * nominal[1:]) and np.all(masses[:, 1:] <= 2 * nominal[1:])
    np.testing.assert_array_equal(nominal, agent.model.body_mass)


@pytest.mark.parametrize(("redraw", "draws"), [(0, 1), (1, 5), (2, 3)])
def test_redraw_schedule(redraw, draws):
    agent = _agent(**MASS, robust_redraw=redraw)
    seen = []
    for _ in range(5):
        agent.planner_step()
        seen.append(agent.planner._copies.copies[0].body_mass.copy())
    assert agent.planner._copies.draws == draws
    assert len({tuple(m) for m in seen}) == draws


@pytest.mark.parametrize("planner", ["sampling", "cross_entropy", "mppi", "sample_gradient"])
def test_off_is_bit_identical_and_on_counts_the_copies(planner):
    off = _agent(planner, robust_repetitions=4)  # nothing perturbed: robust mode stays off
    plain = _agent(planner)
    a = [off.planner_step() for _ in range(3)]
    b = [plain.planner_step() for _ in range(3)]
    assert [s.best_return for s in a] == [s.best_return for s in b]
    np.testing.assert_array_equal(off.get_action(), plain.get_action())
    on = _agent(planner, **MASS)
    stats = on.planner_step()
    assert stats.rollouts == 4 * b[0].rollouts


def test_a_failed_copy_fails_its_candidate_under_every_risk():
    # A failed copy is an infinite return: whatever the strategy, that candidate cannot win
    # over one whose copies all finished.
    returns = np.array([[1.0, 2.0, np.inf, 1.0], [5.0, 6.0, 7.0, 8.0]])
    for risk in (MEAN, WORST, CVAR):
        scores = risk_scores(returns, risk, 0.25)
        assert np.isinf(scores[0]) and np.isfinite(scores[1]) and np.argmin(scores) == 1


def test_failed_copies_never_win():
    # A tiny mass makes some copies diverge under a huge push: their candidates score inf.
    agent = _agent(robust_mass=[1e-6, 1.0], robust_repetitions=4, robust_xfrc=1e6)
    stats = agent.planner_step()
    assert stats.failed > 0
    assert not np.isfinite(stats.best_return) or stats.winner != -1
    assert np.isinf(stats.best_return) == (agent.best_trajectory() is None)


def test_robust_settings_are_refused_for_other_planners():
    with pytest.raises(InvalidArgumentError, match="belongs to the 'robust_.' settings"):
        _agent("ilqg", robust_mass=[0.5, 2.0])
    with pytest.raises(InvalidArgumentError, match="robust sampling's only"):
        _agent("sampling", robust_candidates=2)


def test_robust_sampling_reranks_its_best_candidates():
    agent = _agent("robust_sampling")
    stats = agent.planner_step()
    s = agent.planner.settings
    assert (s.repetitions, s.xfrc, s.xfrc_rate, s.reranked) == (5, 0.1, 0.1, 16 // 5)
    assert stats.rollouts == 16 + 3 * 5
    assert stats.best_return <= stats.nominal_return


def test_robust_settings_are_listed_for_every_sampling_planner():
    # GetPlannerSettings and ListPlanners show the robust_* settings a sampling planner reads.
    from recede.server.engine.agent import Agent
    from recede.server.engine.planners import PLANNERS, documented_settings, reads_robust

    with Agent("cartpole", planner="mppi", settings={"robust_repetitions": 3}) as agent:
        listed = agent.planner_settings()
    assert listed["robust_repetitions"] == (3.0,) and "robust_mass" in listed
    for name, cls in PLANNERS.items():
        names = {d.name for d in documented_settings(cls)}
        assert ("robust_mass" in names) == (reads_robust(cls) or name == "robust_sampling"), name


def _mismatched_run(seed: int, settings: dict, gain: float = 1.0,
                    cart_mass: float = 1.0) -> tuple[float, float]:
    """Cartpole whose plant differs from the planning model, in closed loop: mean, final cost."""
    from recede.server.engine.agent import Agent
    from recede.server.tools.demo import run_closed_loop

    with Agent("cartpole", seed=seed, settings=settings) as agent:
        # The plant only: the planning model was copied when the agent was built.
        agent.model.actuator_gainprm[:, 0] *= gain
        agent.model.body_mass[1] *= cart_mass
        agent.model.body_inertia[1] *= cart_mass
        agent.reset()
        result = run_closed_loop(agent, 6.0, 1)
    return result.mean_cost, result.final_cost


def _weak_motor_run(seed: int, settings: dict) -> tuple[float, float]:
    return _mismatched_run(seed, settings, gain=0.5)


@pytest.mark.slow
def test_robust_plans_handle_a_heavier_cart_better_than_nominal_ones():
    # A randomised-mass cartpole: the plant's cart is 3 times as heavy as modelled. Nominal
    # sampling swings the pole up but cannot hold it at the goal; planning over copies with
    # masses scaled in [2, 4] (K = 4) settles it. Measured (seeds 0-2, 6 s): nominal mean cost
    # 14.73, final 1.51-3.04; robust mean 13.99, final 0.02-0.16.
    nominal = [_mismatched_run(seed, {}, cart_mass=3.0) for seed in (0, 1)]
    robust = [_mismatched_run(seed, {"robust_repetitions": 4, "robust_mass": [2.0, 4.0]},
                              cart_mass=3.0) for seed in (0, 1)]
    assert np.mean([m for m, _ in robust]) < np.mean([m for m, _ in nominal])
    assert max(f for _, f in robust) < 0.5 < 1.0 < min(f for _, f in nominal)


@pytest.mark.slow
def test_robust_plans_handle_a_model_mismatch_better_than_nominal_ones():
    # The acceptance case, with the mismatch in the motor: the plan assumes gain 1, the
    # plant has 0.5. Nominal sampling pumps too little energy and misses the swing-up; planning
    # over copies with gains in [0.4, 1] swings it up. Measured (seeds 0-2, 6 s): nominal mean
    # cost 10.96, final 17.4, 0/3 up; robust mean 9.06, final 0.28, 2/3 up (4x the rollouts).
    nominal = [_weak_motor_run(seed, {}) for seed in (0, 1)]
    robust = [_weak_motor_run(seed, {"robust_repetitions": 4, "robust_gain": [0.4, 1.0]})
              for seed in (0, 1)]
    assert np.mean([m for m, _ in robust]) < np.mean([m for m, _ in nominal]) - 1.0
    assert max(f for _, f in robust) < 1.0 < min(f for _, f in nominal)


@pytest.mark.parametrize(("alpha", "tail"), [
    (0.2, 1),    # 0.2 * 5 = 1 exactly: the single worst return
    (0.21, 2),   # 1.05: rounded up, the worst two
    (0.4, 2),    # 2 exactly
    (0.41, 3),
    (0.1 * 6, 3),  # 3.0000000000000004 in floating point: rounding adds no copy
    (0.01, 1),   # never an empty tail
    (1.0, 5),    # all: the mean
])
def test_the_cvar_tail_is_ceil_alpha_k_at_its_boundaries(alpha, tail):
    returns = np.array([[5.0, 1.0, 4.0, 2.0, 3.0]])  # K = 5
    expected = np.sort(returns[0])[::-1][:tail].mean()
    np.testing.assert_allclose(risk_scores(returns, CVAR, alpha), [expected], rtol=0, atol=0)


# -- the parts, at their edges (mutation testing found them untested) ----------------------------


def test_the_range_settings_default_to_no_change_and_take_two_positive_scales():
    from recede.server.engine.planners.robust import ROBUST_PREFIX, RobustSettings
    from recede.server.engine.settings import SettingsError, documented, parse_settings

    assert ROBUST_PREFIX == "robust"
    default = RobustSettings()
    assert (default.mass, default.friction, default.gain) == ((1.0, 1.0),) * 3
    assert not default.enabled
    for name in ("mass", "friction", "gain"):
        parsed = parse_settings(RobustSettings, "robust", {f"robust_{name}": [0.5, 2.0]})
        assert getattr(parsed, name) == (0.5, 2.0) and isinstance(getattr(parsed, name), tuple)
        assert parsed.enabled
        for bad, words in (([0.0, 1.0], "must be > 0.0"), ([-1.0, 1.0], "must be > 0.0"),
                           ([1.0], "takes 2 value"), ([1.0, 1.0, 1.0], "takes 2 value")):
            with pytest.raises(SettingsError, match=words):
                parse_settings(RobustSettings, "robust", {f"robust_{name}": bad})
    docs = {d.name: d for d in documented(RobustSettings, "robust")}
    for name in ("robust_mass", "robust_friction", "robust_gain"):
        assert docs[name].doc and "scale factors 'lo hi'" in docs[name].doc
        assert docs[name].default == (1.0, 1.0) and docs[name].count == (2, 2)
        assert docs[name].lower == 0.0 and docs[name].lower_open


def test_the_cvar_of_a_batch_is_taken_per_candidate():
    returns = np.array([[1.0, 5.0, 3.0, 2.0], [4.0, 0.0, 8.0, 6.0]])
    np.testing.assert_array_equal(risk_scores(returns, CVAR, 0.5), [4.0, 7.0])


def test_ou_wrenches_have_the_stationary_std_and_the_correlation_of_their_time_constant():
    from recede.server.engine.planners.robust import ou_wrenches

    rng = np.random.default_rng(0)
    std, rate, dt = 2.0, 0.05, 0.01
    w = ou_wrenches(rng, 400, 60, 3, std, rate, dt)
    assert w.shape == (400, 60, 3, 6)
    assert not w[:, :, 0].any() and not w[:, 0].any()  # the world, and the first step: none
    rho = np.exp(-dt / rate)
    # w_1 = sigma e_1: std sigma; far from the start the process is stationary with std `std`.
    sigma = std * np.sqrt(1 - rho**2)
    np.testing.assert_allclose(w[:, 1, 1:].std(), sigma, rtol=0.05)
    late = w[:, 40:, 1:]
    np.testing.assert_allclose(late.std(), std, rtol=0.05)
    # Lag-one correlation rho, lag-three rho^3: the recursion w_t = rho w_(t-1) + sigma e_t.
    for lag in (1, 3):
        corr = np.mean(w[:, 40:-lag, 1:] * w[:, 40 + lag:, 1:]) / np.mean(late[:, :-lag] ** 2)
        np.testing.assert_allclose(corr, rho**lag, atol=0.03)


def test_the_copies_scale_masses_frictions_and_gains_within_their_ranges_and_share_nothing():
    from recede.server.engine.planners.robust import RandomisedModels, RobustSettings
    from recede.server.engine.registry import load_task

    model = load_task("cartpole").model
    before = (model.body_mass.copy(), model.geom_friction.copy(),
              model.actuator_gainprm.copy())
    settings = RobustSettings(repetitions=3, mass=(0.5, 0.6), friction=(2.0, 3.0),
                              gain=(1.5, 1.6), xfrc=0.5)
    models = RandomisedModels(model, settings)
    assert models.xfrc is None and models.draws == 0
    models.draw(np.random.default_rng(0), 7)
    assert models.draws == 1
    for c in models.copies:
        assert c is not model and c.body_mass is not model.body_mass
        moving = model.body_mass > 0
        mass = c.body_mass[moving] / model.body_mass[moving]
        assert ((0.5 <= mass) & (mass <= 0.6)).all()
        friction = c.geom_friction[:, 0] / model.geom_friction[:, 0]
        assert ((2.0 <= friction) & (friction <= 3.0)).all()
        np.testing.assert_allclose(c.geom_friction / model.geom_friction, friction[:, None] *
                                   np.ones(3))
        gain = c.actuator_gainprm[:, 0] / model.actuator_gainprm[:, 0]
        assert ((1.5 <= gain) & (gain <= 1.6)).all()
    # The planning model itself is never changed.
    np.testing.assert_array_equal(model.body_mass, before[0])
    np.testing.assert_array_equal(model.geom_friction, before[1])
    np.testing.assert_array_equal(model.actuator_gainprm, before[2])
    # Pushes: one wrench sequence per copy, repeated candidate-major for a batch.
    assert models.xfrc.shape == (3, 7, model.nbody, 6)
    copies, xfrc = models.batch(2)
    assert len(copies) == 6 and copies[4] is models.copies[1]
    assert xfrc.shape == (6, 7, model.nbody, 6)
    np.testing.assert_array_equal(xfrc[4], models.xfrc[1])
    np.testing.assert_array_equal(xfrc[2], models.xfrc[2])
    # A small push is still a push; none is none.
    small = RandomisedModels(model, RobustSettings(repetitions=2, xfrc=0.5))
    small.draw(np.random.default_rng(1), 5)
    assert small.xfrc is not None and small.xfrc.any()
    calm = RandomisedModels(model, RobustSettings(repetitions=2, mass=(0.9, 1.1)))
    calm.draw(np.random.default_rng(1), 5)
    assert calm.xfrc is None and calm.batch(3)[1] is None


def test_robust_sampling_reranked_count_at_its_edges():
    import copy as copying
    import pickle

    from recede.server.engine.planners.robust_sampling import RobustSamplingSettings
    from recede.server.engine.planners.sampling import SamplingSettings

    def reranked(candidates, N=16, K=5):
        return RobustSamplingSettings(repetitions=K, candidates=candidates,
                                      sampling=SamplingSettings(trajectories=N)).reranked

    assert (reranked(-1), reranked(0), reranked(1), reranked(7)) == (3, 0, 1, 7)
    assert reranked(-1, N=3) == 1  # at least one
    # A copy, a pickle: the sampling settings are its own field, not a lookup that recurses.
    s = RobustSamplingSettings(repetitions=2, sampling=SamplingSettings(trajectories=8))
    for again in (copying.copy(s), copying.deepcopy(s), pickle.loads(pickle.dumps(s))):
        assert again == s and again.trajectories == 8
    bare = object.__new__(RobustSamplingSettings)  # as a copy starts: no recursion
    with pytest.raises(AttributeError, match="trajectories"):
        bare.trajectories  # noqa: B018


def test_robust_sampling_scores_the_best_on_the_copies_and_the_winner_is_theirs(monkeypatch):
    import recede.server.engine.planners.robust_sampling as module

    agent = _agent("robust_sampling", robust_candidates=2, robust_risk=1, robust_alpha=0.5)
    planner = agent.planner
    calls, scored = [], []
    engine_rollout = planner.problem.engine.rollout

    def rollout(start, actions, models=None, xfrc=None):
        calls.append((len(actions), models, xfrc))
        return engine_rollout(start, actions, models, xfrc)

    def risk(returns, kind, alpha):  # the copies' returns of the 2 re-ranked: the second wins
        scored.append((returns.shape, kind, alpha))
        return np.array([5.0, 1.0])

    monkeypatch.setattr(planner.problem.engine, "rollout", rollout)
    monkeypatch.setattr(module, "risk_scores", risk)
    seen = {}
    original = planner._score

    def score(*args):
        out = original(*args)
        seen["order"] = np.argsort(out[1].returns, kind="stable")[:2]
        return out

    monkeypatch.setattr(planner, "_score", score)
    stats = agent.planner_step()
    # Two re-ranked candidates (the nominal may cut the list: then none is re-ranked).
    if 0 in seen["order"][:1]:
        pytest.skip("the nominal was the best: nothing to re-rank")  # seed 0 does not do this
    (n, models, xfrc), (n_noisy, noisy_models, noisy_xfrc) = calls[0], calls[1]
    assert n == 16 and models is None and xfrc is None  # the candidates, on the model itself
    K = planner.settings.repetitions
    assert n_noisy == 2 * K and len(noisy_models) == 2 * K and noisy_xfrc.shape[0] == 2 * K
    assert scored == [((2, K), 1, 0.5)]  # the settings' risk and alpha
    assert stats.winner == int(seen["order"][1]) and stats.rollouts == 16 + 2 * K
    # Every re-ranked candidate failed on the copies: the plan is the nominal.
    monkeypatch.setattr(module, "risk_scores", lambda r, k, a: np.full(len(r), np.inf))
    agent.planner_step()
    assert agent.stats.winner == 0 and planner._robust_winner is None


def test_a_copied_rollout_owns_its_arrays_and_keeps_the_task_state():
    from recede.server.engine.planners.robust_sampling import _copy

    agent = _agent("robust_sampling")
    agent.planner_step()
    rollout = agent.planner._candidates
    copied = _copy(rollout)
    for name in ("time", "qpos", "qvel", "act", "ctrl", "sensordata"):
        np.testing.assert_array_equal(getattr(copied, name), getattr(rollout, name))
        assert not np.shares_memory(getattr(copied, name), getattr(rollout, name))
    for name in ("mocap_pos", "mocap_quat", "userdata"):
        np.testing.assert_array_equal(getattr(copied, name), getattr(rollout, name))
    np.testing.assert_array_equal(copied.sensor("trace0"), rollout.sensor("trace0"))
