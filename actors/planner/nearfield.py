"""The near field: surface points near the camera in a uniform grid, and trajectory stretches tested at
dense samples for clearance from them.

Near the camera a pyramid cannot hold the vehicle ball (it is wider than the view there), so that
stretch of a trajectory is tested against the observed surface points instead: every sample in the view
and in front of the camera, and no surface point (seen now, or remembered from the last frames) within
the radius plus half the largest gap between samples. The grid answers "is any point nearer than d" from
the cells the ball around a sample overlaps, with the same verdict as a nearest-neighbour query.
"""

from __future__ import annotations

import math

from actors.planner.jit import kernel

_MAX_CELLS_PER_AXIS = 64


# the most cells a grid has: start arrays of this length hold any grid
MAX_CELLS = _MAX_CELLS_PER_AXIS**3


@kernel
def build_grid(points, n, cell_m, origin, dims, start, which, out):
    """The grid of points[:n] (N, 3): into origin (3,), dims (3,) (cells per axis), start (at least
    cells + 2; the points of cell i are out[start[i]:start[i + 1]], cells numbered x fastest) and out (the
    points sorted by cell; at least n rows), with which (n,) as scratch. Returns (cell size, cells)."""
    for a in range(3):
        origin[a] = 0.0
        dims[a] = 1
    if n == 0:
        start[0], start[1] = 0, 0
        return cell_m, 1
    lo0, lo1, lo2 = points[0, 0], points[0, 1], points[0, 2]
    hi0, hi1, hi2 = lo0, lo1, lo2
    for i in range(n):
        lo0, hi0 = min(lo0, points[i, 0]), max(hi0, points[i, 0])
        lo1, hi1 = min(lo1, points[i, 1]), max(hi1, points[i, 1])
        lo2, hi2 = min(lo2, points[i, 2]), max(hi2, points[i, 2])
    cell = cell_m
    cell = max(cell, (hi0 - lo0) / (_MAX_CELLS_PER_AXIS - 1))
    cell = max(cell, (hi1 - lo1) / (_MAX_CELLS_PER_AXIS - 1))
    cell = max(cell, (hi2 - lo2) / (_MAX_CELLS_PER_AXIS - 1))
    origin[0], origin[1], origin[2] = lo0, lo1, lo2
    dims[0], dims[1], dims[2] = (
        int((hi0 - lo0) / cell) + 1,
        int((hi1 - lo1) / cell) + 1,
        int((hi2 - lo2) / cell) + 1,
    )
    ncell = dims[0] * dims[1] * dims[2]
    for c in range(ncell + 2):
        start[c] = 0
    for i in range(n):
        ix = min(int((points[i, 0] - lo0) / cell), dims[0] - 1)
        iy = min(int((points[i, 1] - lo1) / cell), dims[1] - 1)
        iz = min(int((points[i, 2] - lo2) / cell), dims[2] - 1)
        which[i] = ix + dims[0] * (iy + dims[1] * iz)
        start[which[i] + 2] += 1
    for c in range(ncell):  # start[c + 1]: where cell c begins ...
        start[c + 2] += start[c + 1]
    for i in range(n):  # ... and, once its points are placed, where it ends
        j = start[which[i] + 1]
        start[which[i] + 1] += 1
        out[j, 0], out[j, 1], out[j, 2] = points[i, 0], points[i, 1], points[i, 2]
    return cell, ncell


@kernel
def _cells(p, d, origin, cell, dims):
    """The range of grid cells along one axis that a ball of radius d around coordinate p overlaps."""
    lo = max(int(math.floor((p - d - origin) / cell)), 0)
    return lo, min(int(math.floor((p + d - origin) / cell)), dims - 1)


@kernel
def _any_within(origin, cell, dims, start, pts, x, y, z, d):
    """Whether a point of the grid lies nearer than d to (x, y, z)."""
    x0, x1 = _cells(x, d, origin[0], cell, dims[0])
    y0, y1 = _cells(y, d, origin[1], cell, dims[1])
    z0, z1 = _cells(z, d, origin[2], cell, dims[2])
    if x0 > x1 or y0 > y1 or z0 > z1:
        return False
    d2 = d * d
    for iz in range(z0, z1 + 1):
        for iy in range(y0, y1 + 1):
            row = dims[0] * (iy + dims[1] * iz)
            for j in range(start[row + x0], start[row + x1 + 1]):
                dx, dy, dz = pts[j, 0] - x, pts[j, 1] - y, pts[j, 2] - z
                if dx * dx + dy * dy + dz * dz < d2:
                    return True
    return False


@kernel
def _at(c, t_from, t_to, s, samples):
    """Sample s of `samples` evenly spaced on [t_from, t_to] of c (3, D) (as numpy's linspace: the last
    exactly at t_to)."""
    frac = 1.0 if s == samples - 1 else s * (1.0 / (samples - 1))
    t = t_from + frac * (t_to - t_from)
    d = c.shape[1]
    x, y, z = c[0, d - 1], c[1, d - 1], c[2, d - 1]
    for k in range(d - 2, -1, -1):
        x = x * t + c[0, k]
        y = y * t + c[1, k]
        z = z * t + c[2, k]
    return x, y, z


@kernel
def stretch_free(c, t_from, t_to, samples, camera, radius_m, origin, cell, dims, start, pts):
    """Whether the ball is clear on [t_from, t_to] of the trajectory c (3, D) in the camera frame, at
    `samples` (>= 2) evenly spaced times; camera = (fx, fy, cx, cy, width, height)."""
    fx, fy, cx, cy, w, h = camera[0], camera[1], camera[2], camera[3], camera[4], camera[5]
    gap = 0.0
    px, py, pz = 0.0, 0.0, 0.0
    for s in range(samples):
        x, y, z = _at(c, t_from, t_to, s, samples)
        if not z > 1e-3:
            return False
        u = fx * x / z + cx
        v = fy * y / z + cy
        if not (u >= -0.5 and u <= w - 0.5 and v >= -0.5 and v <= h - 0.5):
            return False
        if s > 0:
            gap = max(gap, math.sqrt((x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2))
        px, py, pz = x, y, z
    if len(pts) == 0:
        return True
    need = radius_m + 0.5 * gap
    for s in range(samples):
        x, y, z = _at(c, t_from, t_to, s, samples)
        if _any_within(origin, cell, dims, start, pts, x, y, z, need):
            return False
    return True
