"""The in-flight count preview: fruit tracks confirmed so far, each put on the trunk nearest its ray.

A trunk is a vertical line through its (x, y). The ray of a track starts at the camera centre and passes
through its box centre; the trunk nearest to it is the one whose line comes closest to the ray's ground
projection (a half-line: nothing behind the camera). It is a preview only, made with the pose of the
moment and no depth: the post-flight count triangulates every fruit and gives the count that stands.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import cv2
import numpy as np

from actors.messages import CameraIntrinsics, Detections, Tracks
from actors.tracker.bytetrack import ByteTrackConfig
from actors.tracker.multi_camera import MultiCameraTracker


def ray_trunk_distances(origin: np.ndarray, direction: np.ndarray, trunks_xy: np.ndarray) -> np.ndarray:
    """Horizontal distance from each trunk's vertical line to the ray `origin + t * direction`, t >= 0."""
    o = np.asarray(origin, float)[:2]
    d = np.asarray(direction, float)[:2]
    rel = np.asarray(trunks_xy, float).reshape(-1, 2) - o
    dd = float(d @ d)
    t = np.maximum(rel @ d / dd, 0.0) if dd > 1e-18 else np.zeros(len(rel))  # straight down: the camera
    return np.linalg.norm(rel - t[:, None] * d, axis=1)


def nearest_trunk(origin: np.ndarray, direction: np.ndarray, trunks_xy: np.ndarray) -> int:
    """Index of the trunk nearest the ray (the first of equals); -1 without trunks."""
    if len(trunks_xy) == 0:
        return -1
    return int(np.argmin(ray_trunk_distances(origin, direction, trunks_xy)))


def pixel_rays_camera(uv: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """Unit rays in camera axes (OpenCV) through continuous pixel coordinates `uv` (N, 2), undistorted."""
    k = np.array([[intr.fx, 0.0, intr.cx], [0.0, intr.fy, intr.cy], [0.0, 0.0, 1.0]])
    pts = (np.asarray(uv, np.float64).reshape(-1, 1, 2) - 0.5).astype(np.float64)  # to OpenCV pixel centres
    xy = cv2.undistortPoints(pts, k, np.asarray(intr.distortion, np.float64)).reshape(-1, 2)
    rays = np.column_stack([xy, np.ones(len(xy))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


class CountPreview:
    """ByteTrack on the detector's stream; each confirmed track on the trunk nearest its latest ray."""

    def __init__(
        self,
        trees: Sequence[tuple[int, tuple[float, float]]],
        tracker: ByteTrackConfig | None = None,
        class_ids: tuple[int, ...] | None = None,
        nested_share: float | None = None,
    ) -> None:
        self.tree_ids = [int(t) for t, _ in trees]
        self.trunks_xy = np.array([xy for _, xy in trees], float).reshape(-1, 2)
        self.tracker = MultiCameraTracker(tracker, class_ids, nested_share)
        self.tree_of: dict[tuple[str, int], int] = {}  # (camera, track id) -> tree id (-1: none known)

    def update(
        self, det: Detections, intr: CameraIntrinsics | None, world_from_camera: np.ndarray | None
    ) -> Tracks:
        """Track one frame; with the camera's intrinsics and pose, (re)assign its confirmed tracks."""
        tracks = self.tracker.update(det)
        if not len(tracks.track_ids):
            return tracks
        trees = np.full(len(tracks.track_ids), -1)
        if intr is not None and world_from_camera is not None and len(self.tree_ids):
            b = tracks.boxes_xyxy.astype(np.float64)
            uv = np.column_stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2])
            wc = np.asarray(world_from_camera, float)
            dirs = pixel_rays_camera(uv, intr) @ wc[:3, :3].T
            trees = [self.tree_ids[nearest_trunk(wc[:3, 3], d, self.trunks_xy)] for d in dirs]
        for tid, tree in zip(tracks.track_ids, trees):
            key = (det.camera, int(tid))
            if tree >= 0 or key not in self.tree_of:
                self.tree_of[key] = int(tree)
        return tracks

    @property
    def count(self) -> int:
        return len(self.tree_of)

    def per_tree(self) -> dict[str, int]:
        """Tracks per tree id (as strings, every tree listed; "-1": tracks seen without a pose yet)."""
        out = {str(t): 0 for t in self.tree_ids}
        for tree, n in Counter(self.tree_of.values()).items():
            out[str(tree)] = out.get(str(tree), 0) + n
        return out
