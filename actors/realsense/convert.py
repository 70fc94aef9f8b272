"""Pure conversions from what librealsense hands over to our messages and frames (testable without a device).

- depth: z16 counts times the depth scale, in metres; 0 (no return) and anything past `max_depth_m`
  become 0, the "invalid" of `DepthFrame`;
- intrinsics: `rs2_intrinsics` (fx, fy, ppx, ppy, coeffs) to `CameraIntrinsics`;
- binning: the onboard graph is proven in real time (`canopy bench onboard`) at 320 x 240 infrared and
  160 x 120 depth, so a 640 x 480 stream is binned 2 x 2 for the estimator (mean) and 4 x 4 for the
  planner (nearest valid return: a block is as near as its nearest surface);
- extrinsics: `rs2_extrinsics` holds a column-major 3x3 rotation and a translation in metres, mapping
  points of the "from" stream into the "to" stream: `p_to = R p_from + t`;
- IMU axes: librealsense reports the D455's gyro and accelerometer in the depth camera's axes
  (x right, y down, z forward), the accelerometer as specific force (at rest it reads about -9.81 on y
  with the camera upright). Our IMU samples are in the body (FLU): `R_body_imu = R_body_camera R_camera_imu`.
"""

from __future__ import annotations

from collections import deque

import cv2
import numpy as np

from actors.messages import CameraIntrinsics


def depth_to_metres(z16: np.ndarray, depth_scale_m: float, max_depth_m: float) -> np.ndarray:
    """(H, W) uint16 depth counts -> (H, W) float32 metres, 0 where invalid or beyond `max_depth_m`."""
    if z16.dtype != np.uint16 or z16.ndim != 2:
        raise ValueError(f"depth: expected an (H, W) uint16 array, got {z16.dtype} {z16.shape}")
    depth = z16.astype(np.float32) * np.float32(depth_scale_m)
    depth[depth > max_depth_m] = 0.0
    return depth


def intrinsics_from_rs(
    width: int, height: int, fx: float, fy: float, ppx: float, ppy: float, coeffs
) -> CameraIntrinsics:
    """`rs2_intrinsics` fields -> CameraIntrinsics (D4xx depth and infrared are rectified: no distortion)."""
    dist = tuple(float(c) for c in list(coeffs)[:5]) if coeffs is not None else (0.0,) * 5
    return CameraIntrinsics(int(width), int(height), float(fx), float(fy), float(ppx), float(ppy), dist)


def binned_intrinsics(intr: CameraIntrinsics, k: int) -> CameraIntrinsics:
    """The intrinsics of an image binned k x k (pixel centres: a block's centre is its new pixel's)."""
    if k == 1:
        return intr
    return CameraIntrinsics(
        intr.width // k,
        intr.height // k,
        intr.fx / k,
        intr.fy / k,
        (intr.cx + 0.5) / k - 0.5,
        (intr.cy + 0.5) / k - 0.5,
        intr.distortion,
    )


def bin_mean(img: np.ndarray, k: int) -> np.ndarray:
    """(H, W) uint8 -> (H // k, W // k), each pixel its k x k block's mean (OpenCV's area resampling)."""
    if k == 1:
        return img
    h, w = img.shape[0] // k, img.shape[1] // k
    return cv2.resize(img[: h * k, : w * k], (w, h), interpolation=cv2.INTER_AREA)


def bin_nearest(depth_m: np.ndarray, k: int) -> np.ndarray:
    """(H, W) metres, 0 invalid -> (H // k, W // k), each pixel its block's nearest valid depth (0 if
    the block has none): binning never hides an obstacle from the planner."""
    if k == 1:
        return depth_m
    h, w = depth_m.shape[0] // k, depth_m.shape[1] // k
    blocks = depth_m[: h * k, : w * k].reshape(h, k, w, k)
    near = np.where(blocks > 0, blocks, np.inf).min(axis=(1, 3))
    return np.where(np.isfinite(near), near, 0.0).astype(np.float32)


def extrinsic_matrix(rotation_col_major, translation_m) -> np.ndarray:
    """`rs2_extrinsics` -> the 4x4 `to_from_from` transform."""
    r = np.asarray(rotation_col_major, float).reshape(3, 3).T  # column-major storage
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = np.asarray(translation_m, float)
    return t


def invert_transform(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def body_from_imu_rotation(body_from_camera: np.ndarray, camera_from_imu: np.ndarray) -> np.ndarray:
    """The 3x3 rotation that takes IMU-axis vectors into the body (FLU)."""
    return (np.asarray(body_from_camera, float) @ np.asarray(camera_from_imu, float))[:3, :3]


class DeviceClockMapper:
    """Maps a sensor's own timestamps to the runtime clock: offset = min(arrival - device) over a window.

    Transport delay only ever adds, so the smallest difference seen lately is the best offset; the
    window follows a slow drift between the two clocks.
    """

    def __init__(self, window: int = 2000) -> None:
        self._diffs: deque[int] = deque(maxlen=window)
        self._min: int | None = None

    def map(self, device_ns: int, arrival_clock_ns: int) -> int:
        diff = int(arrival_clock_ns) - int(device_ns)
        full = len(self._diffs) == self._diffs.maxlen
        dropped = self._diffs[0] if full else None
        self._diffs.append(diff)
        if self._min is None or diff < self._min:
            self._min = diff
        elif dropped is not None and dropped == self._min:
            self._min = min(self._diffs)
        return int(device_ns) + self._min

    @property
    def offset_ns(self) -> int | None:
        return self._min


def video_messages(
    stamp_ns: int,
    z16: np.ndarray,
    ir_left: np.ndarray,
    ir_right: np.ndarray,
    depth_scale_m: float,
    max_depth_m: float,
    intrinsics: CameraIntrinsics,
    baseline_m: float,
    body_from_camera: np.ndarray,
    stereo_binning: int = 1,
    depth_binning: int = 1,
):
    """One D455 frameset -> (DepthFrame, StereoFrame), each binned by its factor. Depth is registered to
    the left infrared camera."""
    from actors.messages import DepthFrame, StereoFrame

    shape = (intrinsics.height, intrinsics.width)
    for name, img in (("depth", z16), ("infrared 1", ir_left), ("infrared 2", ir_right)):
        if img.shape != shape:
            raise ValueError(f"{name}: expected {shape[1]}x{shape[0]} px, got {img.shape}")
    for name, img in (("infrared 1", ir_left), ("infrared 2", ir_right)):
        if img.dtype != np.uint8:
            raise ValueError(f"{name}: expected y8 (uint8), got {img.dtype}")
    body = np.asarray(body_from_camera, float)
    metres = bin_nearest(depth_to_metres(z16, depth_scale_m, max_depth_m), depth_binning)
    depth = DepthFrame(stamp_ns, metres, binned_intrinsics(intrinsics, depth_binning), body)
    left, right = bin_mean(ir_left, stereo_binning), bin_mean(ir_right, stereo_binning)
    stereo_intr = binned_intrinsics(intrinsics, stereo_binning)
    stereo = StereoFrame(stamp_ns, left, right, stereo_intr, float(baseline_m), body)
    return depth, stereo
