"""Derivatives along trajectories against brute-force finite differences of the total return."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from conftest import make_task
from recede.server.cost import evaluate
from recede.server.derivatives import (
    DerivativeEngine,
    evaluated_knots,
    return_gradient,
)
from recede.server.errors import InvalidArgumentError
from recede.server.parameters import CostConfig
from recede.server.rollout import RolloutEngine
from recede.server.state import State
from recede.server.tangent import DofPerturbation
from recede.server.task import Rollout, Task

# An arm on a ball joint, a hinge and a slide (quaternions in qpos), with a site the residual
# reads through a sensor, and a mocap goal. Euler, no contacts: smooth dynamics to difference.
ARM_XML = """
<mujoco>
  <option timestep="0.01" integrator="Euler"><flag contact="disable"/></option>
  <worldbody>
    <body name="goal" mocap="true" pos="0.3 0.2 0.8"><geom size="0.01" contype="0" conaffinity="0"/></body>
    <body name="base" pos="0 0 1">
      <joint name="ball" type="ball" damping="0.2"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="0.5"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.025" mass="0.3"/>
        <body name="hand" pos="0.3 0 0">
          <joint name="reach" type="slide" axis="1 0 0" damping="0.5"/>
          <geom type="sphere" size="0.03" mass="0.1"/>
          <site name="tip"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m0" joint="elbow" ctrlrange="-1 1"/>
    <motor name="m1" joint="reach" ctrlrange="-1 1"/>
    <general name="m2" joint="elbow" dyntype="filter" dynprm="0.05" ctrlrange="-1 1"/>
  </actuator>
  <custom>
    <numeric name="agent_horizon" data="0.12"/>
    <numeric name="agent_timestep" data="0.01"/>
  </custom>
  <sensor>
    <user name="Reach" dim="3" user="2 4 0 10 0.05"/>
    <user name="Velocity" dim="7" user="6 0.3 0 1 0.2"/>
    <user name="Control" dim="3" user="0 0.2 0 1"/>
    <framepos name="tip" objtype="site" objname="tip"/>
  </sensor>
</mujoco>
"""

# mjd_transitionFD with centred steps of 1e-6 and a centred FD of J with 1e-5 steps agree to
# better than 1e-7 of the gradient's scale on this smooth model; 1e-5 leaves margin for round-off.
_GRAD_TOL = 1e-5


class ArmTask(Task):
    name = "arm"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._tip, self._goal = self.sensor("tip"), self.mocap("goal")

    def residual(self, rollout, params):
        r = np.empty(rollout.shape + (13,))
        r[..., 0:3] = rollout.sensor(self._tip) - rollout.mocap_pos[..., self._goal, :]
        r[..., 3:10] = np.concatenate([rollout.qvel, rollout.act, rollout.qpos[..., 4:5]], axis=-1)
        r[..., 10:13] = rollout.ctrl
        return r


@pytest.fixture
def arm():
    task = make_task(ARM_XML, ArmTask)
    data = mujoco.MjData(task.model)
    data.qpos[:4] = [0.9, 0.2, -0.3, 0.25]
    data.qpos[:4] /= np.linalg.norm(data.qpos[:4])
    data.qpos[4:] = [0.4, 0.05]
    data.qvel[:] = [0.3, -0.2, 0.1, 0.5, -0.4]
    data.act[:] = [0.2]
    return task, State.from_data(data)


def _returns(engine, task, config, start, actions):
    """Total returns of action batches (B, T-1, nu), the terminal knot repeating the last."""
    full = np.concatenate([actions, actions[:, -1:]], axis=1)
    rollout, failed = engine.rollout(start, full)
    r = task.residuals(rollout, config.params)
    return evaluate(task.spec.terms, config.weights, config.risk, r, failed).returns


@pytest.mark.parametrize("risk", [0.0, 0.4])
def test_return_gradient_matches_finite_differences(arm, risk):
    task, start = arm
    model = task.model
    config = CostConfig.defaults(task.spec)
    config = CostConfig(config.weights, risk, config.params)
    T, nu = task.spec.agent.horizon_steps, model.nu
    u = np.random.default_rng(0).uniform(-0.5, 0.5, size=(T - 1, nu))
    engine = RolloutEngine(model, nthread=0)
    rollout, _ = engine.rollout(start, np.concatenate([u, u[-1:]])[None])
    nominal = rollout.row(0)
    d = DerivativeEngine(task, model, centered=True).compute(nominal, config)
    du, dx0 = return_gradient(d)

    step = 1e-5
    perturbed = np.repeat(u[None], 2 * u.size, axis=0)
    for k in range(u.size):
        perturbed[2 * k].flat[k] += step
        perturbed[2 * k + 1].flat[k] -= step
    J = _returns(RolloutEngine(model, nthread=0), task, config, start, perturbed)
    fd_u = ((J[0::2] - J[1::2]) / (2 * step)).reshape(T - 1, nu)
    scale = np.abs(fd_u).max()
    np.testing.assert_allclose(du, fd_u, atol=_GRAD_TOL * scale, err_msg="dJ/du")

    # Initial state, in the tangent space: dq by integration, then qvel and act.
    nv, na = model.nv, model.na
    fd_x = np.empty(2 * nv + na)
    qpos_plus, qpos_minus = (DofPerturbation(model).apply(start.qpos, s) for s in (step, -step))
    for k in range(2 * nv + na):
        Js = []
        for sign, qp in ((1, qpos_plus), (-1, qpos_minus)):
            qpos, qvel, act = start.qpos.copy(), start.qvel.copy(), start.act.copy()
            if k < nv:
                qpos = qp[k]
            elif k < 2 * nv:
                qvel[k - nv] += sign * step
            else:
                act[k - 2 * nv] += sign * step
            s = State(start.time, qpos, qvel, act, start.mocap_pos, start.mocap_quat, start.userdata)
            Js.append(_returns(RolloutEngine(model, nthread=0), task, config, s, u[None])[0])
        fd_x[k] = (Js[0] - Js[1]) / (2 * step)
    np.testing.assert_allclose(dx0, fd_x, atol=_GRAD_TOL * np.abs(fd_x).max(), err_msg="dJ/dx0")


def test_residual_jacobians_match_differences_through_physics(arm):
    # dr/dx from the batched residual difference with linearised sensors equals the difference
    # of residuals recomputed after mj_forward at perturbed states.
    task, start = arm
    model = task.model
    config = CostConfig.defaults(task.spec)
    rollout, _ = RolloutEngine(model, nthread=0).rollout(start, np.full((1, 3, 3), 0.1))
    traj = rollout.row(0)
    engine = DerivativeEngine(task, model, centered=True)
    _, _, C, D = engine.transition_jacobians(traj)
    r, rx, ru = engine.residual_jacobians(traj, C, D, config.params)
    data = mujoco.MjData(model)
    step = 1e-6
    nv = model.nv

    def residual_at(qpos, qvel, act, ctrl):
        start.to_data(data)
        data.qpos[:], data.qvel[:], data.act[:], data.ctrl[:] = qpos, qvel, act, ctrl
        mujoco.mj_forward(model, data)
        return task.residuals(Rollout.from_data(model, data), config.params)[0, 0]

    q0, v0, a0, u0 = traj.qpos[0, 0], traj.qvel[0, 0], traj.act[0, 0], traj.ctrl[0, 0]
    np.testing.assert_allclose(residual_at(q0, v0, a0, u0), r[0], atol=1e-12)
    for k in (0, 2, 3, nv + 1, 2 * nv):  # a ball dof, the elbow, the slide, a velocity, act
        plus, minus = [q0.copy(), v0.copy(), a0.copy()], [q0.copy(), v0.copy(), a0.copy()]
        if k < nv:
            plus[0] = DofPerturbation(model).apply(q0, step)[k]
            minus[0] = DofPerturbation(model).apply(q0, -step)[k]
        elif k < 2 * nv:
            plus[1][k - nv] += step
            minus[1][k - nv] -= step
        else:
            plus[2][k - 2 * nv] += step
            minus[2][k - 2 * nv] -= step
        fd = (residual_at(*plus, u0) - residual_at(*minus, u0)) / (2 * step)
        np.testing.assert_allclose(rx[0][:, k], fd, atol=1e-6, err_msg=f"dr/dx[{k}]")
    for j in range(model.nu):
        up, um = u0.copy(), u0.copy()
        up[j] += step
        um[j] -= step
        fd = (residual_at(q0, v0, a0, up) - residual_at(q0, v0, a0, um)) / (2 * step)
        np.testing.assert_allclose(ru[0][:, j], fd, atol=1e-6, err_msg=f"dr/du[{j}]")


def test_dof_perturbation_matches_mj_integratePos(arm):
    task, start = arm
    model = task.model
    got = DofPerturbation(model).apply(start.qpos, 0.03)
    for k in range(model.nv):
        expected = start.qpos.copy()
        vel = np.zeros(model.nv)
        vel[k] = 1.0
        mujoco.mj_integratePos(model, expected, vel, 0.03)
        np.testing.assert_allclose(got[k], expected, atol=1e-14, err_msg=f"dof {k}")
        diff = DofPerturbation(model).difference(start.qpos, got[k])
        np.testing.assert_allclose(diff, 0.03 * vel, atol=1e-12)


def test_skipped_knots_are_interpolated(arm):
    task, start = arm
    model = task.model
    np.testing.assert_array_equal(evaluated_knots(10, 2), [0, 3, 6, 8, 9])
    np.testing.assert_array_equal(evaluated_knots(10, 0), np.arange(10))
    rollout, _ = RolloutEngine(model, nthread=0).rollout(start, np.full((1, 10, 3), 0.2))
    traj = rollout.row(0)
    full = DerivativeEngine(task, model).transition_jacobians(traj)
    skipped = DerivativeEngine(task, model, skip=2).transition_jacobians(traj)
    for M_full, M_skip in zip(full, skipped):
        np.testing.assert_array_equal(M_skip[[0, 3, 6, 8]], M_full[[0, 3, 6, 8]])
        np.testing.assert_allclose(M_skip[1], (2 * M_full[0] + M_full[3]) / 3, rtol=1e-12,
                                   atol=1e-15)


def test_threads_give_identical_derivatives(arm):
    task, start = arm
    rollout, _ = RolloutEngine(task.model, nthread=0).rollout(start, np.full((1, 8, 3), 0.1))
    traj = rollout.row(0)
    one = DerivativeEngine(task, task.model, nthread=1).transition_jacobians(traj)
    two = DerivativeEngine(task, task.model, nthread=2).transition_jacobians(traj)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)


def test_rk4_is_rejected_naming_the_setting():
    task = make_task(ARM_XML.replace('integrator="Euler"', 'integrator="RK4"'), ArmTask)
    with pytest.raises(InvalidArgumentError, match="agent_integrator"):
        DerivativeEngine(task, task.model)


def test_batched_position_difference_matches_mj_differentiatePos(arm):
    task, start = arm
    model = task.model
    rng = np.random.default_rng(5)
    qpos = np.empty((4, model.nq))
    for i in range(4):
        q = start.qpos.copy()
        mujoco.mj_integratePos(model, q, rng.normal(size=model.nv), 0.7)
        qpos[i] = q
    got = DofPerturbation(model).difference(start.qpos, qpos)
    for i in range(4):
        expected = np.empty(model.nv)
        mujoco.mj_differentiatePos(model, expected, 1.0, start.qpos, qpos[i])
        np.testing.assert_allclose(got[i], expected, atol=1e-12)


def test_forward_residual_differences_agree_with_central(arm):
    # Forward differences err by O(step) = O(1e-6) of the residual's curvature; central by
    # O(step^2). On the arm they agree to 1e-5 absolute.
    task, start = arm
    config = CostConfig.defaults(task.spec)
    rollout, _ = RolloutEngine(task.model, nthread=0).rollout(start, np.full((1, 6, 3), 0.2))
    traj = rollout.row(0)
    central = DerivativeEngine(task, task.model, centered=True)
    forward = DerivativeEngine(task, task.model, centered=False)
    _, _, C, D = central.transition_jacobians(traj)
    _, rx_c, ru_c = central.residual_jacobians(traj, C, D, config.params)
    _, rx_f, ru_f = forward.residual_jacobians(traj, C, D, config.params)
    np.testing.assert_allclose(rx_f, rx_c, atol=1e-5)
    np.testing.assert_allclose(ru_f, ru_c, atol=1e-5)
