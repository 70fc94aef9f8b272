"""Rectangular pyramids of free space grown from one depth image, and trajectory checks against them.

After RAPPIDS (Bucki, Lee, Mueller 2020). A pyramid has its apex at the camera and a pixel rectangle
as its cross-section; every pixel inside the rectangle sees a surface no nearer than the base depth, so
the pyramid up to that depth is observed free. Invalid pixels (depth 0) count as obstacles at the
camera, so unknown space is never free. A ball of the vehicle radius r centred at x lies inside the
pyramid exactly when x is at least r from each of its five face planes (the pyramid is convex).

Trajectories (quintics, in the camera frame of the depth image) are split where their depth is
monotonic; on a piece the deepest end decides the base test, and the four lateral planes are tested by
the sign of the signed distance minus r (a quintic) over the piece. A piece that leaves its pyramid
through a side is cut at the exit time (a root of that quintic) and the rest is tested against the
pyramid found for the exit point.

Near the camera (depth below `near_depth_m`) a pyramid cannot hold the ball, which is wider than the
view there, so that stretch is tested at dense samples against the observed surface points instead
(`actors/planner/nearfield.py`); the first `start_free_radius` of a trajectory (around the vehicle,
which is there) is not tested.

Which pyramid a point gets is a pure function of the point (its pixel block and depth bin, falling back
to its own pixel), so verdicts do not depend on the order candidates are checked in, and pyramids are
shared by every candidate that passes through the same block: the cache is per depth frame.
Depth images are taken as rectified pinhole images (a RealSense depth stream is), and depths are
compared at float32 precision, rounded towards the camera (exact for a sensor's float32 depth).

The checks are compiled (numba, nopython): one trajectory at a time with early exits, pyramids grown
on demand inside the check. Before any pyramid is grown, a trajectory is refused if at one of a few
times in the checked stretch its ball's image footprint sees something nearer than the ball's far side
(`blocked_at`): no pyramid could hold it there, so the verdict is the same, only found without growing.
The frame's pyramids, their cache and the near-field grid are plain arrays (`Frame`) that the kernels
fill in place; `PyramidSet` owns them, makes room between kernel calls, and is what the rest of the
planner uses.
"""

from __future__ import annotations

import weakref
from collections import namedtuple
from dataclasses import dataclass

import numpy as np

from actors.messages import CameraIntrinsics
from actors.planner.jit import kernel
from actors.planner.nearfield import MAX_CELLS, build_grid, stretch_free
from actors.planner.polyroots import WORKSPACE, horner, roots_on, to_unit, unit_nonneg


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


# What the kernels know of one frame's pyramid set. Arrays are filled in place by the kernels; the
# capacities (rows of `pyr`, slots of `keys`) are made by PyramidSet between calls.
Frame = namedtuple(
    "Frame",
    [
        "by_v",  # sparse tables of column minima of the depth image (see _min_tables)
        "pyr",  # (capacity, 17): u0, u1, v0, v1, base depth, the four inward normals (4 x 3)
        "keys",  # open-addressing hash of cache keys (-1 empty) ...
        "vals",  # ... to pyramid indices (-1: none could be grown there)
        "meta",  # int64: see the _M* indices
        "camera",  # fx, fy, cx, cy, width, height
        "fparams",  # radius, near depth, deepest pixel, the two levels' depth bins
        "iparams",  # the two levels' block sizes, initial growth step, near samples, bins, key span,
        # and the most pieces a trajectory may be cut into
        "g_origin",  # the near-field grid (nearfield.build_grid)
        "g_cell",
        "g_dims",
        "g_start",
        "g_pts",
        "steps",  # scratch for the growth: each side's step
    ],
)
# meta: pyramids, growth attempts, lookups, piece-pyramid tests, cache entries
_MCOUNT, _MGROW, _MLOOKUPS, _MTESTS, _MENTRIES = 0, 1, 2, 3, 4
PRECHECK_SAMPLES = 8  # times at which `blocked_at` looks for a ball no pyramid could hold
NEED_ROOM = -2  # a kernel stopped before a trajectory that might not fit; make room and call again
_MARGIN_M = 1e-9  # how far inside a pyramid a ball must be to be held (see _holds)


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
        max_pieces: int = 24,
    ) -> None:
        depth = np.asarray(depth_m)
        if depth.dtype not in (np.float32, np.float64):
            depth = depth.astype(np.float64)
        if depth.ndim != 2 or depth.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(
                f"depth_m: expected shape ({intrinsics.height}, {intrinsics.width}) from the intrinsics, "
                f"got {depth.shape}"
            )
        # the prepared depth image, its min tables and the near-field grid live in buffers reused across
        # frames (see _Buffers)
        buffers = _BUFFERS.take(depth.shape)
        weakref.finalize(self, _BUFFERS.give, depth.shape, buffers)
        by_v, row, points, which, start, sorted_pts, origin, dims = buffers
        extra = np.zeros((0, 3)) if remembered_points_c is None else np.asarray(remembered_points_c, float)
        extra = np.ascontiguousarray(extra.reshape(-1, 3))
        if len(extra):  # the remembered points too: room of this set's own
            n = len(points) + len(extra)
            points, which, sorted_pts = np.empty((n, 3)), np.empty(n, np.int64), np.empty((n, 3))
        # invalid pixels become obstacles at `invalid_depth_m` (0: at the camera, never free; a negative
        # depth is no different)
        invalid = max(float(invalid_depth_m), 0.0) + 0.0
        depth = np.ascontiguousarray(depth)
        exact = depth.dtype == np.float32 and float(np.float32(invalid)) == invalid  # nothing to round
        # the near surface points (seen, then remembered) are gridded for the near-field checks
        reach = float(near_depth_m) + float(radius_m) + 0.2
        k = intrinsics
        deepest, n_pts, cell, cells = _prepare(
            depth, invalid, exact, by_v, row, k.fx, k.fy, k.cx, k.cy, reach, extra, float(radius_m),
            points, which, start, sorted_pts, origin, dims,
        )  # fmt: skip
        self.k = intrinsics
        self.radius_m = float(radius_m)
        self.block_px = int(block_px)
        self.depth_bin_m = float(depth_bin_m)
        self.near_depth_m = float(near_depth_m)
        self.near_samples = int(near_samples)
        self.max_pieces = int(max_pieces)
        # coarse to fine: a shared pyramid for a block of pixels and a depth bin, in two sizes
        levels = ((4 * self.block_px, 2 * self.depth_bin_m), (self.block_px, self.depth_bin_m))
        bins = int(deepest // self.depth_bin_m) + 1  # beyond: deeper than any pixel, nothing grows
        span = max(bins, int(deepest * 100) + 2)
        self._frame = Frame(
            by_v=by_v,
            pyr=np.empty((256, 17)),
            keys=np.full(1024, -1, np.int64),
            vals=np.empty(1024, np.int64),
            meta=np.zeros(5, np.int64),
            camera=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height], float),
            fparams=np.array([self.radius_m, self.near_depth_m, deepest, levels[0][1], levels[1][1]]),
            iparams=np.array(
                [levels[0][0], levels[1][0], int(initial_step_px), self.near_samples, bins, span, max_pieces]
            ),
            g_origin=origin,
            g_cell=cell,
            g_dims=dims,
            g_start=start[: cells + 1],
            g_pts=sorted_pts[:n_pts],
            steps=np.zeros(4, np.int64),
        )

    # -- state ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._frame.meta[_MCOUNT])

    @property
    def grow_attempts(self) -> int:
        return int(self._frame.meta[_MGROW])

    @property
    def lookups(self) -> int:
        return int(self._frame.meta[_MLOOKUPS])

    @property
    def pyramid_tests(self) -> int:
        """Trajectory pieces tested against a pyramid (RAPPIDS' collision checks)."""
        return int(self._frame.meta[_MTESTS])

    @property
    def pyramids(self) -> list[Pyramid]:
        return [_pyramid(row) for row in self._frame.pyr[: len(self)]]

    def frame(self) -> Frame:
        """The arrays the kernels take."""
        return self._frame

    def make_room(self) -> Frame:
        """Double the pyramid rows or the cache slots, whichever a kernel found short (`NEED_ROOM`)."""
        f = self.frame()
        n = len(self)
        if not has_room(f):
            per = _room_per_trajectory(f)
            if n + per > len(f.pyr):
                pyr = np.empty((2 * len(f.pyr) + per, 17))
                pyr[:n] = f.pyr[:n]
                f = f._replace(pyr=pyr)
            if 2 * (f.meta[_MENTRIES] + per) > len(f.keys):
                keys, vals = np.full(4 * len(f.keys), -1, np.int64), np.empty(4 * len(f.keys), np.int64)
                _rehash(f.keys, f.vals, keys, vals)
                f = f._replace(keys=keys, vals=vals)
        self._frame = f
        return f

    def _rows_with_room(self, run, n: int) -> None:
        """`run(frame, first_row)` over rows 0..n: a kernel returns the row where it ran out of room
        (n when done); room is made and it goes on from there."""
        i = run(self.frame(), 0)
        while i < n:
            i = run(self.make_room(), i)

    # -- growing ------------------------------------------------------------------------
    def grow_many(self, us, vs, required_m) -> list[Pyramid | None]:
        """For each seed pixel (u, v), the largest rectangle around it, grown side by side, whose pixels
        are all at least `required_m` deep; None where the seed itself is nearer. Not cached."""
        f = self.frame()
        us, vs = np.asarray(us, np.int64), np.asarray(vs, np.int64)
        req = np.broadcast_to(np.asarray(required_m, float), us.shape).copy()
        rows, ok = np.zeros((len(us), 17)), np.zeros(len(us), bool)
        _grow_rows(f, us, vs, req, rows, ok)
        return [_pyramid(rows[i]) if ok[i] else None for i in range(len(us))]

    def grow(self, u: int, v: int, required_m: float) -> Pyramid | None:
        """`grow_many` for one seed."""
        return self.grow_many([u], [v], [required_m])[0]

    # -- lookup -------------------------------------------------------------------------
    def lookup_many(self, points_c: np.ndarray, exclude: np.ndarray | None = None) -> np.ndarray:
        """Index of a pyramid holding the vehicle ball at each point (N, 3) (camera frame), or -1; never
        the one in `exclude`. Each point's answer is the same whatever else is looked up with it."""
        pts = np.ascontiguousarray(np.atleast_2d(np.asarray(points_c, float)))
        exclude = np.full(len(pts), -1, np.int64) if exclude is None else np.asarray(exclude, np.int64)
        found = np.full(len(pts), -1, np.int64)
        self._rows_with_room(lambda f, i: _lookup_rows(f, pts, exclude, found, i), len(pts))
        return found

    def lookup(self, point_c: np.ndarray, exclude: int = -1) -> int:
        """Index of a pyramid holding the vehicle ball at `point_c` (camera frame), or -1."""
        return int(self.lookup_many(np.asarray(point_c, float)[None], np.array([exclude]))[0])

    # -- trajectories -------------------------------------------------------------------
    def near_free(self, coeffs_c: np.ndarray, t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
        """Whether each trajectory (K, 3, D) in the camera frame keeps the ball clear of the surface
        points near the camera on [t_from, t_to], at `near_samples` samples: bool (K,)."""
        c, t_from, t_to = _trajectory_rows(coeffs_c, t_from, t_to)
        out = np.empty(len(c), bool)
        _near_rows(self.frame(), c, t_from, t_to, out)
        return out

    def trajectories_free(self, coeffs_c: np.ndarray, t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
        """Whether each trajectory (K, 3, D) in the camera frame keeps the vehicle ball inside the
        pyramids (and clear of the near surface points where they cannot hold it) for t in
        [t_from, t_to]: bool (K,)."""
        c, t_from, t_to = _trajectory_rows(coeffs_c, t_from, t_to)
        out = np.zeros(len(c), bool)
        ws = np.empty(WORKSPACE)
        self._rows_with_room(lambda f, i: _free_rows(f, c, t_from, t_to, out, i, ws), len(c))
        return out


class _Buffers:
    """The large arrays of a frame's pyramid set (the prepared depth image with its min tables, and room
    for its near points and their grid, 1.6 MB at 160 x 120 besides the grid's cell starts, of which a
    frame touches a few), kept per image shape and handed to the next frame's set: allocated afresh each
    frame they cost more in page faults than the tables take to fill. A set gives its buffers back when
    it is collected; a few sets alive at once get buffers of their own."""

    def __init__(self, keep: int = 4) -> None:
        self.keep = keep
        self.free: dict[tuple[int, int], list[tuple[np.ndarray, ...]]] = {}

    def take(self, shape: tuple[int, int]) -> tuple[np.ndarray, ...]:
        """(by_v, a row's scratch (W,), then for the near-field grid: points (H W, 3), which (H W,),
        start (nearfield.MAX_CELLS + 2,), sorted points (H W, 3), origin (3,), dims (3,))."""
        free = self.free.get(shape)
        if free:
            return free.pop()
        h, w = shape
        by_v = np.empty((_table_levels(h), h, w), np.float32)
        n = h * w
        grid = np.empty((n, 3)), np.empty(n, np.int64), np.empty(MAX_CELLS + 2, np.int64), np.empty((n, 3))
        return (by_v, np.empty(w), *grid, np.empty(3), np.empty(3, np.int64))

    def give(self, shape: tuple[int, int], buffers) -> None:
        free = self.free.setdefault(shape, [])
        if len(free) < self.keep:
            free.append(buffers)


_BUFFERS = _Buffers()


def _trajectory_rows(coeffs_c, t_from, t_to):
    c = np.ascontiguousarray(coeffs_c, dtype=float)
    n = len(c)
    return (
        c,
        np.broadcast_to(np.asarray(t_from, float), (n,)).copy(),
        np.broadcast_to(np.asarray(t_to, float), (n,)).copy(),
    )


def _pyramid(row: np.ndarray) -> Pyramid:
    normals = row[5:].reshape(4, 3).copy()
    return Pyramid(int(row[0]), int(row[1]), int(row[2]), int(row[3]), float(row[4]), normals)


def surface_points(depth_m: np.ndarray, k: CameraIntrinsics, max_depth_m: float, voxel_m: float = 0.05):
    """Valid pixels no deeper than `max_depth_m`, back-projected (camera frame), one per voxel: (N, 3)."""
    depth = np.ascontiguousarray(depth_m, dtype=float)
    pts = np.empty((depth.size, 3))
    pts = pts[: _backproject_into(depth, 0.0, k.fx, k.fy, k.cx, k.cy, max_depth_m, pts)]
    if len(pts):
        _, first = np.unique(np.floor(pts / voxel_m).astype(np.int64), axis=0, return_index=True)
        pts = pts[np.sort(first)]
    return pts


def world_to_camera(coeffs_w: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """Transform position polynomials (K, 3, D) from the world into a camera frame."""
    r = np.ascontiguousarray(world_from_camera[:3, :3], dtype=float)
    t = np.ascontiguousarray(world_from_camera[:3, 3], dtype=float)
    c = np.ascontiguousarray(coeffs_w, dtype=float)
    out = np.empty_like(c)
    _to_camera_rows(c, r, t, out)
    return out


def start_exit_time(coeffs: np.ndarray, duration_s: np.ndarray, radius_m: float) -> np.ndarray:
    """First time each trajectory (K, 3, D) is `radius_m` from its start, or its duration if never."""
    c = np.ascontiguousarray(coeffs, dtype=float)
    durations = np.broadcast_to(np.asarray(duration_s, float), (len(c),)).copy()
    out = np.empty(len(c))
    _exit_time_rows(c, durations, float(radius_m), out, np.empty(WORKSPACE))
    return out


# --------------------------------------------------------------------------- kernels: trajectories


@kernel
def _prepare(
    depth, invalid_depth_m, exact, by_v, row, fx, fy, cx, cy, reach_m, extra, cell_m, points, which,
    start, out, origin, dims,
):  # fmt: skip
    """A frame's arrays, in one call: the depth image and its min tables (`_image`, which returns the
    deepest pixel), and the near-field grid (nearfield.build_grid) of the pixels within reach_m
    (`_backproject_into`) and the extra points. Returns (deepest, points, cell size, cells)."""
    deepest = _image(depth, invalid_depth_m, exact, by_v, row)
    n = _backproject_into(depth, invalid_depth_m, fx, fy, cx, cy, reach_m, points)
    for i in range(len(extra)):
        points[n + i, 0], points[n + i, 1], points[n + i, 2] = extra[i, 0], extra[i, 1], extra[i, 2]
    n += len(extra)
    cell, cells = build_grid(points, n, cell_m, origin, dims, start, which, out)
    return deepest, n, cell, cells


@kernel
def _valid_depth(d, invalid_depth_m):
    """A pixel's depth, or invalid_depth_m where it is non-finite or not positive (branch-free: the
    loops calling it vectorise)."""
    return d if (d > 0) & (d < np.inf) else invalid_depth_m


@kernel
def _image(depth, invalid_depth_m, exact, by_v, row):
    """The min tables (`_min_tables`) of the depth image, non-finite and non-positive pixels replaced
    (invalid_depth_m >= 0), as float32 rounded towards the camera (nothing to round if `exact`: a
    sensor's float32 depth; never deeper than the image otherwise). Returns the deepest. row (W,) is
    scratch. (Elementwise loops: they vectorise.)"""
    h, w = depth.shape
    for u in range(w):
        row[u] = 0.0
    for v in range(h):
        for u in range(w):
            d = _valid_depth(depth[v, u], invalid_depth_m)
            by_v[0, v, u] = np.float32(d)
            row[u] = d if d > row[u] else row[u]  # each column's deepest
    # rounded down: a float32 above its depth (positive) steps to the next float32 below it
    bits = by_v[0].view(np.int32)
    for v in range(0 if exact else h):
        for u in range(w):
            d = _valid_depth(depth[v, u], invalid_depth_m)
            bits[v, u] -= np.int32(by_v[0, v, u] > d)
    _min_tables(by_v)
    deepest = 0.0
    for u in range(w):
        deepest = max(deepest, row[u])
    return deepest


@kernel
def _backproject_into(depth, invalid_depth_m, fx, fy, cx, cy, max_depth_m, out):
    """Into out (at least H W rows): pixels with a depth in (0, max_depth_m] (non-finite and
    non-positive ones at invalid_depth_m), row-major, as camera-frame points; returns how many."""
    h, w = depth.shape
    i = 0
    for v in range(h):
        near = 0  # counted first (a loop that vectorises): most rows have no pixel this near
        for u in range(w):
            d = _valid_depth(depth[v, u], invalid_depth_m)
            near += (d > 0) & (d <= max_depth_m)
        if near == 0:
            continue
        for u in range(w):
            d = _valid_depth(depth[v, u], invalid_depth_m)
            if d > 0 and d <= max_depth_m:
                out[i, 0] = (u - cx) / fx * d
                out[i, 1] = (v - cy) / fy * d
                out[i, 2] = d
                i += 1
    return i


@kernel
def to_camera(c_w, r, t, out):
    """out (3, D) = R^T (c_w - t): a position polynomial (3, D) from the world into the camera frame."""
    d = c_w.shape[1]
    for i in range(3):
        for j in range(d):
            out[i, j] = r[0, i] * c_w[0, j] + r[1, i] * c_w[1, j] + r[2, i] * c_w[2, j]
        out[i, 0] -= r[0, i] * t[0] + r[1, i] * t[1] + r[2, i] * t[2]


@kernel
def _to_camera_rows(coeffs_w, r, t, out):
    for i in range(len(coeffs_w)):
        to_camera(coeffs_w[i], r, t, out[i])


@kernel
def axis_at(c, a, t):
    """Axis a of the trajectory c (3, D) at t."""
    d = c.shape[1]
    v = c[a, d - 1]
    for k in range(d - 2, -1, -1):
        v = v * t + c[a, k]
    return v


@kernel
def exit_time(c, duration_s, radius_m, ws, w):
    """First time the trajectory c (3, D) is `radius_m` from its start, or its duration if never: the
    first root of |p(t) - p(0)|^2 - r^2 in [0, T]. Uses ws[w:] (polyroots' workspace)."""
    d = c.shape[1]
    n = 2 * d - 1
    for k in range(n):
        ws[w + k] = 0.0
    for i in range(1, d):
        for j in range(1, d):
            ws[w + i + j] += c[0, i] * c[0, j] + c[1, i] * c[1, j] + c[2, i] * c[2, j]
    ws[w] -= radius_m * radius_m
    if roots_on(ws, w, n, 0.0, duration_s, w + n, w + 2 * n, 1) > 0:
        return min(ws[w + n], duration_s)
    return duration_s


@kernel
def _exit_time_rows(c, durations, radius_m, out, ws):
    for i in range(len(c)):
        out[i] = exit_time(c[i], durations[i], radius_m, ws, 0)


@kernel
def _near_field_end(c, t_from, t_to, near_m, ws, w):
    """The first time the trajectory's depth reaches near_m in [t_from, t_to] (t_to if never; t_from if
    it starts beyond): where the pyramids take over from the near-field check."""
    if axis_at(c, 2, t_from) >= near_m:
        return t_from
    d = c.shape[1]
    for k in range(d):
        ws[w + k] = c[2, k]
    ws[w] -= near_m
    if roots_on(ws, w, d, t_from, t_to, w + d, w + 2 * d, 1) > 0:
        return min(ws[w + d], t_to)
    return t_to


@kernel
def _outside_runs(ws, dist, n, lo, hi, roots, w):
    """For the polynomial at ws[dist:] on [lo, hi]: where its last negative stretch ends (lo if never
    negative) and where its first negative stretch starts (hi if never). Stretches lie between
    consecutive real roots and are classified by the sign at their midpoints, so tangencies and shared
    faces are handled."""
    count = roots_on(ws, dist, n, lo, hi, roots, w, n)
    last_end, first_start = lo, hi
    found = False
    a = lo
    for i in range(count + 1):
        b = ws[roots + i] if i < count else hi
        if b - a > 1e-12 and horner(ws, dist, n, 0.5 * (a + b)) < 0:
            if not found:
                first_start = a
                found = True
            last_end = b
        a = b
    return last_end, first_start


@kernel
def _piece_free(f, c, ta, tb, pieces, ws, w):
    """Whether the depth-monotone piece [ta, tb] of c (3, D) stays in the pyramids: its deep end's
    pyramid, then (if the piece leaves it through a side) the rest from the exit point, and so on.
    Returns (free, pieces used so far)."""
    r = f.fparams[0]
    max_pieces = f.iparams[6]
    d = c.shape[1]
    dist = w  # face i's signed distance minus r at dist + d i ...
    q = w + 4 * d  # ... and mapped onto [0, 1] at q + d i
    ok = w + 8 * d  # ws[ok + i] 1: face i holds on the piece
    roots = w + 8 * d + 4
    rest = roots + d
    parent = -1
    while True:
        za, zb = axis_at(c, 2, ta), axis_at(c, 2, tb)
        deep_is_b = zb >= za
        t_deep = tb if deep_is_b else ta
        pyr = _lookup(f, axis_at(c, 0, t_deep), axis_at(c, 1, t_deep), zb if deep_is_b else za, parent)
        if pyr < 0:
            return False, pieces
        f.meta[_MTESTS] += 1
        inside = True
        for face in range(4):
            n0, n1, n2 = f.pyr[pyr, 5 + 3 * face], f.pyr[pyr, 6 + 3 * face], f.pyr[pyr, 7 + 3 * face]
            df = dist + d * face
            for j in range(d):
                ws[df + j] = n0 * c[0, j] + n1 * c[1, j] + n2 * c[2, j]
            ws[df] -= r
            to_unit(ws, df, d, ta, tb, q + d * face)
            ws[ok + face] = 1.0 if unit_nonneg(ws, q + d * face, d, rest) else 0.0
            inside &= ws[ok + face] == 1.0
        if inside:
            return True, pieces
        # cut where the piece, walked back from its deep end, first leaves the pyramid; continue with
        # the rest (a piece whose deep end only touches the pyramid makes no progress: fail)
        from_b, from_a = ta, tb
        for face in range(4):
            if ws[ok + face] == 0.0:
                last_end, first_start = _outside_runs(ws, dist + d * face, d, ta, tb, roots, rest)
                from_b = max(from_b, last_end)
                from_a = min(from_a, first_start)
        eps = 1e-7 * max(tb - ta, 1e-3)
        if deep_is_b:
            new_ta, new_tb, stuck = ta, from_b, from_b >= tb - eps
        else:
            new_ta, new_tb, stuck = from_a, tb, from_a <= ta + eps
        pieces += 1
        if stuck or new_tb - new_ta <= 1e-9 or pieces > max_pieces:
            return False, pieces
        ta, tb, parent = new_ta, new_tb, pyr


@kernel
def trajectory_free(f, c, t_from, t_to, ws, w):
    """Whether the trajectory c (3, D) (camera frame) keeps the vehicle ball in the pyramids, and near
    the camera clear of the surface points, for t in [t_from, t_to]. Uses ws[w:] (polyroots' workspace)."""
    d = c.shape[1]
    dz, bounds, rest = w, w + d, w + 2 * d + 2
    t_near = t_from
    t_from = max(t_near, _near_field_end(c, t_near, t_to, f.fparams[1], ws, rest))
    # split where the depth turns, so that one end of each piece is its deepest point
    for j in range(1, d):
        ws[dz + j - 1] = c[2, j] * j
    ws[bounds] = t_from
    n_split = roots_on(ws, dz, d - 1, t_from, t_to, bounds + 1, rest, d)
    for i in range(1, n_split + 1):
        ws[bounds + i] = min(ws[bounds + i], t_to)
    ws[bounds + n_split + 1] = t_to
    n_bounds = n_split + 2
    pieces = 0
    for i in range(n_bounds - 1):
        if ws[bounds + i + 1] - ws[bounds + i] > 1e-9:
            pieces += 1
    for i in range(n_bounds - 1):
        ta, tb = ws[bounds + i], ws[bounds + i + 1]
        if tb - ta > 1e-9:
            free, pieces = _piece_free(f, c, ta, tb, pieces, ws, rest)
            if not free:
                return False
    # the near field last: its dense samples cost more than the pyramids, which fail more often
    if t_from > t_near + 1e-9:
        return stretch_free(
            c, t_near, t_from, f.iparams[3], f.camera, f.fparams[0], f.g_origin, f.g_cell, f.g_dims,
            f.g_start, f.g_pts,
        )  # fmt: skip
    return True


@kernel
def _room_per_trajectory(f):
    """Pyramids (and cache entries) one trajectory can add at most: three per lookup, a lookup per piece
    (at most the most pieces, plus one per depth turn of a quintic and one)."""
    return 3 * (f.iparams[6] + 6)


@kernel
def has_room(f):
    """Whether one more trajectory surely fits (kernels stop with NEED_ROOM before one that might not)."""
    per = _room_per_trajectory(f)
    return f.meta[_MCOUNT] + per <= len(f.pyr) and 2 * (f.meta[_MENTRIES] + per) <= len(f.keys)


@kernel
def _free_rows(f, c, t_from, t_to, out, start, ws):
    for i in range(start, len(c)):
        if not has_room(f):
            return i
        out[i] = not blocked_at(f, c[i], t_from[i], t_to[i], PRECHECK_SAMPLES, -1.0) and trajectory_free(
            f, c[i], t_from[i], t_to[i], ws, 0
        )
    return len(c)


@kernel
def _near_rows(f, c, t_from, t_to, out):
    for i in range(len(c)):
        out[i] = stretch_free(
            c[i], t_from[i], t_to[i], f.iparams[3], f.camera, f.fparams[0], f.g_origin, f.g_cell,
            f.g_dims, f.g_start, f.g_pts,
        )  # fmt: skip


# --------------------------------------------------------------------------- kernels: the cache


@kernel
def _slot(keys, key):
    """The slot holding `key`, or the empty one where it would go (linear probing, a mixed hash)."""
    mask = len(keys) - 1
    x = key * 0x2545F4914F6CDD1D
    i = (x ^ (x >> 29)) & mask
    while keys[i] != -1 and keys[i] != key:
        i = (i + 1) & mask
    return i


@kernel
def _rehash(keys, vals, new_keys, new_vals):
    """Every entry of (keys, vals) into the empty (new_keys, new_vals)."""
    for i in range(len(keys)):
        if keys[i] != -1:
            j = _slot(new_keys, keys[i])
            new_keys[j] = keys[i]
            new_vals[j] = vals[i]


@kernel
def _holds(pyr, i, x, y, z, r):
    """Whether pyramid i holds the ball of radius r at (x, y, z), with _MARGIN_M to spare: an
    exit point lies on the face it left by, and a pyramid sharing that face (a neighbour grown from the
    same edge) would hold it only by rounding, and then make no progress; it is passed over for a finer
    one, whatever the rounding."""
    r = r + _MARGIN_M
    if not z <= pyr[i, 4] - r:
        return False
    for face in range(4):
        if not pyr[i, 5 + 3 * face] * x + pyr[i, 6 + 3 * face] * y + pyr[i, 7 + 3 * face] * z >= r:
            return False
    return True


@kernel
def _cached(f, key, u, v, required):
    """The pyramid grown from seed (u, v) for `required` depth, cached under `key`; -1 if none."""
    s = _slot(f.keys, key)
    if f.keys[s] == key:
        return f.vals[s]
    f.meta[_MGROW] += 1
    i = -1
    if f.by_v[0, v, u] >= required:
        i = f.meta[_MCOUNT]
        _grow_into(f, u, v, required, f.pyr, i)
        f.meta[_MCOUNT] += 1
    f.keys[s] = key
    f.vals[s] = i
    f.meta[_MENTRIES] += 1
    return i


@kernel
def _may_fit(f, x, y, z):
    """False only if no pyramid can hold the ball at (x, y, z): a pyramid holding it spans, in the image,
    at least the ball's footprint (the pixels between the rays through x -+ r and y -+ r at depth z),
    inside the image, and its base is no nearer than z + r, so every footprint pixel is at least z + r
    deep. Slack (1e-4 px, 1e-6 m) towards True keeps the answer sound under rounding; True when unsure."""
    if not (z > 1e-6 and np.isfinite(x) and np.isfinite(y)):
        return True
    r = f.fparams[0]
    fx, fy, cx, cy = f.camera[0], f.camera[1], f.camera[2], f.camera[3]
    h, w = f.by_v.shape[1], f.by_v.shape[2]
    # a holding rectangle [u0, u1] x [v0, v1] has u0 <= a, u1 >= b, v0 <= c, v1 >= d
    a = np.floor(fx * (x - r) / z + cx + 0.5 + 1e-4)
    b = np.ceil(fx * (x + r) / z + cx - 0.5 - 1e-4)
    c = np.floor(fy * (y - r) / z + cy + 0.5 + 1e-4)
    d = np.ceil(fy * (y + r) / z + cy - 0.5 - 1e-4)
    if a < 0 or b > w - 1 or c < 0 or d > h - 1:
        return False
    if a > b or c > d:
        return True
    return _strip_at_least(f, int(a), int(b), int(c), int(d), z + r - 1e-6)


@kernel
def blocked_at(f, c, t_from, t_to, samples, p0_clear_m):
    """Whether, at one of `samples` times evenly spaced from t_to back to t_from, the trajectory c (3, D)
    (camera frame) puts the ball where no pyramid can hold it (`_may_fit`), at a time the pyramid check
    covers: depth beyond the near field and, when p0_clear_m >= 0, at least p0_clear_m from the start
    p(t_from) (as past the start's free radius, with 1e-3 m to spare). True means `trajectory_free` is
    False, found without growing a pyramid."""
    if not t_to > t_from:
        return False
    near = f.fparams[1] + 1e-3
    x0, y0, z0 = axis_at(c, 0, t_from), axis_at(c, 1, t_from), axis_at(c, 2, t_from)
    clear2 = (p0_clear_m + 1e-3) ** 2
    for s in range(samples):
        t = t_to - s * (t_to - t_from) / max(samples - 1, 1)
        x, y, z = axis_at(c, 0, t), axis_at(c, 1, t), axis_at(c, 2, t)
        if not z >= near:
            continue
        if p0_clear_m >= 0 and not (x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2 >= clear2:
            continue
        if not _may_fit(f, x, y, z):
            return True
    return False


@kernel
def _lookup(f, x, y, z, exclude):
    """Index of a pyramid holding the vehicle ball at (x, y, z), never `exclude`; -1 if none. Coarse to
    fine: the block's pyramid for the point's depth bin at two sizes, then one for its own pixel."""
    f.meta[_MLOOKUPS] += 1
    if not z > 1e-6:
        return -1
    fx, fy, cx, cy = f.camera[0], f.camera[1], f.camera[2], f.camera[3]
    h, w = f.by_v.shape[1], f.by_v.shape[2]
    uf = np.floor(fx * x / z + cx + 0.5)
    vf = np.floor(fy * y / z + cy + 0.5)
    if not (uf >= 0 and uf < w and vf >= 0 and vf < h):
        return -1
    if not _may_fit(f, x, y, z):
        return -1  # nothing to grow: no pyramid could hold it
    u, v = int(uf), int(vf)
    r = f.fparams[0]
    bins, span = f.iparams[4], f.iparams[5]
    for level in range(2):
        b = f.iparams[level]
        bz = int(z // f.fparams[3 + level])
        if bz >= bins:
            continue  # deeper than any pixel: nothing grows there
        bu, bv = u // b, v // b
        key = ((level * h + bv) * w + bu) * span + bz
        required = round((bz + 1) * f.fparams[3 + level] + r, 6)
        i = _cached(f, key, min(bu * b + b // 2, w - 1), min(bv * b + b // 2, h - 1), required)
        if i >= 0 and i != exclude and _holds(f.pyr, i, x, y, z, r):
            return i
    required = np.ceil((z + r) * 100.0 - 1e-9) / 100.0
    if required > f.fparams[2]:
        return -1
    cents = int(np.round(required * 100))
    i = _cached(f, ((2 * h + v) * w + u) * span + cents, u, v, required)
    if i >= 0 and i != exclude and _holds(f.pyr, i, x, y, z, r):
        return i
    return -1


@kernel
def _lookup_rows(f, pts, exclude, found, start):
    for i in range(start, len(pts)):
        if not has_room(f):
            return i
        found[i] = _lookup(f, pts[i, 0], pts[i, 1], pts[i, 2], exclude[i])
    return len(pts)


# --------------------------------------------------------------------------- kernels: growing


# Growing is a sequence of small dependent rectangle tests per seed (each side's step halves on a
# blocked strip, and the sides take turns, so one side's growth changes the next side's strip).
@kernel
def _log2(n):
    a = 0
    while (2 << a) <= n:
        a += 1
    return a


def _table_levels(n: int) -> int:
    return int(n).bit_length()  # levels 0 .. floor(log2 n)


@kernel
def _min_tables(by_v):
    """Levels 1 on of by_v from the depth image in by_v[0]: a 1-D sparse table down the columns (by_v[a,
    v, u] is the least depth of rows v .. v + 2^a - 1 in column u), so that the least depth of a strip
    is two lookups per column of it, along rows of the table (contiguous: the strip tests vectorise).
    The tables are float32 (half the memory to fill and to read), each depth rounded towards the camera:
    exact for a sensor's float32 depth, and never deeper than the image otherwise. Each level is one
    elementwise pass over the flat image."""
    levels, h, w = by_v.shape
    n = h * w
    flat = by_v.reshape(levels * n)
    for a in range(1, levels):
        src, m = (a - 1) * n, (h - (1 << a) + 1) * w
        shift = (1 << (a - 1)) * w
        _min_of(flat[src : src + m], flat[src + shift : src + shift + m], flat[a * n : a * n + m])


@kernel
def _min_of(a, b, out):
    """out = elementwise min(a, b) (no NaN here). A kernel of its own, on three 1-D views: so that the
    loop vectorises."""
    for i in range(len(out)):
        x, y = a[i], b[i]
        out[i] = x if x < y else y


@kernel
def _strip_min(f, u0, u1, v0, v1):
    """The least depth of the strip [u0, u1] x [v0, v1]."""
    a = _log2(v1 - v0 + 1)
    va = v1 - (1 << a) + 1
    m = np.inf
    for u in range(u0, u1 + 1):
        m = min(m, f.by_v[a, v0, u], f.by_v[a, va, u])
    return m


@kernel
def _strip_at_least(f, u0, u1, v0, v1, req):
    """Whether every pixel of the strip [u0, u1] x [v0, v1] is at least req deep. Compared in float32
    (twice the lanes): x >= req exactly when x >= the least float32 >= req."""
    req32 = np.float32(req)
    if req32 < req:
        req32 = np.nextafter(req32, np.float32(np.inf))
    a = _log2(v1 - v0 + 1)
    va = v1 - (1 << a) + 1
    nearer = 0
    for u in range(u0, u1 + 1):
        nearer += (f.by_v[a, v0, u] < req32) | (f.by_v[a, va, u] < req32)
    return nearer == 0


@kernel
def _grow_into(f, u, v, req, rows, i):
    """Grow the rectangle around seed (u, v) (whose depth is at least req) side by side while its pixels
    are at least req deep; write it into rows[i]: u0, u1, v0, v1, least depth, inward unit normals."""
    h, w = f.by_v.shape[1], f.by_v.shape[2]
    u0, u1, v0, v1 = u, u, v, v
    steps = f.steps
    for side in range(4):
        steps[side] = f.iparams[2]
    growing = True
    while growing:
        growing = False
        for side in range(4):
            s = steps[side]
            if s == 0:
                continue
            if side == 0:
                m = min(s, u0)
                free = m > 0 and _strip_at_least(f, u0 - m, u0 - 1, v0, v1, req)
            elif side == 1:
                m = min(s, w - 1 - u1)
                free = m > 0 and _strip_at_least(f, u1 + 1, u1 + m, v0, v1, req)
            elif side == 2:
                m = min(s, v0)
                free = m > 0 and _strip_at_least(f, u0, u1, v0 - m, v0 - 1, req)
            else:
                m = min(s, h - 1 - v1)
                free = m > 0 and _strip_at_least(f, u0, u1, v1 + 1, v1 + m, req)
            if m == 0:
                steps[side] = 0
            elif free:
                growing = True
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
                growing |= s > 1
    fx, fy, cx, cy = f.camera[0], f.camera[1], f.camera[2], f.camera[3]
    a_l, a_r = (u0 - 0.5 - cx) / fx, (u1 + 0.5 - cx) / fx
    b_t, b_b = (v0 - 0.5 - cy) / fy, (v1 + 0.5 - cy) / fy
    rows[i, 0], rows[i, 1], rows[i, 2], rows[i, 3] = u0, u1, v0, v1
    rows[i, 4] = _strip_min(f, u0, u1, v0, v1)
    normals = ((1.0, 0.0, -a_l), (-1.0, 0.0, a_r), (0.0, 1.0, -b_t), (0.0, -1.0, b_b))
    for face in range(4):
        nx, ny, nz = normals[face]
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        rows[i, 5 + 3 * face], rows[i, 6 + 3 * face], rows[i, 7 + 3 * face] = nx / norm, ny / norm, nz / norm


@kernel
def _grow_rows(f, us, vs, required, rows, ok):
    for i in range(len(us)):
        if f.by_v[0, vs[i], us[i]] >= required[i]:
            _grow_into(f, us[i], vs[i], required[i], rows, i)
            ok[i] = True
