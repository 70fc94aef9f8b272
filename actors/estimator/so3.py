"""Rotation helpers: skew matrices and the exponential map, for one vector or a batch of them."""

from __future__ import annotations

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


def exp_so3_batch(phi: np.ndarray) -> np.ndarray:
    """Rodrigues for each row of phi (N, 3): (N, 3, 3) rotation matrices.

    Written plainly, sin(t)/t and (1 - cos t)/t^2 lose nothing that matters: where (1 - cos t)
    cancels, its absolute error of about 1e-16 is multiplied by K^2 ~ t^2. Only t = 0 needs a guard
    (any finite coefficient times K = 0)."""
    angle = np.sqrt(np.einsum("ni,ni->n", phi, phi))[:, None, None]
    angle = angle + (angle == 0.0)
    k = skew_batch(phi)
    return _EYE3 + (np.sin(angle) / angle) * k + ((1.0 - np.cos(angle)) / (angle * angle)) * (k @ k)


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix of a rotation vector."""
    return exp_so3_batch(np.reshape(np.asarray(phi, float), (1, 3)))[0]


def orthonormalize(r: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(r)
    return u @ vt
