"""Analytic depth scenes for the planner's bench and tests: ground, poles, tree blobs, walls.

Depth images are ray cast in closed form (planes, vertical cylinders, spheres, boxes), so a test can
render a frame from any pose without the orchard meshes. Depth is along the camera z axis, 0 where
nothing is hit within `max_range_m` (like a RealSense stream).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from actors.messages import CameraIntrinsics


@dataclass
class Scene:
    """Obstacles in the world frame (x along rows, y across, z up)."""

    ground_z_m: float | None = 0.0
    cylinders: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # x, y, r, z0, z1
    spheres: list[tuple[float, float, float, float]] = field(default_factory=list)  # x, y, z, r
    boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = field(default_factory=list)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from points (N, 3) to the nearest obstacle surface (negative inside)."""
        p = np.atleast_2d(points)
        d = np.full(len(p), np.inf)
        if self.ground_z_m is not None:
            d = np.minimum(d, p[:, 2] - self.ground_z_m)
        for x, y, r, z0, z1 in self.cylinders:
            radial = np.hypot(p[:, 0] - x, p[:, 1] - y) - r
            axial = np.maximum(z0 - p[:, 2], p[:, 2] - z1)
            outside = np.hypot(np.maximum(radial, 0), np.maximum(axial, 0))
            d = np.minimum(d, np.where((radial < 0) & (axial < 0), np.maximum(radial, axial), outside))
        for x, y, z, r in self.spheres:
            d = np.minimum(d, np.linalg.norm(p - [x, y, z], axis=1) - r)
        for lo, hi in self.boxes:
            lo, hi = np.asarray(lo), np.asarray(hi)
            q = np.maximum(lo - p, p - hi)
            outside = np.linalg.norm(np.maximum(q, 0), axis=1)
            d = np.minimum(d, np.where((q < 0).all(axis=1), q.max(axis=1), outside))
        return d

    @staticmethod
    def _maybe_seen(centre, radius, world_from_camera, k: CameraIntrinsics, max_range_m: float) -> bool:
        """Cull a bounding sphere that lies behind the camera, beyond the range or outside the view."""
        c = world_from_camera[:3, :3].T @ (centre - world_from_camera[:3, 3])
        dist = float(np.linalg.norm(c))
        if dist - radius > max_range_m or c[2] < -radius:
            return False
        if dist <= radius:
            return True
        half_h = math.atan2(0.5 * k.width, k.fx)
        half_v = math.atan2(0.5 * k.height, k.fy)
        ang = math.asin(min(1.0, radius / dist))
        return (
            abs(math.atan2(c[0], c[2])) <= half_h + ang + 1e-6
            and abs(math.atan2(c[1], c[2])) <= half_v + ang + 1e-6
        )

    def render(
        self, world_from_camera: np.ndarray, k: CameraIntrinsics, max_range_m: float = 12.0
    ) -> np.ndarray:
        """Depth image (H, W) float32 seen from `world_from_camera` (4, 4)."""
        u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
        rays_c = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], axis=-1).reshape(
            -1, 3
        )
        r = world_from_camera[:3, :3]
        o = world_from_camera[:3, 3]
        d = rays_c @ r.T  # world direction per unit camera depth
        t = np.full(len(d), np.inf)
        if self.ground_z_m is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                tg = (self.ground_z_m - o[2]) / d[:, 2]
            t = np.where((tg > 0) & np.isfinite(tg), np.minimum(t, tg), t)
        for x, y, rad, z0, z1 in self.cylinders:
            centre = np.array([x, y, 0.5 * (z0 + z1)])
            if not self._maybe_seen(
                centre, math.hypot(rad, 0.5 * (z1 - z0)), world_from_camera, k, max_range_m
            ):
                continue
            ox, oy = o[0] - x, o[1] - y
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = 2 * (ox * d[:, 0] + oy * d[:, 1])
            c = ox**2 + oy**2 - rad**2
            disc = b**2 - 4 * a * c
            with np.errstate(invalid="ignore", divide="ignore"):
                tc = (-b - np.sqrt(disc)) / (2 * a)
            z = o[2] + tc * d[:, 2]
            hit = (disc >= 0) & (tc > 0) & (z >= z0) & (z <= z1)
            t = np.where(hit, np.minimum(t, tc), t)
        dd = (d**2).sum(1)
        for x, y, z, rad in self.spheres:
            if not self._maybe_seen(np.array([x, y, z]), rad, world_from_camera, k, max_range_m):
                continue
            oc = o - [x, y, z]
            a = dd
            b = 2 * d @ oc
            c = oc @ oc - rad**2
            disc = b**2 - 4 * a * c
            with np.errstate(invalid="ignore"):
                ts = (-b - np.sqrt(disc)) / (2 * a)
            hit = (disc >= 0) & (ts > 0)
            t = np.where(hit, np.minimum(t, ts), t)
        for lo, hi in self.boxes:
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (np.asarray(lo) - o) / d
                t2 = (np.asarray(hi) - o) / d
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= np.maximum(tmin, 0)) & (tmin > 0)
            t = np.where(hit, np.minimum(t, tmin), t)
        t = np.where(t <= max_range_m, t, 0.0)  # t is the camera depth because rays have z = 1
        return t.reshape(k.height, k.width).astype(np.float32)


def orchard_scene(
    length_m: float = 30.0,
    row_half_width_m: float = 1.6,
    spacing_m: float = 1.5,
    poles: list[tuple[float, float]] | None = None,
    seed: int = 0,
) -> Scene:
    """Two hedge-like rows either side of y = 0: trunks, canopy blobs and support posts, plus poles."""
    rng = np.random.default_rng(seed)
    s = Scene()
    for side in (-1.0, 1.0):
        for x in np.arange(0.0, length_m, spacing_m):
            y = side * (row_half_width_m + 0.4 + rng.uniform(-0.1, 0.1))
            s.cylinders.append((x, y, 0.08, 0.0, 1.2))
            for _ in range(3):
                s.spheres.append(
                    (
                        x + rng.uniform(-0.5, 0.5),
                        y + rng.uniform(-0.2, 0.2),
                        rng.uniform(1.3, 2.6),
                        rng.uniform(0.35, 0.6),
                    )
                )
    for px, py in poles or []:
        s.cylinders.append((px, py, 0.06, 0.0, 3.5))
    return s


def default_intrinsics() -> CameraIntrinsics:
    """A 160x120 depth stream with a RealSense-like 87 x 58 degree field of view."""
    return CameraIntrinsics.from_fov(160, 120, 87.0, 58.0)
