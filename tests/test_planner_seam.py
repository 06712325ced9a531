"""The planner seam: the sampling template, planner plugins and the index rule."""

from __future__ import annotations

import logging
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import PointTask, make_task, point_xml

from recede.server.engine import planners
from recede.server.engine.agent import Agent
from recede.server.engine.errors import NotFoundError
from recede.server.engine.planners import (
    BUILTIN_PLANNERS,
    NO_INDEX,
    PLANNERS,
    PLUGIN_INDEX_START,
    SamplingBasedPlanner,
    SamplingPlanner,
    planner_class,
    settings_by_prefix,
)
from recede.server.engine.settings import setting

TIMEOUT = 120

# -- predictive sampling is exactly what it was before the template ------------------------------

# Recorded from the pre-template SamplingPlanner (132 lines, its own optimize): per iteration
# the best return and the winner, then the final plan's node values and the published
# trajectory's last state. Planner seeds 11, 12, 13; two plant steps between iterations.
BEFORE_THE_TEMPLATE = {
    "particle": (None, 11, [
        (0.5815258330572772, 11), (0.5474116514808901, 9), (0.5147051064384268, 9),
        (0.49637777530582905, 13), (0.4843370337028726, 1), (0.4669039101623336, 15),
        (0.46010081617192694, 12), (0.4478555711156723, 1)],
        [[1.0, 1.0], [1.0, 1.0], [0.41736257701958307, 0.3902496484498483],
         [0.17269774114453237, -0.06250921308223514],
         [-0.12709988272993736, 0.015182745268644382]],
        [-0.024338479574973843, 0.01442080455187422, 0.2778211540220599, 0.21976568617658543]),
    "cartpole": (None, 12, [
        (19.79461023025668, 14), (18.841575731917043, 15), (18.632701714190365, 10),
        (18.55283224274975, 10), (18.56132752963426, 0), (18.52306443279146, 2),
        (18.47840120136086, 14), (18.472779994594493, 0)],
        [[0.8773082721714206], [0.9640039232588605], [-0.9534313527058162], [-1.0], [-1.0],
         [-1.0], [-0.977239768129233], [-0.24492343295390084], [-0.8104033775920977],
         [0.8317594132827851]],
        [-1.564572882733256, 1.5125278410088971, -4.212777684376224, -0.4579369309413589]),
    "particle, two explorations": ({"sampling_exploration": [0.1, 0.5]}, 13, [
        (0.6040090659502226, 14), (0.5893981480061198, 15), (0.5089057950911443, 6),
        (0.5040452359206375, 1), (0.49011346625819446, 6), (0.49576386920009635, 14),
        (0.48853378981174317, 9), (0.48125337131013984, 4)],
        [[1.0, 1.0], [1.0, -0.17530112746382964], [0.7580291464644655, 0.8775619256141127],
         [-0.38399128767433754, -0.13880498484510156], [0.496891822204081, 0.5996889265734383]],
        [-0.019795436306296516, -0.06350403834086721, 0.2574674489741608, 0.22036944603317468]),
}


@pytest.mark.parametrize("case", BEFORE_THE_TEMPLATE)
def test_predictive_sampling_plans_as_before_the_template(case):
    settings, seed, iterations, values, last_state = BEFORE_THE_TEMPLATE[case]
    agent = Agent(case.split(",")[0], planner="sampling", nthread=0, settings=settings)
    planner = SamplingPlanner(agent.planner.problem, agent.planner.settings,
                              np.random.default_rng(seed))
    for best, winner in iterations:
        stats = planner.optimize(agent.state, agent.config)
        assert stats.winner == winner
        assert stats.best_return == pytest.approx(best, rel=0, abs=1e-12)
        for _ in range(2):
            agent.step()  # the agent's own plan, never optimised: a moving start, no draws
    np.testing.assert_allclose(planner.policy.values, values, rtol=0, atol=1e-12)
    np.testing.assert_allclose(planner.best_trajectory().states[-1], last_state, rtol=0,
                               atol=1e-12)


# -- a new sampling planner is a few lines --------------------------------------------------------


@dataclass(frozen=True)
class UniformSettings:
    trajectories: int = setting(6, kind=int, lower=1, doc="candidates per iteration")
    spline_points: int = setting(3, kind=int, lower=1, doc="spline nodes")
    representation: int = setting(1, kind=int, choices={0: "zero", 1: "linear", 2: "cubic"},
                                  doc="spline interpolation")


class UniformPlanner(SamplingBasedPlanner):
    """Candidates uniform over the control range; the best wins (the template's default)."""

    name = prefix = "uniform"
    settings_type = UniformSettings

    def draw_candidates(self, rng, nominal):
        lo, hi = self.problem.ctrl_lower, self.problem.ctrl_upper
        return rng.uniform(lo, hi, (self.settings.trajectories,) + nominal.shape)


class HoleyPlanner(UniformPlanner):
    """Every odd candidate has a NaN node: it must fail, however well its rollout goes."""

    name = prefix = "holey"

    def draw_candidates(self, rng, nominal):
        values = super().draw_candidates(rng, nominal)
        values[1::2, 0, 0] = np.nan
        return values


class WorstPlanner(UniformPlanner):
    """Picks the worst candidate: a failed one whenever any failed."""

    name = prefix = "worst"

    def update_nominal(self, candidates, returns):
        worst = int(np.argmax(returns))
        return candidates[worst], worst


class NaNPlanner(UniformPlanner):
    """Forms a non-finite plan (a weighted mean gone wrong)."""

    name = prefix = "nanplan"

    def update_nominal(self, candidates, returns):
        return np.full_like(candidates[0], np.nan), int(np.argmin(returns))


class Indexed(UniformPlanner):
    name = prefix = "indexed"
    index = PLUGIN_INDEX_START


def _class(class_name: str, /, **attributes) -> type:
    return type(class_name, (UniformPlanner,), attributes)


# Plugins that break a rule, each with (part of) the reason it is skipped for.
ClashesWithABuiltin = _class("ClashesWithABuiltin", name="sampling", prefix="mysampling")
SwallowedPrefix = _class("SwallowedPrefix", name="swallow", prefix="ilqg_extra")
TakesAFrameworkPrefix = _class("TakesAFrameworkPrefix", name="framework", prefix="agent")
TakesAnMJPCIndex = _class("TakesAnMJPCIndex", name="ilqs", prefix="ilqs", index=3)
TakesATakenIndex = _class("TakesATakenIndex", name="second", prefix="second",
                          index=PLUGIN_INDEX_START)
UpperCase = _class("UpperCase", name="Upper", prefix="upper")
BROKEN = {
    "nosuch": ("no_such_planner_module:Planner", "No module named 'no_such_planner_module'"),
    "notaclass": ("math:pi", "not a Planner subclass"),
    "abstract": ("recede.server.engine.planners.base:SamplingBasedPlanner",
                 "abstract: it does not implement draw_candidates"),
    "clash": (f"{__name__}:ClashesWithABuiltin",
              "planner name 'sampling' clashes with the built-in planner 'sampling'"),
    "swallow": (f"{__name__}:SwallowedPrefix",  # ilqg_extra_* numerics are ilqg_* ones
                "settings prefix 'ilqg_extra' clashes with the built-in planner 'ilqg'"),
    "framework": (f"{__name__}:TakesAFrameworkPrefix", "prefix 'agent' is the framework's"),
    "mjpc": (f"{__name__}:TakesAnMJPCIndex", "index 3 is not a plugin's"),
    "taken": (f"{__name__}:TakesATakenIndex", "index 100 clashes with the plugin planner"),
    "upper": (f"{__name__}:UpperCase", "name must be a lower-case name"),
}
GOOD = {c.name: f"{__name__}:{c.__name__}"
        for c in (UniformPlanner, HoleyPlanner, WorstPlanner, NaNPlanner, Indexed)}


def _distribution(site, name: str, entry_points: dict[str, str]) -> None:
    """A distribution on ``site`` with entry points in ``recede.planners``, as pip leaves one."""
    info = site / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[recede.planners]\n{lines}")


@pytest.fixture
def plugins(tmp_path):
    """Installs the test planners (and the broken ones) through real entry points."""
    # One distribution: its entry points load in file order ("taken" after "indexed").
    _distribution(tmp_path, "seam_planners", GOOD | {k: v for k, (v, _) in BROKEN.items()})
    sys.path.insert(0, str(tmp_path))
    planners._plugins.cache_clear()
    yield
    sys.path.remove(str(tmp_path))
    planners._plugins.cache_clear()


class Explodes(PointTask):
    """Non-finite residuals for any rollout that pushes x beyond 0.1."""

    def residual(self, rollout, params):
        r = super().residual(rollout, params)
        r[rollout.ctrl[..., 0].max(axis=1) > 0.1] = np.nan
        return r


def _agent(planner, task=None, seed=0):
    return Agent(task or make_task(point_xml()), planner=planner, seed=seed, nthread=0)


def test_a_new_sampling_planner_runs_through_the_agent(plugins):
    agent = _agent("uniform")
    T = agent.settings.horizon_steps
    lo, hi = agent.planner.problem.ctrl_lower, agent.planner.problem.ctrl_upper
    for _ in range(5):
        stats = agent.planner_step()
        assert stats.rollouts == 6 and stats.failed == 0
        assert set(stats.phases) == {"rollout"}
        assert 0.0 <= stats.phases["rollout"] == stats.rollout_seconds <= stats.total_seconds
        assert np.isfinite(stats.best_return) and stats.best_return <= stats.nominal_return
        assert agent.best_trajectory().total_return == stats.best_return
        assert agent.planner.candidate_traces().shape == (6, T, 1, 3)
        values = agent.planner.policy.values
        assert values.shape == (3, 2) and np.all(values >= lo) and np.all(values <= hi)
        agent.step()
    assert stats.iteration == 5
    again = _agent("uniform")
    for _ in range(5):
        again.planner_step()
        again.step()
    np.testing.assert_array_equal(again.planner.policy.values, agent.planner.policy.values)


def test_failed_rollouts_never_win_a_new_planner(plugins):
    agent = _agent("uniform", make_task(point_xml(), Explodes))
    failed = 0
    for _ in range(5):
        stats = agent.planner_step()
        failed += stats.failed
        assert np.isfinite(stats.best_return)
        assert np.all(agent.best_trajectory().actions[:, 0] <= 0.1)
    assert failed > 0


class Still(PointTask):
    """Only the position counts: at rest at the goal, zero control is the best plan."""

    def residual(self, rollout, params):
        r = super().residual(rollout, params)
        r[..., 2:] = 0.0
        return r


def test_non_finite_candidates_fail_without_winning(plugins):
    # MuJoCo zeroes NaN controls (a BADCTRL warning), so a NaN candidate's rollout holds the
    # mass still at the goal: the best rollout of all, from a plan that must never be published.
    xml = point_xml().replace('<key name="home" qpos="0.05 -0.05"/>',
                              '<key name="home" qpos="0.05 -0.05" ctrl="0.5 1"/>')
    agent = _agent("holey", make_task(xml, Still))
    agent.set_state(qpos=[0.2, 0.1], qvel=[0.0, 0.0])
    for _ in range(5):
        stats = agent.planner_step()
        assert stats.failed == 3 and stats.winner % 2 == 0
        assert np.isfinite(agent.planner.policy.values).all()
        assert np.isfinite(agent.get_action()).all()


@pytest.mark.parametrize(("planner", "task"), [("worst", Explodes), ("nanplan", PointTask)])
def test_nothing_failed_or_non_finite_is_published(plugins, planner, task):
    agent = _agent(planner, make_task(point_xml(), task))
    for _ in range(3):
        stats = agent.planner_step()
        assert set(stats.phases) == {"rollout"} and stats.rollouts == 6
        assert stats.winner == 0 and stats.best_return == stats.nominal_return  # kept
    assert agent.best_trajectory() is None  # the plan was kept: the initial one
    np.testing.assert_array_equal(agent.get_action(), [0.0, 0.0])
    assert agent.planner.candidate_traces().shape[0] == 0


def test_draw_candidates_of_the_wrong_shape_are_refused(plugins):
    agent = _agent("uniform")
    agent.planner.draw_candidates = lambda rng, nominal: nominal  # (S, nu), not (K, S, nu)
    with pytest.raises(ValueError, match=r"draw_candidates: expected \(K, 3, 2\)"):
        agent.planner_step()


# -- plugins: the registry -------------------------------------------------------------------------


def test_plugins_join_the_registry_after_the_builtins(plugins):
    assert list(PLANNERS) == list(BUILTIN_PLANNERS) + list(GOOD)
    assert planner_class("Uniform") is UniformPlanner and PLANNERS["holey"] is HoleyPlanner
    assert settings_by_prefix()["uniform"] is UniformSettings
    assert planner_class(PLUGIN_INDEX_START) is Indexed
    assert UniformPlanner.index == NO_INDEX
    builtins = ", ".join(rf"{c.index} \({c.name}\)" for c in BUILTIN_PLANNERS.values())
    assert builtins.startswith(r"0 \(sampling\), 1 \(gradient\), 2 \(ilqg\)")
    with pytest.raises(NotFoundError,
                       match=rf"'-1 \(\?\)' not found; available: {builtins}, 100 \(indexed\)$"):
        planner_class(NO_INDEX)  # chosen by name only


def test_a_task_file_sets_a_plugins_settings_and_index(plugins):
    xml = point_xml(custom='<numeric name="agent_planner" data="100"/>'
                           '<numeric name="indexed_trajectories" data="4"/>')
    agent = Agent(make_task(xml), nthread=0)
    assert type(agent.planner) is Indexed and agent.planner.settings.trajectories == 4
    assert agent.planner_step().rollouts == 4
    assert agent.planner_settings()["indexed_spline_points"] == (3.0,)


def test_broken_and_clashing_plugins_are_skipped_with_the_reason(plugins, caplog):
    with caplog.at_level(logging.WARNING, logger="recede.server"):
        names = list(PLANNERS)
    assert names == list(BUILTIN_PLANNERS) + list(GOOD)
    assert planner_class("sampling") is SamplingPlanner and planner_class(2).name == "ilqg"
    for name, (value, reason) in BROKEN.items():
        line = next(r.getMessage() for r in caplog.records
                    if r.getMessage().startswith(f"skipping planner plugin {name} = {value}: "))
        assert reason in line, line
    with pytest.raises(NotFoundError, match="planner 'swallow' not found"):
        planner_class("swallow")


def test_the_builtins_hold_mjpcs_indices():
    # 0-6: MJPC's planner of that index; 7-99: recede's own; nothing is shared.
    mjpc = ["sampling", "gradient", "ilqg", "ilqs", "robustsampling", "crossentropy",
            "samplegradient"]
    indices = [cls.index for cls in BUILTIN_PLANNERS.values()]
    assert len(set(indices)) == len(indices)
    assert list(BUILTIN_PLANNERS) == sorted(BUILTIN_PLANNERS, key=lambda n: PLANNERS[n].index)
    for cls in BUILTIN_PLANNERS.values():
        assert 0 <= cls.index < PLUGIN_INDEX_START, cls.name
        if cls.index < len(mjpc):
            assert cls.name.replace("_", "") == mjpc[cls.index], cls.name
    assert [planner_class(i).name for i in range(3)] == ["sampling", "gradient", "ilqg"]


# A plugin package as pip would install it: no import of ours names it.
PLUGIN_MODULE = '''
from dataclasses import dataclass

from recede.server.engine.planners import SamplingBasedPlanner
from recede.server.engine.settings import setting


@dataclass(frozen=True)
class Settings:
    trajectories: int = setting(4, kind=int, lower=1, doc="candidates")
    spline_points: int = setting(3, kind=int, lower=1, doc="spline nodes")
    representation: int = setting(0, kind=int, choices={0: "zero"}, doc="interpolation")


class Shaker(SamplingBasedPlanner):
    name = prefix = "shaker"
    settings_type = Settings

    def draw_candidates(self, rng, nominal):
        return nominal + rng.normal(0.0, 0.1, (self.settings.trajectories,) + nominal.shape)
'''


def test_an_installed_planner_plugin_runs_a_demo(tmp_path):
    site = tmp_path / "site"
    (site / "shaker_plugin").mkdir(parents=True)
    (site / "shaker_plugin" / "__init__.py").write_text(PLUGIN_MODULE)
    _distribution(site, "shaker_plugin", {"shaker": "shaker_plugin:Shaker"})
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    demo = subprocess.run([sys.executable, "-m", "recede.server.tools.cli", "demo", "particle",
                           "--planner", "shaker", "--duration", "0.2"],
                          capture_output=True, text=True, env=env, timeout=TIMEOUT)
    # 1: the goal is not reached in 0.2 s (as in test_cli_options); 2 would be a usage error.
    assert demo.returncode in (0, 1), demo.stderr
    assert "recede demo: particle with shaker" in demo.stdout + demo.stderr
