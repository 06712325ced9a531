"""Parsing task MJCF into the task specification, and every error it reports."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import POINT_XML, PointTask, make_task, point_xml

from recede.server.engine.errors import NotFoundError
from recede.server.engine.norms import NormType
from recede.server.engine.planners import settings_by_prefix
from recede.server.engine.registry import load_task
from recede.server.engine.spec import (
    NumericParameter,
    SelectionParameter,
    TaskSpecError,
    load_mjb,
    parse_task_spec,
)
from recede.server.engine.task import Rollout


class Smooth(PointTask):
    """The point task with a third, 1-D term (the x velocity)."""

    def residual(self, rollout, params):
        return np.concatenate([super().residual(rollout, params), rollout.qvel[..., :1]], axis=-1)


def test_point_task_spec(point_task):
    spec = point_task.spec
    assert spec.term_names == ("Position", "Control")
    assert [t.dim for t in spec.terms] == [2, 2] and spec.nresidual == 4
    assert [t.norm for t in spec.terms] == [NormType.QUADRATIC, NormType.QUADRATIC]
    assert [t.weight for t in spec.terms] == [10.0, 0.1]
    assert spec.terms[1].slice == slice(2, 4)
    assert spec.agent.horizon == 0.5 and spec.agent.timestep == 0.01
    assert spec.agent.horizon_steps == 51
    assert spec.modes == ("default_mode",)
    assert spec.risk == 0.0
    assert [t.name for t in spec.traces] == ["trace0"]
    assert spec.planner_numerics["sampling_trajectories"] == (8.0,)


def test_parameters_modes_and_own_numerics():
    task = make_task(point_xml(custom="""
        <numeric name="residual_Goal" data="0.5 -1 1"/>
        <numeric name="residual_Gain" data="2"/>
        <numeric name="residual_select_Gait" data="1"/>
        <text name="residual_list_Gait" data="Walk|Trot|Gallop"/>
        <text name="task_transition" data="Stand|Walk"/>
        <numeric name="task_risk" data="0.5"/>
        <numeric name="my_tuning" data="1 2 3"/>
        <text name="note" data="hello"/>
    """))
    spec = task.spec
    assert spec.parameters == (
        NumericParameter("Goal", 0.5, -1.0, 1.0),
        NumericParameter("Gain", 2.0),
        SelectionParameter("Gait", 1, ("Walk", "Trot", "Gallop")),
    )
    assert spec.modes == ("Stand", "Walk")
    assert spec.risk == 0.5
    assert dict(spec.numerics) == {"my_tuning": (1.0, 2.0, 3.0)}
    assert dict(spec.texts) == {"note": "hello"}


@pytest.mark.parametrize("sensors,message", [
    ('<user name="Bad" dim="1" user="0 1 0"/>', "needs at least 4 values, got 3"),
    ('<user name="Bad" dim="1" user="4 1 0 1"/>', "unknown norm id 4"),
    ('<user name="Bad" dim="1" user="2.5 1 0 1"/>', "unknown norm id 2.5"),
    ('<user name="Bad" dim="2" user="2 1 0 1"/>', "norm l2 takes 1 parameter(s)"),
    ('<user name="Bad" dim="2" user="1 1 0 1 0.1"/>', "norm l22 takes 2 parameter(s)"),
    ('<user name="Bad" dim="2" user="2 1 0 1 0"/>', "norm parameter 0 must be > 0, got 0"),
    ('<user name="Bad" dim="2" user="6 1 0 1 -0.1"/>', "norm parameter 0 must be > 0"),
    ('<user name="Bad" dim="2" user="-1 1 0 1"/>', "the null norm needs dim=1, got 2"),
    ('<user name="Bad" dim="1" user="0 -1 0 1"/>', "weight must be >= 0, got -1"),
    ('<user name="Bad" dim="1" user="0 1 2 1"/>', "weight range lo <= hi expected"),
    ('<user name="Bad" dim="1" user="0 1 0 1 7"/>', "norm quadratic takes 0 parameter(s)"),
    # Zeros after the parameters are MuJoCo's padding; a non-zero value there is not.
    ('<user name="Bad" dim="1" user="0 1 0 1 0 3 0"/>',
     "norm quadratic takes 0 parameter(s) after 'norm weight lo hi', got 2 (only zeros"),
    ('<user name="Bad" dim="2" user="2 1 0 1 0.1 0 0 4"/>', "norm l2 takes 1 parameter(s) after "
     "'norm weight lo hi', got 4 (only zeros, MuJoCo's padding, may follow them)"),
])
def test_cost_term_errors_name_the_term(sensors, message):
    with pytest.raises(TaskSpecError) as e:
        make_task(point_xml(sensors=sensors))
    assert "'Bad'" in str(e.value) and message in str(e.value)


def test_cost_sensors_may_follow_other_sensors():
    # A model's own sensors first (e.g. an included robot's), then the block of cost terms.
    xml = point_xml().replace(
        '<user name="Position"', '<framepos name="early" objtype="body" objname="mass"/>\n'
        '<user name="Position"')
    task = make_task(xml)
    assert task.spec.term_names == ("Position", "Control")
    assert task.spec.cost_sensors == slice(3, 7)  # after early's 3 values
    assert task.sensor("early") == slice(0, 3) and task.sensor("pos") == slice(10, 13)
    assert [t.adr for t in task.spec.traces] == [7]
    assert make_task(point_xml()).spec.cost_sensors == slice(0, 4)


def test_user_sensors_must_be_contiguous():
    xml = point_xml(sensors='<framepos name="mid" objtype="body" objname="mass"/>'
                    '<user name="Late" dim="1" user="0 1 0 1"/>')
    with pytest.raises(TaskSpecError, match=r"sensor 3 \('Late'\) is a user sensor after sensor 2 "
                       r"\('mid'\), which ends the block of cost terms that starts at sensor 0 "
                       r"\('Position'\): cost-term user sensors must be one contiguous block"):
        make_task(xml)


def test_zero_padding_of_user_data_is_ignored():
    # What MjSpec.to_xml() writes and a compiled model holds: every sensor's user data padded
    # with zeros to the longest (nuser_sensor).
    padded = point_xml(sensors='<user name="Smooth" dim="1" user="6 1 0 1 0.5 0 0"/>').replace(
        'user="0 10 0 100"', 'user="0 10 0 100 0 0 0"')
    plain = point_xml(sensors='<user name="Smooth" dim="1" user="6 1 0 1 0.5"/>')
    assert make_task(padded, Smooth).spec.terms == make_task(plain, Smooth).spec.terms
    assert make_task(plain, Smooth).spec.terms[2].params == (0.5,)


def _mjb(xml: str) -> bytes:
    model = mujoco.MjModel.from_xml_string(xml)
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


def test_compiled_models_pad_user_data_and_extra_values_are_still_errors():
    # A compiled model pads Position's user data to Smooth's 5 values: the padding is ignored.
    plain = point_xml(sensors='<user name="Smooth" dim="1" user="6 1 0 1 0.5"/>')
    view, model = load_mjb(_mjb(plain))
    assert model.nuser_sensor == 5
    spec = parse_task_spec(view, model, settings_by_prefix())
    assert spec.terms == make_task(plain, Smooth).spec.terms
    bad = point_xml(sensors='<user name="Bad" dim="1" user="0 1 0 1 0.5"/>')
    view, model = load_mjb(_mjb(bad))
    with pytest.raises(TaskSpecError, match=r"cost term 'Bad': norm quadratic takes 0 "
                       r"parameter\(s\) after 'norm weight lo hi', got 1 \(only zeros"):
        parse_task_spec(view, model, settings_by_prefix())


def test_no_cost_terms():
    xml = point_xml().replace('<user name="Position" dim="2" user="0 10 0 100"/>', "").replace(
        '<user name="Control" dim="2" user="0 0.1 0 1"/>', "")
    with pytest.raises(TaskSpecError, match="no cost terms"):
        make_task(xml)


def test_actuator_without_ctrlrange():
    xml = point_xml().replace('<motor name="uy" joint="y" ctrlrange="-2 2"/>',
                              '<motor name="uy" joint="y"/>')
    with pytest.raises(TaskSpecError, match="actuator 'uy' has no ctrlrange"):
        make_task(xml)


@pytest.mark.parametrize("custom,message", [
    ('<numeric name="agent_horizn" data="1"/>', "unknown setting 'agent_horizn'; known"),
    ('<numeric name="sampling_trajectoris" data="1"/>', "unknown setting 'sampling_trajectoris'"),
    ('<numeric name="sampling_representation" data="3"/>', "must be one of 0 (zero)"),
    ('<numeric name="task_rsk" data="1"/>', "unknown setting 'task_rsk'"),
    ('<numeric name="agent_planner" data="-1"/>', "setting 'agent_planner' must be >= 0"),
    ('<numeric name="agent_integrator" data="7"/>', "must be one of"),
    ('<numeric name="agent_planner" data="1.5"/>', "must be an integer"),
    ('<numeric name="agent_integrator" data="0 1"/>', "takes 1 value(s), got 2"),
    ('<numeric name="task_risk" data="1 2"/>', "'task_risk' takes one finite value"),
    ('<numeric name="residual_Goal" data="2 -1 1"/>', "value 2 outside its range [-1, 1]"),
    ('<numeric name="residual_Goal" data="1 2"/>', "data must be \"value\" or \"value lo hi\""),
    ('<numeric name="residual_select_Gait" data="0"/>',
     "needs a <text name=\"residual_list_Gait\""),
    ('<numeric name="residual_select_Gait" data="3"/><text name="residual_list_Gait" data="A|B"/>',
     "option index in [0, 1], got [3.0]"),
    ('<text name="residual_list_Gait" data="A|B"/>', "has no matching numeric"),
    ('<text name="task_transition" data="A||B"/>', "distinct, non-empty mode names"),
])
def test_setting_errors_name_the_setting(custom, message):
    with pytest.raises(TaskSpecError) as e:
        make_task(point_xml(custom=custom))
    assert message in str(e.value)


def test_trace_sensors_must_be_3d():
    xml = point_xml(sensors="").replace(
        '<framepos name="trace0" objtype="body" objname="mass"/>',
        '<jointpos name="trace0" joint="x"/>')
    with pytest.raises(TaskSpecError, match="trace sensor 'trace0' must be 3-dimensional"):
        make_task(xml)


def test_malformed_xml():
    with pytest.raises(TaskSpecError, match="MJCF does not load"):
        make_task("<mujoco><worldbody><body></worldbody></mujoco>")
    with pytest.raises(TaskSpecError, match="MJCF does not load"):
        make_task(POINT_XML.replace('joint="x"', 'joint="nope"', 1))


def test_unknown_sensor_or_body_in_residual_is_named():
    class NeedsSensor(PointTask):
        name = "needs"

        def __init__(self, model, spec):
            super().__init__(model, spec)
            self.sensor("nose")

    class NeedsMocap(PointTask):
        name = "needs"

        def __init__(self, model, spec):
            super().__init__(model, spec)
            self.mocap("mass")  # a body, but not a mocap body

    class NeedsBody(PointTask):
        name = "needs"

        def __init__(self, model, spec):
            super().__init__(model, spec)
            self.body("torso")

    with pytest.raises(NotFoundError, match="sensor used by task 'needs' residual 'nose' not found"
                       r"; available: Position, Control, trace0, pos, goalpos"):
        make_task(point_xml(), NeedsSensor)
    with pytest.raises(NotFoundError, match="mocap body .* 'mass' not found; available: goal"):
        make_task(point_xml(), NeedsMocap)
    with pytest.raises(NotFoundError, match="body used by task 'needs' residual 'torso'"):
        make_task(point_xml(), NeedsBody)


def test_residual_with_wrong_shape_is_reported():
    class Short(PointTask):
        def residual(self, rollout, params):
            return np.zeros(rollout.shape + (3,))

    task = make_task(point_xml(), Short)
    rollout = Rollout(time=np.zeros((2, 5)), qpos=np.zeros((2, 5, 2)), qvel=np.zeros((2, 5, 2)),
                      act=np.zeros((2, 5, 0)), ctrl=np.zeros((2, 5, 2)),
                      sensordata=np.zeros((2, 5, 10)), mocap_pos=np.zeros((2, 5, 1, 3)),
                      mocap_quat=np.zeros((2, 5, 1, 4)), userdata=np.zeros((2, 5, 2)),
                      sensor_slices={})
    with pytest.raises(ValueError, match=r"residual returned shape \(2, 5, 3\), expected "
                       r"\(2, 5, 4\).*Position\[2\], Control\[2\]"):
        task.residuals(rollout, {})


def test_shipped_task_files_parse():
    cartpole = load_task("Cartpole")  # task ids match case-insensitively, as MJPC's
    assert cartpole.spec.term_names == ("Vertical", "Centered", "Velocity", "Control")
    assert cartpole.spec.parameters == (NumericParameter("Goal", 0.0, -1.5, 1.5),)
    with pytest.raises(NotFoundError, match="task 'nope' not found; available: acrobot, cartpole"):
        load_task("nope")
