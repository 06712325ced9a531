"""Derivatives along trajectories against brute-force finite differences of the total return."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from conftest import make_task

from recede.server.engine import derivatives as derivatives_module
from recede.server.engine.cost import evaluate
from recede.server.engine.derivatives import (
    DerivativeEngine,
    evaluated_knots,
    return_gradient,
)
from recede.server.engine.errors import InvalidArgumentError
from recede.server.engine.parameters import CostConfig
from recede.server.engine.rollout import RolloutEngine
from recede.server.engine.state import State
from recede.server.engine.tangent import DofPerturbation
from recede.server.engine.task import Rollout, Task

# An arm on a ball joint, a hinge and a slide (quaternions in qpos), with a site the residual
# reads through a sensor, and a mocap goal. Euler, no contacts: smooth dynamics to difference.
ARM_XML = """
<mujoco>
  <option timestep="0.01" integrator="Euler"><flag contact="disable"/></option>
  <worldbody>
    <body name="goal" mocap="true" pos="0.3 0.2 0.8">
      <geom size="0.01" contype="0" conaffinity="0"/>
    </body>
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
            s = State(start.time, qpos, qvel, act, start.mocap_pos, start.mocap_quat,
                      start.userdata)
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


# Interpolated knots are convex combinations of two evaluated ones: only round-off separates
# the engine's blend from the test's.
_INTERP_TOL = 1e-12


def test_skipped_knots_are_interpolated(arm):
    task, start = arm
    model = task.model
    np.testing.assert_array_equal(evaluated_knots(10, 2), [0, 3, 6, 8, 9])
    np.testing.assert_array_equal(evaluated_knots(10, 0), np.arange(10))
    # The last two knots are evaluated even off the stride, and short horizons stay in range.
    np.testing.assert_array_equal(evaluated_knots(9, 2), [0, 3, 6, 7, 8])
    np.testing.assert_array_equal(evaluated_knots(2, 3), [0, 1])
    np.testing.assert_array_equal(evaluated_knots(1, 0), [0])
    rollout, _ = RolloutEngine(model, nthread=0).rollout(start, np.full((1, 10, 3), 0.2))
    traj = rollout.row(0)
    full = DerivativeEngine(task, model).transition_jacobians(traj)
    skipped = DerivativeEngine(task, model, skip=2).transition_jacobians(traj)
    knots = evaluated_knots(10, 2)
    for name, M_full, M_skip in zip("ABCD", full, skipped):
        # A and B stop at T-2, C and D at T-1: every knot of each is either evaluated or lies
        # strictly between two evaluated ones (gaps 0-3 and 3-6 test the weights off a = 0,
        # 6-8 the last gap of A and B).
        evaluated = knots[knots < len(M_full)]
        np.testing.assert_array_equal(M_skip[evaluated], M_full[evaluated], err_msg=name)
        for k in sorted(set(range(len(M_full))) - set(evaluated)):
            a, b = evaluated[evaluated < k].max(), evaluated[evaluated > k].min()
            w = (k - a) / (b - a)
            np.testing.assert_allclose(M_skip[k], (1 - w) * M_full[a] + w * M_full[b],
                                       rtol=_INTERP_TOL, atol=_INTERP_TOL * np.abs(M_full).max(),
                                       err_msg=f"{name}[{k}]")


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
    with pytest.raises(InvalidArgumentError, match="agent_integrator") as caught:
        DerivativeEngine(task, task.model)
    # The message is the user's fix: it names the limitation and every integrator that works.
    assert str(caught.value) == (
        "derivative planners need a planning integrator that mjd_transitionFD supports; the "
        "planning model uses RK4: set agent_integrator to 0 (Euler), 2 (implicit) or 3 "
        "(implicitfast)"
    )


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


# The arm with its elbow and slide pushed past joint limits (two active constraints, so the
# solver's result depends on its warmstart) and a sensor that reads the control directly (so
# D is not zero).
LIMITED_ARM_XML = ARM_XML.replace(
    'damping="0.1"/>', 'damping="0.1" range="-0.3 0.3"/>').replace(
    'damping="0.5"/>', 'damping="0.5" range="-0.02 0.02"/>').replace(
    '<framepos name="tip" objtype="site" objname="tip"/>',
    '<framepos name="tip" objtype="site" objname="tip"/><actuatorfrc name="frc" actuator="m0"/>')


def _fresh_transition(model, traj, t, epsilon, centered):
    """``mjd_transitionFD`` at knot ``t`` from a new ``MjData`` (no solver history)."""
    d = mujoco.MjData(model)
    d.time = traj.time[0, t]
    d.qpos[:], d.qvel[:], d.act[:] = traj.qpos[0, t], traj.qvel[0, t], traj.act[0, t]
    d.ctrl[:], d.userdata[:] = traj.ctrl[0, t], traj.userdata[0, t]
    d.mocap_pos[:], d.mocap_quat[:] = traj.mocap_pos[0, t], traj.mocap_quat[0, t]
    nx, nu, ns = 2 * model.nv + model.na, model.nu, model.nsensordata
    out = (np.zeros((nx, nx)), np.zeros((nx, nu)), np.zeros((ns, nx)), np.zeros((ns, nu)))
    mujoco.mjd_transitionFD(model, d, epsilon, centered, *out)
    return out


@pytest.mark.parametrize("centered", [None, True], ids=["default-forward", "centred"])
def test_transition_jacobians_equal_mjd_transitionFD_from_fresh_data(arm, centered):
    # Each knot must be differenced as if from a new MjData: the engine's reused data may not
    # carry the previous knot's solver warmstart, and its default is forward differences.
    _, start = arm  # the elbow (0.4) and the slide (0.05) start past the limits below
    task = make_task(LIMITED_ARM_XML, ArmTask)
    model = task.model
    rollout, _ = RolloutEngine(model, nthread=0).rollout(start, np.full((1, 6, 3), 0.3))
    traj = rollout.row(0)
    data = mujoco.MjData(model)
    start.to_data(data)
    mujoco.mj_forward(model, data)
    assert data.nefc == 2  # both limits active: the warmstart matters
    engine = (DerivativeEngine(task, model) if centered is None
              else DerivativeEngine(task, model, centered=centered))
    A, B, C, D = engine.transition_jacobians(traj)
    assert A.shape == (5, engine.nx, engine.nx) and C.shape == (6, model.nsensordata, engine.nx)
    assert np.abs(D).max() > 0.5  # the actuator-force sensor reads the control
    for t in range(6):
        fA, fB, fC, fD = _fresh_transition(model, traj, t, 1e-6, bool(centered))
        if t < 5:
            np.testing.assert_array_equal(A[t], fA, err_msg=f"A[{t}]")
            np.testing.assert_array_equal(B[t], fB, err_msg=f"B[{t}]")
        np.testing.assert_array_equal(C[t], fC, err_msg=f"C[{t}]")
        np.testing.assert_array_equal(D[t], fD, err_msg=f"D[{t}]")


# A point mass on two slides with quadratic terms of residuals linear in (x, u): the
# Gauss-Newton derivatives are then exact and known by hand. The residual reads the control
# only through an actuator-force sensor (so dr/du comes from D), and reads a task parameter,
# userdata, the mocap goal's position and orientation and a sensor by name.
LINEAR_XML = """
<mujoco>
  <option timestep="0.01" integrator="Euler" gravity="0 0 0"><flag contact="disable"/></option>
  <size nuserdata="1"/>
  <worldbody>
    <body name="goal" mocap="true" pos="0.3 -0.2 0" quat="0.8 0.6 0 0">
      <geom size="0.01" contype="0" conaffinity="0"/>
    </body>
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom type="sphere" size="0.02" mass="0.5"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="ux" joint="x" ctrlrange="-2 2"/>
    <motor name="uy" joint="y" ctrlrange="-2 2"/>
  </actuator>
  <custom>
    <numeric name="agent_horizon" data="0.05"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="residual_offset" data="0.7"/>
  </custom>
  <sensor>
    <user name="Mix" dim="1" user="0 2 0 10"/>
    <user name="Goal" dim="2" user="0 3 0 10"/>
    <actuatorfrc name="frc" actuator="ux"/>
  </sensor>
</mujoco>
"""

# Forward differences of a linear residual err only by round-off, ~1e-16 / 1e-6 per unit of
# residual, times weights of a few units: 1e-7 leaves a wide margin.
_HAND_TOL = 1e-7


class LinearTask(Task):
    name = "linear"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._goal = self.mocap("goal")

    def residual(self, rollout, params):
        r = np.empty(rollout.shape + (3,))
        r[..., 0] = (rollout.qvel[..., 0] + rollout.sensor("frc")[..., 0]
                     - params["offset"] * rollout.userdata[..., 0])
        r[..., 1] = rollout.qpos[..., 0] - rollout.mocap_pos[..., self._goal, 0]
        r[..., 2] = rollout.qpos[..., 1] - rollout.mocap_quat[..., self._goal, 1]
        return r


def _linear_trajectory(T):
    task = make_task(LINEAR_XML, LinearTask)
    data = mujoco.MjData(task.model)
    data.qpos[:], data.qvel[:], data.userdata[:] = [0.1, -0.3], [0.4, 0.2], [0.5]
    actions = np.random.default_rng(1).uniform(-1, 1, size=(1, T, task.model.nu))
    rollout, _ = RolloutEngine(task.model, nthread=0).rollout(State.from_data(data), actions)
    return task, rollout.row(0)


@pytest.mark.parametrize("T, centered, risk", [(1, False, 0.0), (5, False, 0.3), (5, True, 0.0)])
def test_cost_derivatives_equal_hand_values_on_a_linear_task(T, centered, risk):
    task, traj = _linear_trajectory(T)
    defaults = CostConfig.defaults(task.spec)
    config = CostConfig(defaults.weights, risk, defaults.params)
    d = DerivativeEngine(task, task.model, centered=centered).compute(traj, config)

    # By hand, in the tangent space x = (dq_x, dq_y, v_x, v_y): l = w0/2 r0^2 + w1/2 (r1^2 + r2^2)
    # with r0 = v_x + u_x - offset * userdata, r1 = q_x - goal_x, r2 = q_y - goal_quat_y.
    w0, w1 = defaults.weights
    q, v, u = traj.qpos[0], traj.qvel[0], traj.ctrl[0]
    r0 = v[:, 0] + u[:, 0] - 0.7 * 0.5
    r1 = q[:, 0] - traj.mocap_pos[0, :, 0, 0]
    r2 = q[:, 1] - traj.mocap_quat[0, :, 0, 1]
    zero = np.zeros(T)
    l = 0.5 * w0 * r0**2 + 0.5 * w1 * (r1**2 + r2**2)
    lx = np.stack([w1 * r1, w1 * r2, w0 * r0, zero], axis=-1)
    lu = np.stack([w0 * r0, zero], axis=-1)
    lxx = np.broadcast_to(np.diag([w1, w1, w0, 0.0]), (T, 4, 4))
    luu = np.broadcast_to(np.diag([w0, 0.0]), (T, 2, 2))
    lxu = np.zeros((T, 4, 2))
    lxu[:, 2, 0] = w0
    if risk:  # rho = (e^{R l} - 1) / R and its Gauss-Newton chain rule
        s = np.exp(risk * l)[:, None]
        s2 = s[..., None]
        l, lx, lu, lxx, luu, lxu = (
            np.expm1(risk * l) / risk, s * lx, s * lu,
            s2 * lxx + risk * s2 * lx[:, :, None] * lx[:, None, :],
            s2 * luu + risk * s2 * lu[:, :, None] * lu[:, None, :],
            s2 * lxu + risk * s2 * lx[:, :, None] * lu[:, None, :])
    for name, got, expected in (("value", d.cost.value, l), ("x", d.cost.x, lx),
                                ("u", d.cost.u, lu), ("xx", d.cost.xx, lxx),
                                ("uu", d.cost.uu, luu), ("xu", d.cost.xu, lxu)):
        np.testing.assert_allclose(got, expected / T, rtol=_HAND_TOL, atol=_HAND_TOL,
                                   err_msg=name)
    # The per-knot values sum to the total return, as the planners' line searches assume.
    r = task.residuals(traj, config.params)
    J = evaluate(task.spec.terms, config.weights, risk, r, np.zeros(1, bool)).returns[0]
    np.testing.assert_allclose(d.cost.value.sum(), J, rtol=1e-12)
    assert d.A.shape == (T - 1, 4, 4) and d.B.shape == (T - 1, 4, 2)


def test_phase_timings_are_clock_differences(arm, monkeypatch):
    # A scripted clock makes the accounting exact without asserting real durations: compute()
    # reads it before and after each phase.
    task, start = arm
    rollout, _ = RolloutEngine(task.model, nthread=0).rollout(start, np.full((1, 4, 3), 0.1))
    traj, config = rollout.row(0), CostConfig.defaults(task.spec)
    engine = DerivativeEngine(task, task.model, nthread=1)
    real = engine.compute(traj, config)
    for seconds in (real.transition_seconds, real.residual_seconds, real.cost_seconds):
        assert np.isfinite(seconds) and seconds >= 0.0
    ticks = iter([10.0, 11.5, 13.75, 20.0])
    clock = SimpleNamespace(perf_counter=lambda: next(ticks))
    monkeypatch.setattr(derivatives_module, "_time", clock)
    d = engine.compute(traj, config)
    assert (d.transition_seconds, d.residual_seconds, d.cost_seconds) == (1.5, 2.25, 6.25)


def test_for_planner_takes_every_difference_setting(arm):
    task, start = arm
    settings = SimpleNamespace(fd_epsilon=1e-4, fd_centered=True, derivative_skip=2)
    engine = DerivativeEngine.for_planner(task, task.model, settings)
    assert (engine.epsilon, engine.centered, engine.skip) == (1e-4, True, 2)
    # Each setting changes the Jacobians (the step, the scheme, the interpolation), so equality
    # with an engine built from the same values shows they are all used.
    rollout, _ = RolloutEngine(task.model, nthread=0).rollout(start, np.full((1, 7, 3), 0.1))
    traj = rollout.row(0)
    explicit = DerivativeEngine(task, task.model, epsilon=1e-4, centered=True, skip=2)
    for a, b in zip(engine.transition_jacobians(traj), explicit.transition_jacobians(traj)):
        np.testing.assert_array_equal(a, b)


def test_each_knot_is_differenced_once_on_the_engine_threads(arm, monkeypatch):
    # Records which knot (by its time) each mjd_transitionFD call differences, and on which
    # thread: one thread means the caller's alone; more means named worker threads, which
    # close() stops (and close() may be called again).
    task, start = arm
    calls = []
    original = mujoco.mjd_transitionFD

    def recording(m, d, *args):
        calls.append((d.time, threading.current_thread()))
        original(m, d, *args)

    monkeypatch.setattr(mujoco, "mjd_transitionFD", recording)
    T, skip = 9, 1
    rollout, _ = RolloutEngine(task.model, nthread=0).rollout(start, np.full((1, T, 3), 0.1))
    traj = rollout.row(0)
    caller = threading.current_thread()
    for nthread in (1, 2, 3):
        calls.clear()
        engine = DerivativeEngine(task, task.model, skip=skip, nthread=nthread)
        assert engine.nthread == nthread
        engine.transition_jacobians(traj)
        np.testing.assert_array_equal(sorted(t for t, _ in calls),
                                      traj.time[0, evaluated_knots(T, skip)])
        workers = {th for _, th in calls if th is not caller}
        if nthread == 1:
            assert not workers
        else:
            assert workers
            assert {th.name for th in workers} <= {"recede-derivatives_0", "recede-derivatives_1"}
        before = engine.transition_jacobians(traj)
        engine.close()
        assert not any(th.is_alive() for th in workers)
        engine.close()
        # A closed engine still differences every knot, on the caller's thread.
        calls.clear()
        after = engine.transition_jacobians(traj)
        assert {th for _, th in calls} == {caller}
        for a, b in zip(before, after):
            np.testing.assert_array_equal(a, b)
