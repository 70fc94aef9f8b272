"""The MSCKF update one feature at a time, in plain loops: the oracle the batched routines in
`actors.estimator.msckf` are tested against (same maths, written the obvious way)."""

from __future__ import annotations

import numpy as np

from actors.estimator.imu_state import FilterState
from actors.estimator.msckf import Observation, StereoRig, chi2_threshold
from actors.estimator.so3 import skew


def views(state: FilterState, obs: list[Observation], rig: StereoRig):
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
        return None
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


def nullspace_project(r: np.ndarray, hx: np.ndarray, hf: np.ndarray):
    q, _ = np.linalg.qr(hf, mode="complete")
    a = q[:, 3:]
    return a.T @ r, a.T @ hx


def gated_features(state, tracks, rig, sigma, chi2_prob=0.95, max_depth_m=40.0):
    """Per track: None (skipped: fewer than 3 views), 'rejected', or (r_o, h_o) that passed the gate."""
    out = []
    for obs in tracks:
        rows = views(state, obs, rig)
        if len(rows) < 3:
            out.append(None)
            continue
        point = triangulate(rows)
        if point is None or np.linalg.norm(point - state.position) > max_depth_m:
            out.append("rejected")
            continue
        r, hx, hf = feature_jacobian(state, rows, point, rig)
        r_o, h_o = nullspace_project(r, hx, hf)
        s = h_o @ state.cov @ h_o.T + sigma * sigma * np.eye(len(r_o))
        gamma = float(r_o @ np.linalg.solve(s, r_o))
        out.append("rejected" if gamma > chi2_threshold(chi2_prob, len(r_o)) else (r_o, h_o))
    return out
