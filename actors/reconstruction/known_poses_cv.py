"""Known-pose triangulation on OpenCV and scipy, for where pycolmap is missing (it has no aarch64 wheel).

The same steps as COLMAP's with poses held: each track is triangulated by a RANSAC over pairs of its
observations (a two-view DLT per pair, inliers by the angle between each viewing ray and the point,
in front of every inlier camera, rays meeting at `min_tri_angle`), the winner refitted by a multi-view
DLT on its inliers; then each point's reprojection error is minimised by scipy's least squares. With
poses and intrinsics held, bundle adjustment falls apart into one small problem per point, so that is
the whole of it.

`PointModel` is what the count reads and writes of a reconstruction: camera centres, points with their
colours, a COLMAP text model (cameras.txt, images.txt, points3D.txt, which the COLMAP GUI opens) and a
PLY file. Pixel conventions as in triangulate.py: keypoints are continuous pixel coordinates, so the
principal point is (cx + 0.5, cy + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from actors.messages import CameraIntrinsics

Obs = tuple[int, int]  # (image id, keypoint index), image ids from 1


def colmap_camera_params(intr: CameraIntrinsics) -> tuple[str, list[float]]:
    """The COLMAP camera model and parameters of these intrinsics (OpenCV distortion k1, k2, p1, p2, k3)."""
    d = tuple(intr.distortion) + (0.0,) * (5 - len(intr.distortion))
    base = [intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5]
    if not any(d):
        return "PINHOLE", base
    if d[4] == 0.0:
        return "OPENCV", base + list(d[:4])
    return "FULL_OPENCV", base + list(d[:5]) + [0.0, 0.0, 0.0]


def camera_matrix(intr: CameraIntrinsics) -> np.ndarray:
    return np.array([[intr.fx, 0.0, intr.cx + 0.5], [0.0, intr.fy, intr.cy + 0.5], [0.0, 0.0, 1.0]])


def dlt(cam_from_world: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Linear triangulation from N >= 2 views: 3x4 poses (N, 3, 4) and undistorted normalised image
    points (N, 2); the point (3,) that minimises the algebraic error, by SVD."""
    p = np.asarray(cam_from_world, np.float64)
    a = np.concatenate([xy[:, :1] * p[:, 2] - p[:, 0], xy[:, 1:] * p[:, 2] - p[:, 1]], axis=0)
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)  # equal weight per equation
    x = np.linalg.svd(a)[2][-1]
    return x[:3] / x[3] if abs(x[3]) > 1e-12 else np.full(3, np.nan)


def _dlt_pairs(p: np.ndarray, xy: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Two-view DLT for many pairs at once: (P, 3) points (NaN at infinity)."""
    rows = [xy[i, :1] * p[i, 2] - p[i, 0], xy[i, 1:] * p[i, 2] - p[i, 1]]
    rows += [xy[j, :1] * p[j, 2] - p[j, 0], xy[j, 1:] * p[j, 2] - p[j, 1]]
    a = np.stack(rows, axis=1)
    a /= np.maximum(np.linalg.norm(a, axis=2, keepdims=True), 1e-12)
    x = np.linalg.svd(a)[2][:, -1]
    w = np.where(np.abs(x[:, 3]) > 1e-12, x[:, 3], np.nan)
    return x[:, :3] / w[:, None]


class CvViews:
    """The frames' poses, cameras and keypoints, with projection by OpenCV's camera model."""

    def __init__(self, frames, cameras: dict[str, CameraIntrinsics]) -> None:
        self.ids_of_camera = {name: i for i, name in enumerate(sorted(cameras), start=1)}
        self.intrinsics = {self.ids_of_camera[n]: c for n, c in cameras.items()}
        self.K = {cid: camera_matrix(c) for cid, c in self.intrinsics.items()}
        self.dist = {cid: np.asarray(c.distortion, np.float64) for cid, c in self.intrinsics.items()}
        self.names = [f.name for f in frames]
        self.cam = [self.ids_of_camera[f.camera] for f in frames]
        self.poses = np.array([np.asarray(f.cam_from_world, np.float64)[:3] for f in frames]).reshape(
            -1, 3, 4
        )
        self.centres = -np.einsum("nji,nj->ni", self.poses[:, :, :3], self.poses[:, :, 3])
        self.keypoints = [np.asarray(f.uv, np.float64).reshape(-1, 2) for f in frames]
        self.normalised = [self._undistort(c, uv) for c, uv in zip(self.cam, self.keypoints)]

    def _undistort(self, cid: int, uv: np.ndarray) -> np.ndarray:
        if not len(uv):
            return uv.copy()
        return cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K[cid], self.dist[cid]).reshape(-1, 2)

    # the geometry the shared triangulation code asks of either backend
    def image_ids(self) -> range:
        return range(1, len(self.cam) + 1)

    def camera_ids(self) -> list[int]:
        return sorted(self.intrinsics)

    def camera_id(self, image_id: int) -> int:
        return self.cam[image_id - 1]

    def focal(self, camera_id: int) -> tuple[float, float]:
        k = self.K[camera_id]
        return float(k[0, 0]), float(k[1, 1])

    def uv(self, image_id: int, idx: int) -> np.ndarray:
        return self.keypoints[image_id - 1][idx]

    def pose(self, image_id: int) -> np.ndarray:
        return self.poses[image_id - 1]

    def centre(self, image_id: int) -> np.ndarray:
        return self.centres[image_id - 1]

    def depth(self, image_id: int, xyz: np.ndarray) -> float:
        p = self.poses[image_id - 1]
        return float(p[2, :3] @ xyz + p[2, 3])

    def img_from_cam(self, image_id: int, pc: np.ndarray) -> np.ndarray:
        return self.img_from_cam_many(self.camera_id(image_id), np.asarray(pc, np.float64)[None])[0]

    def img_from_cam_many(self, camera_id: int, pc: np.ndarray) -> np.ndarray:
        """Pixels of camera-frame points (N, 3) in front of the camera."""
        zero = np.zeros(3)
        uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), zero, zero, self.K[camera_id], self.dist[camera_id])
        return uv.reshape(-1, 2)

    def cam_from_img(self, image_id: int, uv: np.ndarray) -> np.ndarray:
        return self._undistort(self.camera_id(image_id), np.asarray(uv, np.float64).reshape(1, 2))[0]

    def project(self, image_id: int, xyz: np.ndarray) -> np.ndarray | None:
        p = self.poses[image_id - 1]
        pc = p[:, :3] @ xyz + p[:, 3]
        return None if pc[2] < np.finfo(float).eps else self.img_from_cam(image_id, pc)


@dataclass(frozen=True)
class RansacOptions:
    max_error_rad: float  # angular inlier threshold
    min_tri_angle_rad: float
    seed: int = 0
    max_pairs: int = 300  # pairs tried per track; all of them when a track has fewer


def _angular_errors(views: CvViews, obs: list[Obs], xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, N) angle between each observation's ray and each of P points, and (P, N) depths."""
    ids = np.array([i for i, _ in obs]) - 1
    p = views.poses[ids]
    pc = np.einsum("nij,pj->pni", p[:, :, :3], xyz) + p[None, :, :, 3]
    ray = np.array([np.append(views.normalised[i - 1][j], 1.0) for i, j in obs])
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cos = np.einsum("pni,ni->pn", pc, ray) / np.maximum(np.linalg.norm(pc, axis=2), 1e-12)
    return np.arccos(np.clip(cos, -1.0, 1.0)), pc[:, :, 2]


def _tri_angle_ok(centres: np.ndarray, xyz: np.ndarray, min_rad: float) -> bool:
    rays = xyz[None] - centres
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    return bool(np.arccos(np.clip(np.min(rays @ rays.T), -1.0, 1.0)) >= min_rad)


def ransac_triangulate(views: CvViews, obs: list[Obs], opts: RansacOptions):
    """(xyz, inlier observations) or None: the pair whose two-view point has the most inliers (then the
    smallest summed error), its inliers refitted by a multi-view DLT and taken again from that point."""
    n = len(obs)
    if n < 2:
        return None
    i, j = np.triu_indices(n, 1)
    if len(i) > opts.max_pairs:
        pick = np.random.default_rng(opts.seed).choice(len(i), opts.max_pairs, replace=False)
        i, j = i[np.sort(pick)], j[np.sort(pick)]
    ids = np.array([k for k, _ in obs]) - 1
    xy = np.array([views.normalised[k - 1][m] for k, m in obs])
    p, centres = views.poses[ids], views.centres[ids]
    pts = _dlt_pairs(p, xy, i, j)
    ok = np.all(np.isfinite(pts), axis=1)
    rays_i, rays_j = pts - centres[i], pts - centres[j]
    cos = np.einsum("pi,pi->p", rays_i, rays_j) / np.maximum(
        np.linalg.norm(rays_i, axis=1) * np.linalg.norm(rays_j, axis=1), 1e-12
    )
    ok &= np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1, 1)) >= opts.min_tri_angle_rad
    if not ok.any():
        return None
    pts = pts[ok]
    err, depth = _angular_errors(views, obs, pts)
    inl = (err <= opts.max_error_rad) & (depth > 0)
    score = inl.sum(axis=1) - np.where(inl, err, 0.0).sum(axis=1) / (n * opts.max_error_rad + 1e-12)
    best = int(np.argmax(score))
    mask = inl[best]
    xyz = pts[best]
    for _ in range(2):  # local optimisation: refit on the inliers, take the inliers of the refit
        if mask.sum() < 2:
            break
        refit = dlt(p[mask], xy[mask])
        if not np.all(np.isfinite(refit)):
            break
        e, d = _angular_errors(views, obs, refit[None])
        m2 = (e[0] <= opts.max_error_rad) & (d[0] > 0)
        if m2.sum() < mask.sum():
            break
        xyz, mask = refit, m2
    inliers = [o for o, k in zip(obs, mask) if k]
    if len(inliers) < 2 or not _tri_angle_ok(centres[mask], xyz, opts.min_tri_angle_rad):
        return None
    return xyz, inliers


def refine_point(views: CvViews, xyz: np.ndarray, obs: list[Obs]) -> np.ndarray:
    """The point minimising its squared reprojection error in pixels, poses and intrinsics held."""
    ids = np.array([i for i, _ in obs]) - 1
    p = views.poses[ids]
    uv = np.array([views.keypoints[i - 1][j] for i, j in obs])
    cams = np.array([views.cam[k] for k in ids])

    def residuals(x: np.ndarray) -> np.ndarray:
        pc = np.einsum("nij,j->ni", p[:, :, :3], x) + p[:, :, 3]
        pc[:, 2] = np.maximum(pc[:, 2], 1e-6)
        proj = np.empty_like(uv)
        for cid in np.unique(cams):
            proj[cams == cid] = views.img_from_cam_many(int(cid), pc[cams == cid])
        return (proj - uv).ravel()

    sol = least_squares(residuals, np.asarray(xyz, np.float64), method="lm", x_scale=0.1)
    return sol.x if sol.success and np.all(np.isfinite(sol.x)) else np.asarray(xyz, np.float64)


@dataclass
class ModelImage:
    name: str
    camera_id: int
    cam_from_world: np.ndarray  # (3, 4)
    keypoints: np.ndarray  # (K, 2)

    def projection_center(self) -> np.ndarray:
        return -self.cam_from_world[:, :3].T @ self.cam_from_world[:, 3]


@dataclass
class ModelPoint:
    xyz: np.ndarray
    track: list[Obs]
    error: float
    color: np.ndarray = field(default_factory=lambda: np.full(3, 255, np.uint8))


class PointModel:
    """Cameras, posed images and points: what the count reads of a reconstruction, and writes. The
    method names are pycolmap.Reconstruction's, as the count takes either."""

    def __init__(self, views: CvViews) -> None:
        self.cameras = dict(views.intrinsics)
        self.images = {
            k: ModelImage(views.names[k - 1], views.camera_id(k), views.pose(k), views.keypoints[k - 1])
            for k in views.image_ids()
        }
        self.points: dict[int, ModelPoint] = {}

    def add_point3D(self, xyz: np.ndarray, track: list[Obs], error: float) -> int:
        pid = max(self.points, default=0) + 1
        self.points[pid] = ModelPoint(np.asarray(xyz, np.float64), list(track), float(error))
        return pid

    def point3D_ids(self) -> list[int]:
        return sorted(self.points)

    def point3D(self, pid: int) -> ModelPoint:
        return self.points[pid]

    def num_points3D(self) -> int:
        return len(self.points)

    def num_reg_images(self) -> int:
        return len(self.images)

    def write(self, folder: str | Path) -> None:
        """A COLMAP text model: cameras.txt, images.txt, points3D.txt."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        lines = []
        for cid, intr in sorted(self.cameras.items()):
            model, params = colmap_camera_params(intr)
            lines.append(f"{cid} {model} {intr.width} {intr.height} " + " ".join(f"{v:.12g}" for v in params))
        (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
        point_of = {(i, j): pid for pid, p in self.points.items() for i, j in p.track}
        lines = []
        for k, im in sorted(self.images.items()):
            qx, qy, qz, qw = Rotation.from_matrix(im.cam_from_world[:, :3]).as_quat()
            t = im.cam_from_world[:, 3]
            lines.append(f"{k} {qw:.17g} {qx:.17g} {qy:.17g} {qz:.17g} {t[0]:.17g} {t[1]:.17g} {t[2]:.17g} "
                         f"{im.camera_id} {im.name or k}")  # fmt: skip
            lines.append(" ".join(f"{u:.6f} {v:.6f} {point_of.get((k, j), -1)}"
                                  for j, (u, v) in enumerate(im.keypoints)))  # fmt: skip
        (folder / "images.txt").write_text("\n".join(lines) + "\n")
        lines = []
        for pid, p in sorted(self.points.items()):
            r, g, b = (int(c) for c in p.color)
            track = " ".join(f"{i} {j}" for i, j in p.track)
            lines.append(
                f"{pid} {p.xyz[0]:.17g} {p.xyz[1]:.17g} {p.xyz[2]:.17g} {r} {g} {b} {p.error:.6g} {track}"
            )
        (folder / "points3D.txt").write_text("\n".join(lines) + "\n")

    def export_PLY(self, path: str | Path) -> None:
        """Points with their colours, as an ASCII PLY."""
        head = ["ply", "format ascii 1.0", f"element vertex {len(self.points)}"]
        head += [f"property float {a}" for a in "xyz"] + [
            f"property uchar {c}" for c in ("red", "green", "blue")
        ]
        rows = [
            " ".join([f"{v:.6f}" for v in p.xyz] + [str(int(c)) for c in p.color])
            for _, p in sorted(self.points.items())
        ]
        Path(path).write_text("\n".join(head + ["end_header"] + rows) + "\n")
