"""Vectorised quaternion arithmetic for residuals (MuJoCo's ``w, x, y, z`` convention).

Every function broadcasts over leading axes, so a residual applies them to whole ``(B, T, 4)``
rollout arrays at once. They match MuJoCo's ``mju_mulQuat``, ``mju_negQuat``, ``mju_rotVecQuat``
and ``mju_subQuat`` (tested against them); the tangent space (``tangent.py``) uses them too.
"""

from __future__ import annotations

import numpy as np


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(..., 4)`` the product ``a * b``."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def conj(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` the conjugate (the inverse of a unit quaternion)."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` the vector ``v`` rotated by the unit quaternion ``q``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def log(q: np.ndarray) -> np.ndarray:
    """``(..., 3)`` rotation vectors of unit quaternions ``(..., 4)``, the shorter way round.

    ``q`` and ``-q`` are the same rotation.
    """
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return v * scale[..., None]


def sub(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """``(..., 3)`` the rotation vector taking ``qb`` to ``qa`` (as ``mju_subQuat(qa, qb)``).

    It is the angular velocity that, integrated for unit time from ``qb``, reaches ``qa``.
    """
    return log(mul(conj(qb), qa))


def angle(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """``(...)`` the angle (rad, in [0, pi]) between two orientations."""
    return np.linalg.norm(sub(qa, qb), axis=-1)


def from_axis_angle(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(..., 4)`` the rotation by ``theta`` (rad) about the unit ``axis`` ``(..., 3)``."""
    theta = np.asarray(theta, dtype=float)[..., None]
    return np.concatenate([np.cos(theta / 2), np.sin(theta / 2) * axis], axis=-1)


def random(rng: np.random.Generator, shape: tuple[int, ...] = ()) -> np.ndarray:
    """``(*shape, 4)`` uniformly distributed unit quaternions."""
    q = rng.standard_normal(shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
