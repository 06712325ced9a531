"""Vectorised quaternions against MuJoCo's own functions."""

from __future__ import annotations

import mujoco
import numpy as np

from recede.server import quat

TOL = 1e-12


def _pairs(n=50):
    rng = np.random.default_rng(0)
    return quat.random(rng, (n,)), quat.random(rng, (n,)), rng.standard_normal((n, 3))


def test_mul_rotate_and_sub_match_mujoco():
    a, b, v = _pairs()
    out4, out3 = np.empty(4), np.empty(3)
    for qa, qb, x, m, r, s in zip(a, b, v, quat.mul(a, b), quat.rotate(a, v), quat.sub(a, b)):
        mujoco.mju_mulQuat(out4, qa, qb)
        np.testing.assert_allclose(m, out4, atol=TOL)
        mujoco.mju_rotVecQuat(out3, x, qa)
        np.testing.assert_allclose(r, out3, atol=TOL)
        mujoco.mju_subQuat(out3, qa, qb)
        np.testing.assert_allclose(s, out3, atol=1e-10)


def test_sub_of_equal_orientations_is_zero_and_sign_free():
    a, _, _ = _pairs()
    np.testing.assert_allclose(quat.sub(a, a), 0.0, atol=TOL)
    np.testing.assert_allclose(quat.sub(a, -a), 0.0, atol=TOL)  # q and -q: the same rotation
    q = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.7)
    np.testing.assert_allclose(quat.angle(q, np.array([1.0, 0, 0, 0])), 0.7, atol=TOL)


def test_broadcasting_over_batch_and_time():
    a, b, _ = _pairs(12)
    a, b = a.reshape(3, 4, 4), b.reshape(3, 4, 4)
    assert quat.sub(a, b[:, :1]).shape == (3, 4, 3)
    assert quat.mul(a, b).shape == (3, 4, 4)
