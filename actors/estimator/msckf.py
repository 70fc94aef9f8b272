"""The MSCKF update: triangulate a finished feature track from the window of clones, project its
residual onto the left null space of the point Jacobian, gate it, and update.

Chosen over an EKF with landmark states because the state stays small (15 + 6 per clone) however
many features are tracked, and features are used once their whole track is known.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from actors.estimator.imu_state import FilterState
from actors.estimator.so3 import skew


@dataclass(frozen=True)
class Observation:
    clone_stamp_ns: int
    left: np.ndarray  # (2,) normalised image coordinates (x/z, y/z)
    right: np.ndarray | None  # (2,) or None


@dataclass(frozen=True)
class StereoRig:
    """Left camera in the body, and the right camera `baseline_m` along the left camera's +x."""

    body_from_camera: np.ndarray  # (4, 4)
    baseline_m: float

    @property
    def r_cb(self) -> np.ndarray:
        return self.body_from_camera[:3, :3].T

    @property
    def t_cb(self) -> np.ndarray:
        return -self.r_cb @ self.body_from_camera[:3, 3]


def _views(state: FilterState, obs: list[Observation], rig: StereoRig):
    """Per measurement: clone index, camera-from-world rotation, camera centre, offset, measured xy."""
    index = {c.stamp_ns: k for k, c in enumerate(state.clones)}
    r_bc, t_bc = rig.body_from_camera[:3, :3], rig.body_from_camera[:3, 3]
    rows = []
    for o in obs:
        k = index.get(o.clone_stamp_ns)
        if k is None:
            continue
        c = state.clones[k]
        r_wc = c.rotation @ r_bc
        centre = c.position + c.rotation @ t_bc
        rows.append((k, r_wc, centre, 0.0, o.left))
        if o.right is not None:
            rows.append((k, r_wc, centre + r_wc[:, 0] * rig.baseline_m, rig.baseline_m, o.right))
    return rows


def triangulate(rows, iterations: int = 6) -> np.ndarray | None:
    """Midpoint least squares, then Gauss-Newton on the reprojection error; None if ill-posed."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for _, r_wc, centre, _, xy in rows:
        d = r_wc @ np.array([xy[0], xy[1], 1.0])
        d /= np.linalg.norm(d)
        m = np.eye(3) - np.outer(d, d)
        a += m
        b += m @ centre
    eig = np.linalg.eigvalsh(a)
    if eig[0] < 1e-4 * eig[-1]:
        return None  # the rays are nearly parallel: no depth
    p = np.linalg.solve(a, b)
    for _ in range(iterations):
        jtj = np.zeros((3, 3))
        jtr = np.zeros(3)
        for _, r_wc, centre, _, xy in rows:
            pc = r_wc.T @ (p - centre)
            if pc[2] <= 0.05:
                return None
            iz = 1.0 / pc[2]
            res = xy - pc[:2] * iz
            jp = np.array([[iz, 0.0, -pc[0] * iz * iz], [0.0, iz, -pc[1] * iz * iz]]) @ r_wc.T
            jtj += jp.T @ jp
            jtr += jp.T @ res
        step = np.linalg.solve(jtj + 1e-9 * np.eye(3), jtr)
        p = p + step
        if step @ step < 1e-12:
            break
    return p


def feature_jacobian(state: FilterState, rows, point: np.ndarray, rig: StereoRig):
    """Residuals (2M,), state Jacobian (2M, n) and point Jacobian (2M, 3) of one feature."""
    n = state.cov.shape[0]
    m = len(rows)
    r = np.zeros(2 * m)
    hx = np.zeros((2 * m, n))
    hf = np.zeros((2 * m, 3))
    r_cb, t_cb = rig.r_cb, rig.t_cb
    for j, (k, _, _, offset, xy) in enumerate(rows):
        c = state.clones[k]
        p_b = c.rotation.T @ (point - c.position)
        p_c = r_cb @ p_b + t_cb
        p_c[0] -= offset
        iz = 1.0 / p_c[2]
        jproj = np.array([[iz, 0.0, -p_c[0] * iz * iz], [0.0, iz, -p_c[1] * iz * iz]])
        r[2 * j : 2 * j + 2] = xy - p_c[:2] * iz
        jc = jproj @ r_cb
        i = state.clone_index(k)
        hx[2 * j : 2 * j + 2, i : i + 3] = jc @ skew(p_b)
        hx[2 * j : 2 * j + 2, i + 3 : i + 6] = -jc @ c.rotation.T
        hf[2 * j : 2 * j + 2] = jc @ c.rotation.T
    return r, hx, hf


@lru_cache(maxsize=512)
def chi2_threshold(prob: float, dof: int) -> float:
    return float(chi2.ppf(prob, dof))


def nullspace_project(r: np.ndarray, hx: np.ndarray, hf: np.ndarray):
    q, _ = np.linalg.qr(hf, mode="complete")
    a = q[:, 3:]
    return a.T @ r, a.T @ hx


@dataclass
class UpdateStats:
    features_used: int = 0
    features_rejected: int = 0
    rows: int = 0


def msckf_update(
    state: FilterState,
    tracks: list[list[Observation]],
    rig: StereoRig,
    sigma: float,
    chi2_prob: float = 0.95,
    max_depth_m: float = 40.0,
) -> UpdateStats:
    """Use every track that triangulates and passes its chi-square gate, in one stacked update."""
    stats = UpdateStats()
    state.flush()
    blocks_r, blocks_h = [], []
    for obs in tracks:
        rows = _views(state, obs, rig)
        if len(rows) < 3:
            continue
        point = triangulate(rows)
        if point is None or np.linalg.norm(point - state.position) > max_depth_m:
            stats.features_rejected += 1
            continue
        r, hx, hf = feature_jacobian(state, rows, point, rig)
        r_o, h_o = nullspace_project(r, hx, hf)
        s = h_o @ state.cov @ h_o.T + sigma * sigma * np.eye(len(r_o))
        gamma = float(r_o @ np.linalg.solve(s, r_o))
        if gamma > chi2_threshold(chi2_prob, len(r_o)):
            stats.features_rejected += 1
            continue
        blocks_r.append(r_o)
        blocks_h.append(h_o)
        stats.features_used += 1
    if not blocks_r:
        return stats
    r = np.concatenate(blocks_r)
    h = np.vstack(blocks_h)
    if h.shape[0] > h.shape[1]:  # compress tall systems: same information, fewer rows
        q, t = np.linalg.qr(h)
        r, h = q.T @ r, t
    stats.rows = len(r)
    state.ekf_update(h, r, sigma)
    return stats
