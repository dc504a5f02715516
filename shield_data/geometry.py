"""Rotations in one place: quaternions (w, x, y, z), rotation vectors and yaw matrices, batched in numpy.

Scalar operations that MuJoCo already has (``mju_mulQuat``) are used through it; the batched forms below
are what MuJoCo lacks (it works on one quaternion per call). The env's per-step hot path keeps its own
float arithmetic for speed (see ``sim_collect/env.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "quat_conj",
    "quat_mul",
    "quat_mul1",
    "quat_to_matrix",
    "quat_to_rotvec",
    "rotate_inverse_rotvec",
    "rotvec_to_quat",
    "rotvecs_to_quats",
    "rotz",
    "yaw_quat",
]


def rotvec_to_quat(rotvec: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of one rotation vector (axis * angle, rad).

    The sign is not canonicalised (``w < 0`` for angles above pi), so :func:`quat_to_rotvec` returns the
    same vector for every angle below 2 pi. Non-finite input gives non-finite output, never an error.
    """
    rx, ry, rz = (float(v) for v in rotvec)
    angle = math.hypot(rx, ry, rz)
    if angle == 0.0:
        return 1.0, 0.0, 0.0, 0.0
    if not math.isfinite(angle):
        return math.nan, math.nan, math.nan, math.nan
    k = math.sin(0.5 * angle) / angle
    return math.cos(0.5 * angle), rx * k, ry * k, rz * k


def rotvecs_to_quats(rotvecs: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) ``(w, x, y, z)`` of rotation vectors (..., 3): :func:`rotvec_to_quat` batched."""
    rv = np.asarray(rotvecs, np.float64)
    angle = np.linalg.norm(rv, axis=-1)
    k = np.divide(np.sin(0.5 * angle), angle, out=np.full_like(angle, 0.5), where=angle > 0)
    return np.concatenate([np.cos(0.5 * angle)[..., None], rv * k[..., None]], axis=-1)


def quat_to_rotvec(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of quaternions (..., 4) in ``(w, x, y, z)`` order; need not be unit length."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])  # exact for small angles too, unlike 2*arccos(w)
    k = np.divide(angle, s, out=np.zeros_like(s), where=s > 0)
    return v * k[..., None]


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions in (w, x, y, z) order (batched ``mju_mulQuat``)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_mul1(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """One Hamilton product ``a * b`` through ``mujoco.mju_mulQuat``."""
    import mujoco  # here, not at the top: the log and dataset readers need no MuJoCo

    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, np.float64), np.asarray(b, np.float64))
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugates (inverse rotations of unit quaternions) of (..., 4) quaternions (batched ``mju_negQuat``)."""
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of unit (..., 4) quaternions (w, x, y, z) (batched ``mju_quat2Mat``)."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotz(angle: float) -> np.ndarray:
    """3x3 rotation matrix about z by ``angle`` rad."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation about z by ``yaw`` rad."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def rotate_inverse_rotvec(rotvec: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R(rotvec)^T v`` for batches (..., 3) of rotation vectors and vectors (Rodrigues with -angle)."""
    rv, v = np.asarray(rotvec, float), np.asarray(v, float)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    k = np.divide(rv, angle, out=np.zeros_like(rv), where=angle > 0)
    c, s = np.cos(angle), np.sin(angle)
    kv = np.sum(k * v, axis=-1, keepdims=True)
    return v * c - np.cross(k, v) * s + k * kv * (1 - c)
