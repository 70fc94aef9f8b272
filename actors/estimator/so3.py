"""Rotation helpers: skew matrices (one or a batch) and the exponential map."""

from __future__ import annotations

import math

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# skew(v)_ij = -eps_ijk v_k: the Levi-Civita symbol turns a batch of skew matrices into one einsum.
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_EYE3 = np.eye(3)


def skew_batch(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) skew matrices of the rows of v (N, 3)."""
    return np.einsum("ijk,nk->nij", -_EPS, v)


def exp_so3_rows(x: float, y: float, z: float) -> tuple[float, ...]:
    """Rodrigues on Python floats: the rotation matrix of (x, y, z), row by row (9 floats).

    I + sin(t)/t K + (1 - cos t)/t^2 K^2 with K^2 = v v^T - t^2 I. For one small rotation, plain float
    arithmetic costs a fraction of a numpy call. Written plainly, (1 - cos t)/t^2 loses nothing that
    matters: where it cancels, its absolute error of about 1e-16 multiplies K^2 ~ t^2."""
    t2 = x * x + y * y + z * z
    if t2 > 0.0:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    else:
        a, b = 1.0, 0.5
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return (
        1.0 + b * (x * x - t2),
        bxy - a * z,
        bxz + a * y,
        bxy + a * z,
        1.0 + b * (y * y - t2),
        byz - a * x,
        bxz - a * y,
        byz + a * x,
        1.0 + b * (z * z - t2),
    )


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix of a rotation vector."""
    x, y, z = np.asarray(phi, float).tolist()
    return np.array(exp_so3_rows(x, y, z)).reshape(3, 3)


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """The nearest rotation to r (3, 3), or to each of a stack (N, 3, 3)."""
    u, _, vt = np.linalg.svd(r)
    return u @ vt
