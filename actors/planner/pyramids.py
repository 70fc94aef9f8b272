"""Rectangular pyramids of free space grown from one depth image, and trajectory checks against them.

After RAPPIDS (Bucki, Lee, Mueller 2020). A pyramid has its apex at the camera and a pixel rectangle
as its cross-section; every pixel inside the rectangle sees a surface no nearer than the base depth, so
the pyramid up to that depth is observed free. Invalid pixels (depth 0) count as obstacles at the
camera, so unknown space is never free. A ball of the vehicle radius r centred at x lies inside the
pyramid exactly when x is at least r from each of its five face planes (the pyramid is convex).

Trajectories (quintics, in the camera frame of the depth image) are split where their depth is
monotonic; on a piece the deepest end decides the base test, and the four lateral planes are tested by
the minimum of the signed distance (a quintic) over the piece, from the real roots of its derivative
(a quartic) in the interval. A piece that leaves its pyramid through a side is cut at the exit time
(a root of the distance minus r) and the rest is tested against the pyramid found for the exit point.

Near the camera (depth below `near_depth_m`) a pyramid cannot hold the ball, which is wider than the
view there, so that stretch is tested at dense samples against the observed surface points instead; the
first `start_free_radius` of a trajectory (around the vehicle, which is there) is not tested.

Which pyramid a point gets is a pure function of the point (its pixel block and depth bin, falling back
to its own pixel), so verdicts do not depend on the order candidates are checked in, and pyramids are
shared by every candidate that passes through the same block: the cache is per depth frame.
Depth images are taken as rectified pinhole images (a RealSense depth stream is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from actors.messages import CameraIntrinsics
from actors.planner.polyroots import interval_nonneg, interval_roots, polyval


@dataclass(frozen=True)
class Pyramid:
    """Pixel rectangle [u0, u1] x [v0, v1] (inclusive), base depth, inward unit normals (4, 3)."""

    u0: int
    u1: int
    v0: int
    v1: int
    depth_m: float
    normals: np.ndarray

    def contains(self, points_c: np.ndarray, radius_m: float) -> np.ndarray:
        """Whether balls of `radius_m` around points (N, 3) in the camera frame lie inside."""
        p = np.atleast_2d(points_c)
        lateral = (p @ self.normals.T).min(axis=1) >= radius_m
        return lateral & (p[:, 2] <= self.depth_m - radius_m)


class PyramidSet:
    """The pyramids of one depth frame, grown on demand and cached."""

    def __init__(
        self,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        radius_m: float,
        block_px: int = 8,
        depth_bin_m: float = 0.25,
        initial_step_px: int = 16,
        invalid_depth_m: float = 0.0,
        near_depth_m: float = 1.0,
        near_samples: int = 40,
        remembered_points_c: np.ndarray | None = None,
    ) -> None:
        depth = np.asarray(depth_m, dtype=np.float64)
        if depth.ndim != 2 or depth.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(
                f"depth_m: expected shape ({intrinsics.height}, {intrinsics.width}) from the intrinsics, "
                f"got {depth.shape}"
            )
        # invalid pixels become obstacles at `invalid_depth_m` (0: at the camera, never free)
        self.depth = np.where(np.isfinite(depth) & (depth > 0), depth, float(invalid_depth_m))
        self.k = intrinsics
        self.radius_m = float(radius_m)
        self.block_px = int(block_px)
        self.depth_bin_m = float(depth_bin_m)
        self.levels = ((4 * self.block_px, 2 * self.depth_bin_m), (self.block_px, self.depth_bin_m))
        self.initial_step_px = int(initial_step_px)
        self.near_depth_m = float(near_depth_m)
        self.near_samples = int(near_samples)
        self.remembered = None if remembered_points_c is None else np.asarray(remembered_points_c, float)
        self._near_tree = None
        self.pyramids: list[Pyramid] = []
        self._by_key: dict[tuple, int] = {}
        self._min_tables = None  # built on the first growth
        self._normals: list[np.ndarray] = []  # of self.pyramids, for the batched ball tests
        self._bases: list[float] = []
        self.grow_attempts = 0
        self.lookups = 0
        self.pyramid_tests = 0  # trajectory pieces tested against a pyramid (RAPPIDS' collision checks)

    # -- growing ------------------------------------------------------------------------
    def grow_many(self, us, vs, required_m) -> list[Pyramid | None]:
        """For each seed pixel (u, v), the largest rectangle around it, grown side by side, whose pixels
        are all at least `required_m` deep; None where the seed itself is nearer."""
        us, vs = np.asarray(us, np.int64), np.asarray(vs, np.int64)
        req = np.asarray(required_m, float)
        self.grow_attempts += len(us)
        if self._min_tables is None:
            self._min_tables = _min_tables(self.depth)
        rect, base, ok = _grow_rects(self.depth, *self._min_tables, us, vs, req, self.initial_step_px)
        out: list[Pyramid | None] = [None] * len(us)
        live = np.nonzero(ok)[0]
        if not len(live):
            return out
        u0, u1, v0, v1 = rect[live].T
        k = self.k
        a_l, a_r = (u0 - 0.5 - k.cx) / k.fx, (u1 + 0.5 - k.cx) / k.fx
        b_t, b_b = (v0 - 0.5 - k.cy) / k.fy, (v1 + 0.5 - k.cy) / k.fy
        one, zero = np.ones(len(u0)), np.zeros(len(u0))
        normals = np.stack(
            [
                np.stack([one, zero, -a_l], 1),
                np.stack([-one, zero, a_r], 1),
                np.stack([zero, one, -b_t], 1),
                np.stack([zero, -one, b_b], 1),
            ],
            axis=1,
        )  # (N, 4, 3)
        normals /= np.linalg.norm(normals, axis=2, keepdims=True)
        for j, i in enumerate(live):
            out[i] = Pyramid(int(u0[j]), int(u1[j]), int(v0[j]), int(v1[j]), float(base[i]), normals[j])
        return out

    def grow(self, u: int, v: int, required_m: float) -> Pyramid | None:
        """`grow_many` for one seed."""
        return self.grow_many([u], [v], [required_m])[0]

    # -- lookup -------------------------------------------------------------------------
    def pixels_of(self, points_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest pixel (u, v) of each point (N, 3) and whether it is in front of the camera and in view."""
        x, y, z = points_c[:, 0], points_c[:, 1], points_c[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = np.floor(self.k.fx * x / zs + self.k.cx + 0.5)
        v = np.floor(self.k.fy * y / zs + self.k.cy + 0.5)
        ok = front & (u >= 0) & (u < self.k.width) & (v >= 0) & (v < self.k.height)
        return np.where(ok, u, 0).astype(np.int64), np.where(ok, v, 0).astype(np.int64), ok

    def _cached_many(self, keys: list, us: np.ndarray, vs: np.ndarray, reqs: list) -> np.ndarray:
        """Index of the pyramid cached under each key (-1: none could be grown), growing the missing."""
        new = {}
        for j, key in enumerate(keys):
            if key not in self._by_key and key not in new:
                new[key] = j
        if new:
            js = list(new.values())
            grown = self.grow_many(us[js], vs[js], [reqs[j] for j in js])
            for key, pyr in zip(new, grown):
                if pyr is None:
                    self._by_key[key] = -1
                else:
                    self._by_key[key] = len(self.pyramids)
                    self.pyramids.append(pyr)
                    self._normals.append(pyr.normals)
                    self._bases.append(pyr.depth_m)
        return np.array([self._by_key[key] for key in keys], dtype=np.int64)

    def _holds(self, idx: np.ndarray, points_c: np.ndarray) -> np.ndarray:
        """Whether pyramid idx[i] (>= 0) holds the vehicle ball at points_c[i]."""
        r = self.radius_m
        normals = np.asarray(self._normals)[idx]  # (N, 4, 3)
        base = np.asarray(self._bases)[idx]
        x, y, z = points_c[:, None, 0], points_c[:, None, 1], points_c[:, None, 2]
        lateral = normals[:, :, 0] * x + normals[:, :, 1] * y + normals[:, :, 2] * z
        return (z[:, 0] <= base - r) & (lateral >= r).all(axis=1)

    def lookup_many(self, points_c: np.ndarray, exclude: np.ndarray | None = None) -> np.ndarray:
        """Index of a pyramid holding the vehicle ball at each point (N, 3) (camera frame), or -1; never
        the one in `exclude`. Each point's answer is the same whatever else is looked up with it."""
        pts = np.atleast_2d(np.asarray(points_c, float))
        n = len(pts)
        exclude = np.full(n, -1) if exclude is None else np.asarray(exclude)
        self.lookups += n
        found = np.full(n, -1, np.int64)
        u, v, ok = self.pixels_of(pts)
        todo = np.nonzero(ok)[0]
        z = pts[:, 2]
        r = self.radius_m
        w, h = self.k.width, self.k.height
        # coarse to fine: a shared pyramid for the block and depth bin, then one for the pixel itself
        for b, bin_m in self.levels:
            if not len(todo):
                return found
            bu, bv, bz = u[todo] // b, v[todo] // b, np.floor_divide(z[todo], bin_m).astype(np.int64)
            cu = np.minimum(bu * b + b // 2, w - 1)
            cv = np.minimum(bv * b + b // 2, h - 1)
            keys = [(b, x0, x1, x2) for x0, x1, x2 in zip(bu.tolist(), bv.tolist(), bz.tolist())]
            reqs = [round((key[3] + 1) * bin_m + r, 6) for key in keys]
            todo = self._settle(todo, self._cached_many(keys, cu, cv, reqs), pts, exclude, found)
        if len(todo):
            reqc = np.ceil((z[todo] + r) * 100.0 - 1e-9) / 100.0
            cents = np.round(reqc * 100).astype(np.int64).tolist()
            keys = [("pixel", a, c, d) for a, c, d in zip(u[todo].tolist(), v[todo].tolist(), cents)]
            self._settle(todo, self._cached_many(keys, u[todo], v[todo], reqc.tolist()), pts, exclude, found)
        return found

    def _settle(self, todo, idx, pts, exclude, found) -> np.ndarray:
        """Record the candidate pyramids that hold their points; return the points still without one."""
        cand = (idx >= 0) & (idx != exclude[todo])
        good = np.zeros(len(todo), bool)
        if cand.any():
            good[cand] = self._holds(idx[cand], pts[todo[cand]])
        found[todo[good]] = idx[good]
        return todo[~good]

    def lookup(self, point_c: np.ndarray, exclude: int = -1) -> int:
        """Index of a pyramid holding the vehicle ball at `point_c` (camera frame), or -1."""
        return int(self.lookup_many(np.asarray(point_c, float)[None], np.array([exclude]))[0])

    # -- the near field -----------------------------------------------------------------
    def _near_points(self):
        """A k-d tree of the observed surface points near the camera (valid pixels only: an invalid
        pixel is an obstacle at the camera, which lies inside the start ball that is taken as free),
        with the points remembered from earlier frames (what has left the view as the vehicle closed in)."""
        if self._near_tree is None:
            d = self.depth
            pts = _backproject(d, self.k, (d > 0) & (d <= self.near_depth_m + self.radius_m + 0.2))
            if self.remembered is not None and len(self.remembered):
                pts = np.vstack([pts, self.remembered])
            self._near_tree = cKDTree(pts) if len(pts) else None
        return self._near_tree

    def near_free(self, coeffs_c: np.ndarray, t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
        """Near the camera a pyramid cannot hold the vehicle (it is wider than the view there), so the
        ball is tested at dense samples against the surface points instead: every sample centre in the
        view and in front of the camera, and no surface point (seen now or remembered from the last
        frames) within the radius plus half the largest gap between samples. bool (K,)."""
        n = len(coeffs_c)
        s = np.linspace(0.0, 1.0, self.near_samples)
        ts = t_from[:, None] + s[None, :] * (t_to - t_from)[:, None]  # (K, S)
        pos = np.stack([polyval(coeffs_c[:, i, :], ts) for i in range(3)], axis=-1)  # (K, S, 3)
        gap = (
            np.linalg.norm(np.diff(pos, axis=1), axis=2).max(axis=1) if self.near_samples > 1 else np.zeros(n)
        )
        z = pos[..., 2]
        k = self.k
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k.fx * pos[..., 0] / z + k.cx
            v = k.fy * pos[..., 1] / z + k.cy
        in_view = (z > 1e-3) & (u >= -0.5) & (u <= k.width - 0.5) & (v >= -0.5) & (v <= k.height - 0.5)
        ok = in_view.all(axis=1)
        tree = self._near_points()
        if tree is not None and ok.any():
            ok[ok] = _clear_of(tree, pos[ok], self.radius_m + 0.5 * gap[ok])
        return ok

    # -- trajectories -------------------------------------------------------------------
    def _near_field_end(self, coeffs_c: np.ndarray, t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
        """The first time each trajectory's depth reaches near_depth_m in [t_from, t_to] (t_to if never;
        t_from if it starts beyond): where the pyramids take over from the near-field check."""
        zc = coeffs_c[:, 2, :]
        zn = zc.copy()
        zn[:, 0] -= self.near_depth_m
        cross = interval_roots(zn, t_from, t_to)
        t_far = np.minimum(np.nanmin(np.where(np.isnan(cross), np.inf, cross), axis=1), t_to)
        return np.where(polyval(zc, t_from[:, None])[:, 0] >= self.near_depth_m, t_from, t_far)

    def trajectories_free(
        self, coeffs_c: np.ndarray, t_from: np.ndarray, t_to: np.ndarray, max_pieces: int = 24
    ) -> np.ndarray:
        """Whether each trajectory (K, 3, D) in the camera frame keeps the vehicle ball inside the
        pyramids for t in [t_from, t_to]: bool (K,)."""
        coeffs_c = np.asarray(coeffs_c, float)
        n = len(coeffs_c)
        t_from = np.broadcast_to(np.asarray(t_from, float), (n,))
        t_to = np.broadcast_to(np.asarray(t_to, float), (n,))
        failed = np.zeros(n, bool)
        if n == 0:
            return ~failed
        t_near = t_from
        t_from = np.maximum(t_near, self._near_field_end(coeffs_c, t_near, t_to))
        self._pyramids_hold(coeffs_c, t_from, t_to, failed, max_pieces)
        # the near field last: its dense samples cost more than the pyramids, which fail more often
        near = ~failed & (t_from > t_near + 1e-9)
        if near.any():
            failed[near] = ~self.near_free(coeffs_c[near], t_near[near], t_from[near])
        return ~failed

    def _pyramids_hold(
        self, coeffs_c: np.ndarray, t_from: np.ndarray, t_to: np.ndarray, failed: np.ndarray, max_pieces: int
    ) -> None:
        """Mark in `failed` the trajectories that leave the pyramids in [t_from, t_to]."""
        r = self.radius_m
        n = len(coeffs_c)
        k, ta, tb = _depth_monotone_pieces(coeffs_c[:, 2, :], t_from, t_to, failed)
        parent = np.full(len(k), -1)
        pieces = np.bincount(k, minlength=n)
        while len(k):
            live = ~failed[k]
            k, ta, tb, parent = k[live], ta[live], tb[live], parent[live]
            if not len(k):
                break
            c = coeffs_c[k]  # (P, 3, D)
            ends = np.stack([ta, tb], axis=1)
            pos = np.stack([polyval(c[:, i, :], ends) for i in range(3)], axis=1)  # (P, 3, 2)
            deep_is_b = pos[:, 2, 1] >= pos[:, 2, 0]
            deep = np.where(deep_is_b[:, None], pos[:, :, 1], pos[:, :, 0])
            pyr = self.lookup_many(deep, parent)
            none = pyr < 0
            failed[k[none]] = True
            keep = ~none
            k, ta, tb, pyr, c, deep_is_b = k[keep], ta[keep], tb[keep], pyr[keep], c[keep], deep_is_b[keep]
            if not len(k):
                break
            self.pyramid_tests += len(k)
            normals = np.asarray(self._normals)[pyr]  # (P, 4, 3)
            dist = np.einsum("pfa,pad->pfd", normals, c)  # (P, 4, D)
            dist[:, :, 0] -= r
            dflat = dist.reshape(-1, dist.shape[-1])
            lo4 = np.repeat(ta, 4)
            hi4 = np.repeat(tb, 4)
            inside = interval_nonneg(dflat, lo4, hi4).reshape(-1, 4).all(axis=1)
            out = ~inside
            if not out.any():
                break
            # cut where the piece, walked back from its deep end, first leaves the pyramid; continue
            # with the rest (a piece whose deep end only touches the pyramid makes no progress: fail)
            ko, tao, tbo, po, do = k[out], ta[out], tb[out], pyr[out], deep_is_b[out]
            flat = dist[out].reshape(-1, dist.shape[-1])
            lo4, hi4 = np.repeat(tao, 4), np.repeat(tbo, 4)
            last_out_end, first_out_start = _outside_runs(flat, lo4, hi4)
            from_b = last_out_end.reshape(-1, 4).max(axis=1)
            from_a = first_out_start.reshape(-1, 4).min(axis=1)
            eps = 1e-7 * np.maximum(tbo - tao, 1e-3)
            new_ta = np.where(do, tao, from_a)
            new_tb = np.where(do, from_b, tbo)
            no_progress = np.where(do, from_b >= tbo - eps, from_a <= tao + eps)
            bad = no_progress | (new_tb - new_ta <= 1e-9)
            np.add.at(pieces, ko, 1)
            bad |= pieces[ko] > max_pieces
            failed[ko[bad]] = True
            good = ~bad
            k, ta, tb, parent = ko[good], new_ta[good], new_tb[good], po[good]


def _clear_of(tree, pos: np.ndarray, need: np.ndarray, stride: int = 8) -> np.ndarray:
    """Whether every sample pos[k, j] (K, S, 3) is at least need[k] from every point in the k-d tree.

    Only whether a point lies within `need` matters, so queries are bounded (inf beyond the bound,
    exact below it), and made first at every `stride`-th sample only: a sample is at least as far as
    its anchor's distance minus the gap between the two, which settles most trajectories either way;
    the rest are queried at every sample."""
    k_n, s_n, _ = pos.shape
    anchors = np.unique(np.append(np.arange(0, s_n, stride), s_n - 1))
    nearest = np.abs(np.arange(s_n)[:, None] - anchors[None, :]).argmin(axis=1)  # (S,) into anchors
    slack = np.linalg.norm(pos - pos[:, anchors[nearest]], axis=2)  # (K, S)
    bound = float(need.max() + slack.max())
    d_anchor, _ = tree.query(pos[:, anchors].reshape(-1, 3), distance_upper_bound=bound)
    d_anchor = d_anchor.reshape(k_n, len(anchors))
    hit = (d_anchor < need[:, None]).any(axis=1)
    clear = ~hit & (d_anchor[:, nearest] - slack >= need[:, None]).all(axis=1)
    rest = np.nonzero(~hit & ~clear)[0]
    if len(rest):
        d, _ = tree.query(pos[rest].reshape(-1, 3), distance_upper_bound=float(need[rest].max()))
        clear[rest] = d.reshape(len(rest), s_n).min(axis=1) >= need[rest]
    return clear


def _depth_monotone_pieces(
    zc: np.ndarray, t_from: np.ndarray, t_to: np.ndarray, failed: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[t_from, t_to] of each trajectory not yet failed, cut where its depth (coefficients zc, (K, D))
    turns, so that one end of each piece is its deepest point: (trajectory index, start, end) per piece."""
    dz = zc[:, 1:] * np.arange(1, zc.shape[1])
    splits = interval_roots(dz, t_from, t_to)  # (K, D-2)
    bounds = np.concatenate([t_from[:, None], np.sort(np.nan_to_num(splits, nan=np.inf), axis=1)], axis=1)
    bounds = np.minimum(bounds, t_to[:, None])
    bounds = np.concatenate([bounds, t_to[:, None]], axis=1)
    ks, tas, tbs = [], [], []
    for j in range(bounds.shape[1] - 1):
        a, bnd = bounds[:, j], bounds[:, j + 1]
        ok = (bnd - a > 1e-9) & ~failed
        ks.append(np.nonzero(ok)[0])
        tas.append(a[ok])
        tbs.append(bnd[ok])
    return np.concatenate(ks), np.concatenate(tas), np.concatenate(tbs)


def _backproject(depth_m: np.ndarray, k: CameraIntrinsics, keep: np.ndarray) -> np.ndarray:
    """The pixels where `keep` holds, in row-major order, as camera-frame points (N, 3)."""
    v, u = np.nonzero(keep)
    z = depth_m[v, u]
    return np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=1)


def surface_points(depth_m: np.ndarray, k: CameraIntrinsics, max_depth_m: float, voxel_m: float = 0.05):
    """Valid pixels no deeper than `max_depth_m`, back-projected (camera frame), one per voxel: (N, 3)."""
    d = np.asarray(depth_m, float)
    pts = _backproject(d, k, (d > 0) & np.isfinite(d) & (d <= max_depth_m))
    if len(pts):
        _, first = np.unique(np.floor(pts / voxel_m).astype(np.int64), axis=0, return_index=True)
        pts = pts[np.sort(first)]
    return pts


def _outside_runs(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each polynomial on [lo, hi]: where its last negative stretch ends (lo if never negative) and
    where its first negative stretch starts (hi if never). Stretches lie between consecutive real roots
    and are classified by the sign at their midpoints, so tangencies and shared faces are handled."""
    roots = interval_roots(coeffs, lo, hi)
    n = len(coeffs)
    b = np.concatenate(
        [lo[:, None], np.sort(np.where(np.isnan(roots), hi[:, None], roots), axis=1), hi[:, None]], 1
    )
    mid = 0.5 * (b[:, :-1] + b[:, 1:])
    val = polyval(coeffs, mid)
    neg = (val < 0) & (b[:, 1:] - b[:, :-1] > 1e-12)
    any_neg = neg.any(axis=1)
    rows = np.arange(n)
    last = neg.shape[1] - 1 - np.argmax(neg[:, ::-1], axis=1)
    first = np.argmax(neg, axis=1)
    last_end = np.where(any_neg, b[rows, last + 1], lo)
    first_start = np.where(any_neg, b[rows, first], hi)
    return last_end, first_start


def start_exit_time(coeffs: np.ndarray, duration_s: np.ndarray, radius_m: float) -> np.ndarray:
    """First time each trajectory (K, 3, D) is `radius_m` from its start, or its duration if never."""
    coeffs = np.asarray(coeffs, float)
    n, _, d = coeffs.shape
    rel = coeffs.copy()
    rel[:, :, 0] = 0.0
    sq = np.zeros((n, 2 * d - 1))
    for i in range(d):
        for j in range(d):
            sq[:, i + j] += (rel[:, :, i] * rel[:, :, j]).sum(axis=1)
    sq[:, 0] -= radius_m**2
    roots = interval_roots(sq, np.zeros(n), np.asarray(duration_s, float))
    first = np.nanmin(np.where(np.isnan(roots), np.inf, roots), axis=1)
    return np.minimum(first, duration_s)


def world_to_camera(coeffs_w: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """Transform position polynomials (K, 3, D) from the world into a camera frame."""
    r = world_from_camera[:3, :3]
    t = world_from_camera[:3, 3]
    c = np.einsum("ji,kjd->kid", r, coeffs_w)  # R^T applied to each coefficient vector
    c[:, :, 0] -= r.T @ t
    return c


# Growing is a sequence of small dependent rectangle tests per seed (each side's step halves on a
# blocked strip, and the sides take turns, so one side's growth changes the next side's strip): there is
# no batch of independent work for numpy to take, and in Python it was most of a frame's planning time.
# numba (LLVM; wheels for x86-64 and aarch64, so it installs on the vehicle) compiles the plain loop.
@numba.njit(cache=True, nogil=True)
def _log2(n):
    a = 0
    while (2 << a) <= n:
        a += 1
    return a


@numba.njit(cache=True, nogil=True)
def _min_tables(depth):
    """1-D sparse tables of the depth image: down the columns (by_v[a, v, u] is the least depth of rows
    v .. v + 2^a - 1 in column u) and along the rows (by_u[b, v, u], columns u .. u + 2^b - 1), so the
    least depth of a strip is two lookups per column (or row) of it."""
    h, w = depth.shape
    by_v = np.empty((_log2(h) + 1, h, w))
    by_u = np.empty((_log2(w) + 1, h, w))
    by_v[0] = depth
    by_u[0] = depth
    for a in range(1, by_v.shape[0]):
        half = 1 << (a - 1)
        for v in range(h - (1 << a) + 1):
            for u in range(w):
                by_v[a, v, u] = min(by_v[a - 1, v, u], by_v[a - 1, v + half, u])
    for b in range(1, by_u.shape[0]):
        half = 1 << (b - 1)
        for v in range(h):
            for u in range(w - (1 << b) + 1):
                by_u[b, v, u] = min(by_u[b - 1, v, u], by_u[b - 1, v, u + half])
    return by_v, by_u


@numba.njit(cache=True, nogil=True)
def _columns_min(by_v, u0, u1, v0, v1):
    a = _log2(v1 - v0 + 1)
    va = v1 - (1 << a) + 1
    m = np.inf
    for u in range(u0, u1 + 1):
        m = min(m, by_v[a, v0, u], by_v[a, va, u])
    return m


@numba.njit(cache=True, nogil=True)
def _rows_min(by_u, u0, u1, v0, v1):
    b = _log2(u1 - u0 + 1)
    ub = u1 - (1 << b) + 1
    m = np.inf
    for v in range(v0, v1 + 1):
        m = min(m, by_u[b, v, u0], by_u[b, v, ub])
    return m


@numba.njit(cache=True, nogil=True)
def _grow_rects(depth, by_v, by_u, us, vs, required, initial_step):
    """Per seed: the grown rectangle (u0, u1, v0, v1), the least depth in it, whether the seed was deep
    enough to grow at all."""
    h, w = depth.shape
    n = len(us)
    rect = np.zeros((n, 4), np.int64)
    base = np.zeros(n)
    ok = np.zeros(n, np.bool_)
    steps = np.zeros(4, np.int64)
    for i in range(n):
        u, v, req = us[i], vs[i], required[i]
        if depth[v, u] < req:
            continue
        ok[i] = True
        u0, u1, v0, v1 = u, u, v, v
        steps[:] = initial_step
        while steps.any():
            for side in range(4):
                s = steps[side]
                if s == 0:
                    continue
                if side == 0:
                    m = min(s, u0)
                    free = m > 0 and _columns_min(by_v, u0 - m, u0 - 1, v0, v1) >= req
                elif side == 1:
                    m = min(s, w - 1 - u1)
                    free = m > 0 and _columns_min(by_v, u1 + 1, u1 + m, v0, v1) >= req
                elif side == 2:
                    m = min(s, v0)
                    free = m > 0 and _rows_min(by_u, u0, u1, v0 - m, v0 - 1) >= req
                else:
                    m = min(s, h - 1 - v1)
                    free = m > 0 and _rows_min(by_u, u0, u1, v1 + 1, v1 + m) >= req
                if m == 0:
                    steps[side] = 0
                elif free:
                    if side == 0:
                        u0 -= m
                    elif side == 1:
                        u1 += m
                    elif side == 2:
                        v0 -= m
                    else:
                        v1 += m
                else:
                    steps[side] = s // 2
        rect[i, 0], rect[i, 1], rect[i, 2], rect[i, 3] = u0, u1, v0, v1
        base[i] = _rows_min(by_u, u0, u1, v0, v1)
    return rect, base, ok
