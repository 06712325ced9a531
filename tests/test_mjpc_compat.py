"""Code written for MJPC runs unchanged: its client calls, its model files and their layouts.

* ``Agent(task_id, model=MjModel)`` sends the model compiled, as MJPC's client does;
* ``best_trajectory()`` reads as MJPC's dict (``traj["states"]``, ...);
* a task flattened by ``MjSpec.to_xml()`` (user data zero-padded to ``nuser_sensor``) loads;
* cost-term sensors may follow a model's own sensors (an included robot's).
"""

from __future__ import annotations

import dataclasses
import shutil

import mujoco
import numpy as np
import pytest

from recede.client import Agent
from recede.client.agent import BestTrajectory
from recede.server import NotFoundError, Task, task_definition, task_definitions
from recede.server.engine.agent import Agent as EngineAgent
from recede.server.engine.planners import PLANNERS, settings_by_prefix
from recede.server.engine.spec import load_mjcf, parse_task_spec
from recede.server.tools.serve import create_server

# Both task variants compute the same numbers in the same order: they agree up to round-off.
VALUE_TOL = 1e-12


@pytest.fixture(scope="module")
def address():
    server = create_server("127.0.0.1", 0)
    yield f"127.0.0.1:{server.port}"
    server.stop(grace=None)


def _mjb_of(model: mujoco.MjModel) -> bytes:
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


# -- the client ----------------------------------------------------------------------------------


def test_mjpc_best_trajectory_script_runs_as_written(address):
    # MJPC's agent_test.py best_trajectory case, with recede's server address.
    model = mujoco.MjModel.from_xml_path(str(task_definition("Particle").xml_path))
    with Agent(task_id="Particle", model=model, server_address=address) as agent:
        agent.planner_step()
        traj = agent.best_trajectory()
    assert traj["states"].shape == (51, model.nq + model.nv + model.na) == (51, 4)
    assert traj["actions"].shape == (50, model.nu) == (50, 2)
    assert traj["times"].shape == (51,)


def test_best_trajectory_is_a_mapping_of_its_fields(address):
    with Agent("cartpole", server_address=address) as agent:
        agent.planner_step()
        traj = agent.best_trajectory()
    assert isinstance(traj, BestTrajectory)
    fields = [f.name for f in dataclasses.fields(BestTrajectory)]
    assert sorted(traj.keys()) == sorted(fields) and len(traj) == len(fields)
    assert list(traj)[:3] == ["states", "actions", "times"]  # MJPC's keys first
    for name in fields:
        assert name in traj and traj[name] is getattr(traj, name)
    assert dict(traj)["costs"] is traj.costs and traj.get("total_return") == traj.total_return
    assert "nope" not in traj and traj.get("nope") is None
    with pytest.raises(KeyError, match="nope"):
        traj["nope"]


def test_agent_sends_an_mjmodel_compiled(address):
    model = mujoco.MjModel.from_xml_path(str(task_definition("cartpole").xml_path))
    model.opt.timestep = 0.001  # the task's file says 0.002: only the sent model says 0.001
    with Agent("Cartpole", model, server_address=address) as agent:
        assert agent.description.model.timestep == 0.001
        assert [t.name for t in agent.description.cost_terms] == [
            "Vertical", "Centered", "Velocity", "Control"]
        agent.set_state(qpos=[0.0, 0.5])
        agent.planner_step()
        assert agent.step().time == pytest.approx(0.001)
    with pytest.raises(ValueError, match="model or model_xml, not both"):
        Agent("cartpole", model=model, model_xml="<mujoco/>", server_address=address)


# -- MuJoCo's zero padding of user data ----------------------------------------------------------


@pytest.mark.parametrize("name", sorted(task_definitions()))
def test_builtin_tasks_flattened_by_mjspec_load_with_the_same_terms(name, tmp_path):
    definition = task_definition(name)
    original = definition.load()
    folder = tmp_path / name  # a copy of the task's folder, so relative assets resolve
    shutil.copytree(definition.xml_path.parent, folder)
    flat = folder / "flat.xml"
    flat.write_text(mujoco.MjSpec.from_file(str(definition.xml_path)).to_xml())
    spec, model = load_mjcf(path=flat)
    task_spec = parse_task_spec(spec, model, settings_by_prefix())
    assert task_spec.terms == original.spec.terms
    assert task_spec.parameters == original.spec.parameters
    assert task_spec.modes == original.spec.modes
    assert task_spec.traces == original.spec.traces
    assert task_spec.cost_sensors == original.spec.cost_sensors
    definition.task_class()(model, task_spec)  # every name the residual reads resolves
    # A compiled model (what MJPC's client sends) pads the same way.
    assert definition.load(mjb=_mjb_of(model)).spec.terms == original.spec.terms


# -- cost-term sensors after the model's own -----------------------------------------------------

_ROBOT = """
<mujoco model="point robot">
  <option timestep="0.01"><flag contact="disable"/></option>
  <size nuserdata="1"/>
  <worldbody>
    <body name="mass" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom type="sphere" size="0.02" mass="0.5"/>
      <site name="tip" pos="0.02 0 0"/>
    </body>
    <body name="goal" mocap="true" pos="0.2 0.1 0.1"><geom type="sphere" size="0.01"/></body>
  </worldbody>
  <actuator>
    <motor name="ux" joint="x" ctrlrange="-1 1"/>
    <motor name="uy" joint="y" ctrlrange="-2 2"/>
  </actuator>
  <sensor>
    <jointvel name="xvel" joint="x"/>
    <framepos name="pos" objtype="body" objname="mass"/>
    <framepos name="trace0" objtype="site" objname="tip"/>
  </sensor>
  <keyframe><key name="home" qpos="0.05 -0.05"/></keyframe>
</mujoco>
"""

_COST_SENSORS = """
  <sensor>
    <user name="Position" dim="2" user="0 10 0 100"/>
    <user name="Speed" dim="1" user="2 1 0 10 0.1"/>
    <user name="Control" dim="2" user="0 0.1 0 1"/>
  </sensor>
"""

_CUSTOM = """
  <custom>
    <numeric name="agent_horizon" data="0.3"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="8"/>
    <numeric name="sampling_spline_points" data="4"/>
    <numeric name="sampling_exploration" data="0.3"/>
  </custom>
"""


class IncludedPoint(Task):
    """Reads its sensors by name: Position (pos - goal), Speed (xvel), Control."""

    name = "included_point"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._pos, self._xvel = self.sensor("pos"), self.sensor("xvel")
        self._goal = self.mocap("goal")

    def residual(self, rollout, params):
        pos = rollout.sensor(self._pos)[..., :2] - rollout.mocap_pos[..., self._goal, :2]
        return np.concatenate([pos, rollout.sensor("xvel"), rollout.ctrl], axis=-1)


def _included_task(tmp_path, cost_sensors_last: bool) -> Task:
    (tmp_path / "robot.xml").write_text(_ROBOT)
    include = '  <include file="robot.xml"/>\n'
    body = include + _CUSTOM + _COST_SENSORS if cost_sensors_last else (
        _CUSTOM + _COST_SENSORS + include)
    path = tmp_path / f"task_{'last' if cost_sensors_last else 'first'}.xml"
    path.write_text(f'<mujoco model="included point">\n{body}</mujoco>\n')
    spec, model = load_mjcf(path=path)
    return IncludedPoint(model, parse_task_spec(spec, model, settings_by_prefix()))


@pytest.mark.parametrize("planner", list(PLANNERS))
def test_cost_sensors_after_the_models_own_plan_the_same(tmp_path, planner):
    last, first = _included_task(tmp_path, True), _included_task(tmp_path, False)
    assert last.spec.cost_sensors == slice(7, 12) and first.spec.cost_sensors == slice(0, 5)
    assert last.sensor("pos") == slice(1, 4) and first.sensor("pos") == slice(6, 9)
    assert last.spec.terms == first.spec.terms
    agents = [EngineAgent(t, planner=planner, seed=4, nthread=1) for t in (last, first)]
    try:
        for agent in agents:
            agent.set_state(qpos=[0.05, -0.05], qvel=[0.3, -0.2])
            agent.planner_step(3)
        (a, b) = agents
        for name in ("Position", "Speed", "Control"):
            np.testing.assert_allclose(a.residuals()[name], b.residuals()[name], rtol=0,
                                       atol=VALUE_TOL)
        # Residuals read the right sensors: the mass's position and x velocity.
        data = mujoco.MjData(last.model)
        data.qpos[:], data.qvel[:] = [0.05, -0.05], [0.3, -0.2]
        mujoco.mj_forward(last.model, data)
        np.testing.assert_allclose(a.residuals()["Position"],
                                   data.xpos[1, :2] - data.mocap_pos[0, :2], atol=VALUE_TOL)
        np.testing.assert_allclose(a.residuals()["Speed"], [0.3], atol=VALUE_TOL)
        va, vb = a.cost_term_values(), b.cost_term_values()
        assert va.keys() == vb.keys()
        for name in va:
            assert abs(va[name] - vb[name]) <= VALUE_TOL
        ta, tb = a.best_trajectory(), b.best_trajectory()
        for field in ("states", "actions", "costs", "term_values", "traces"):
            np.testing.assert_allclose(getattr(ta, field), getattr(tb, field), rtol=0,
                                       atol=VALUE_TOL, err_msg=field)
        assert abs(ta.total_return - tb.total_return) <= VALUE_TOL
        assert np.ptp(ta.traces[:, 0, 0]) > 0  # the trace moved: a real comparison
    finally:
        for agent in agents:
            agent.close()


@pytest.mark.parametrize("mjpc_id, name", [("Quadruped Flat", "quadruped_flat"),
                                           ("Humanoid  Stand", "humanoid_stand"),
                                           ("Cartpole", "cartpole")])
def test_mjpc_task_ids_name_the_same_tasks(mjpc_id, name):
    assert task_definition(mjpc_id) is task_definition(name)
    with pytest.raises(NotFoundError, match="Quadruped Hilly"):
        task_definition("Quadruped Hilly")
