"""The estimator's positions corrected from the fruit tracks before the count places its fruit.

A VIO's position wanders by a centimetre or two over a few seconds (its velocity error), and a track's
rays are then cast from a path bent against the real one: a fruit seen over half a metre of flight lands
centimetres off, its rays no longer meet, and its position is too loose to count. A VIO that sees
gravity keeps its attitude within a few tenths of a degree, which moves a fruit 1.5 m away by millimetres,
so only the position is corrected: an offset in the world frame, piecewise linear in time between knots,
added to every pose. It is fitted, with the landmarks the first pass placed well, to their box centres
(Huber loss on the reprojection), with two priors: the offset changes little from knot to knot (the
estimator's drift rate), and it stays small (the estimator is metric and anchored; this also holds the
fit's gauge, a shift or a scaling of the whole map and path together, which no reprojection sees).

scipy's sparse least squares rather than COLMAP's bundle adjuster: the pose model (a shared offset
curve in time, not one free pose per frame) is not one COLMAP offers, and this runs where pycolmap does
not install (the vehicle).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from actors.messages import CameraIntrinsics
from actors.reconstruction.triangulate import FrameObservations, Landmarks


@dataclass(frozen=True)
class PositionRefinementConfig:
    rounds: int = 3  # fit, re-triangulate, fit again (0: positions as the estimator gave them)
    knot_s: float = 0.25  # the offset's knots, in seconds of flight
    step_sigma_m: float = 0.01  # change of the offset from one knot to the next (drift of 4 cm/s)
    offset_sigma_m: float = 0.1  # size of the offset (the estimator's drift over a flight)
    huber_px: float = 1.0  # box centres further than this from a landmark's projection weigh less
    min_views: int = 5  # landmarks seen in fewer frames do not correct the path
    # views whose box is at least this share of the whole fruit's image across (at the landmark's depth):
    # a box cut by a leaf centres on the visible part, off the fruit's centre, and would bend the path
    min_whole_share: float = 0.8

    def __post_init__(self) -> None:
        for name in ("knot_s", "step_sigma_m", "offset_sigma_m", "huber_px"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"position refinement: {name} must be finite and > 0, got {v}")
        if self.rounds < 0 or self.min_views < 2:
            raise ValueError(
                f"position refinement: rounds must be >= 0 and min_views >= 2, got {self.rounds}, "
                f"{self.min_views}"
            )


@dataclass(frozen=True)
class OffsetCurve:
    """A world-frame offset (m) at any stamp: linear between knots `knot_s` apart from `t0_ns`, held
    at the ends."""

    t0_ns: int
    knot_s: float
    knots_m: np.ndarray  # (K, 3), K >= 2

    @classmethod
    def zero(cls, t0_ns: int, t1_ns: int, knot_s: float) -> OffsetCurve:
        k = int(np.ceil(max(t1_ns - t0_ns, 0) / 1e9 / knot_s)) + 2
        return cls(int(t0_ns), float(knot_s), np.zeros((k, 3)))

    def _weights(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = len(self.knots_m)
        u = np.clip((np.asarray(stamps_ns, np.int64) - self.t0_ns) / 1e9 / self.knot_s, 0.0, k - 1.0)
        lo = np.minimum(np.floor(u).astype(np.int64), k - 2)
        return lo, u - lo

    def at(self, stamps_ns: np.ndarray) -> np.ndarray:
        return _blend(self.knots_m, *self._weights(stamps_ns))


def _blend(knots: np.ndarray, lo: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Each stamp's offset: knot `lo` and the next, weighted `1 - a` and `a`."""
    return (1 - a)[:, None] * knots[lo] + a[:, None] * knots[lo + 1]


def refine_positions(
    frames: list[FrameObservations],
    landmarks: Landmarks,
    used: np.ndarray,
    cameras: dict[str, CameraIntrinsics],
    curve: OffsetCurve,
    cfg: PositionRefinementConfig,
    fruit_radius_m: float,
) -> tuple[OffsetCurve, dict]:
    """The offset curve that best fits the `used` landmarks' views, and what the fit did.

    `frames` carry poses that already include `curve` (the previous round's), so the fit starts from it
    and its priors weigh the whole offset, not this round's change. Frames without a pose are ignored."""
    frames = [f for f in frames if f.cam_from_world is not None]
    used = np.asarray(used, bool) & (np.asarray(landmarks.n_obs) >= cfg.min_views)
    which = {key: j for j, li in enumerate(np.flatnonzero(used)) for key in landmarks.merged_keys[li]}
    n_pts = int(used.sum())
    xyz = np.asarray(landmarks.xyz, np.float64)[used]
    fi, lj, uvn, fx = [], [], [], []
    for i, f in enumerate(frames):
        hits = [(idx, which[k]) for idx, k in enumerate(f.keys) if k in which]
        if not hits:
            continue
        intr = cameras[f.camera]
        idx, pt = np.array([h[0] for h in hits]), np.array([h[1] for h in hits])
        depth = (f.cam_from_world[:3, :3] @ xyz[pt].T).T[:, 2] + f.cam_from_world[2, 3]
        wh = np.asarray(f.box_wh_px if f.box_wh_px is not None else np.repeat(f.box_size_px[:, None], 2, 1))
        whole = 2 * fruit_radius_m * min(intr.fx, intr.fy) / np.maximum(depth, 1e-6)
        keep = (depth > 0) & (wh[idx].min(axis=1) >= cfg.min_whole_share * whole)
        idx, pt = idx[keep], pt[keep]
        if not len(idx):
            continue
        pts = np.asarray(f.uv, np.float64)[idx].reshape(-1, 1, 2)
        dist = np.asarray(intr.distortion, np.float64)
        uvn.append(cv2.undistortPoints(pts, intr.matrix(), dist).reshape(-1, 2))
        fi.append(np.full(len(idx), i))
        lj.append(pt)
        fx.append(np.full(len(idx), 0.5 * (intr.fx + intr.fy)))
    stats = {"landmarks": n_pts, "observations": int(sum(len(x) for x in fi)), "knots": len(curve.knots_m)}
    if n_pts == 0 or stats["observations"] < 2 * n_pts:
        return curve, stats | {"fitted": False}
    fi, lj, uvn, fx = (np.concatenate(x) for x in (fi, lj, uvn, fx))
    rot = np.array([f.cam_from_world[:3, :3] for f in frames])
    centre = np.array([-f.cam_from_world[:3, :3].T @ f.cam_from_world[:3, 3] for f in frames])
    stamps = np.array([f.stamp_ns for f in frames], np.int64)
    lo, a = curve._weights(stamps)
    centre = centre - _blend(curve.knots_m, lo, a)  # the estimator's own centres
    k = len(curve.knots_m)
    nk = 3 * k
    n_obs = len(fi)

    def residuals(x: np.ndarray) -> np.ndarray:
        c = x[:nk].reshape(k, 3)
        pts = x[nk:].reshape(n_pts, 3)
        cam = np.einsum("nij,nj->ni", rot[fi], pts[lj] - centre[fi] - _blend(c, lo, a)[fi])
        z = np.where(np.abs(cam[:, 2]) > 1e-6, cam[:, 2], 1e-6)
        r = (cam[:, :2] / z[:, None] - uvn) * fx[:, None]
        return np.concatenate(
            [r.ravel(), ((c[1:] - c[:-1]) / cfg.step_sigma_m).ravel(), (c / cfg.offset_sigma_m).ravel()]
        )

    # which unknowns each residual reads: an observation its point and the two knots around its frame
    # (adjacent, so six columns in a row), a prior its knots
    o = np.repeat(np.arange(n_obs), 2)
    obs_cols = np.concatenate(
        [3 * lo[fi[o]][:, None] + np.arange(6), (nk + 3 * lj[o])[:, None] + np.arange(3)], axis=1
    )
    steps = np.arange(3 * (k - 1))
    rows = [
        np.repeat(np.arange(2 * n_obs), 9),
        2 * n_obs + steps,
        2 * n_obs + steps,
        2 * n_obs + 3 * (k - 1) + np.arange(nk),
    ]
    cols = [obs_cols.ravel(), steps, steps + 3, np.arange(nk)]
    r, c = np.concatenate(rows), np.concatenate(cols)
    sparsity = coo_matrix((np.ones(len(r)), (r, c)), shape=(2 * n_obs + 3 * (k - 1) + nk, nk + 3 * n_pts))
    x0 = np.concatenate([curve.knots_m.ravel(), xyz.ravel()])
    before = residuals(x0)[: 2 * n_obs]
    sol = least_squares(
        residuals, x0, jac_sparsity=sparsity.tocsr(), loss="huber", f_scale=cfg.huber_px, max_nfev=100
    )
    after = sol.fun[: 2 * n_obs]
    knots = sol.x[:nk].reshape(k, 3)
    stats |= {
        "fitted": True,
        "median_px_before": round(float(np.median(np.hypot(*before.reshape(-1, 2).T))), 4),
        "median_px_after": round(float(np.median(np.hypot(*after.reshape(-1, 2).T))), 4),
        "max_offset_m": round(float(np.abs(knots).max()), 4),
    }
    return OffsetCurve(curve.t0_ns, curve.knot_s, knots), stats
