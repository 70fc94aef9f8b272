"""Estimator speed: microseconds per IMU step and milliseconds per stereo update, beside baselines
measured in the same run (a bare 15x15 covariance product; OpenCV's pyramidal KLT on the same frames)."""

from __future__ import annotations

import time

import cv2
import numpy as np

from actors.estimator.vio import Vio, VioConfig
from actors.estimator.zupt import ZuptConfig
from actors.frames import body_from_camera
from actors.messages import CameraIntrinsics
from canopy.bench import BenchResult
from sim.orchard_gen import OrchardLayout, build_orchard
from sim.render import Renderer

BODY_FROM_CAMERA = body_from_camera()  # the forward mount the planner bench uses too


def _frames(n: int, intr: CameraIntrinsics):
    layout = OrchardLayout(rows=2, trees_per_row=3, tree_spacing_m=5.0, row_spacing_m=6.0)
    orchard = build_orchard(layout, seed=0)
    renderer = Renderer(orchard, seed=0)
    out = []
    for k in range(n):
        wb = np.eye(4)
        wb[:3, 3] = [0.1 * k, 3.0, 2.0]  # 1.5 m/s at 15 Hz down the row gap
        out.append(renderer.render_stereo(wb @ BODY_FROM_CAMERA, intr))
    return out


def run(quick: bool = False) -> BenchResult:
    n_imu = 2000 if quick else 8000
    n_frames = 8 if quick else 30
    # The synthetic IMU below is at rest while the frames move: no zero-velocity updates, or every frame
    # would be skipped as taken at rest and the update figure would measure nothing.
    vio = Vio(VioConfig(zupt=ZuptConfig(enabled=False)), initial_position_m=(0.0, 3.0, 2.0))
    g = np.array([0.0, 0.0, 9.81])
    for k in range(200):  # level at rest
        vio.add_imu(k * 2_500_000, g, np.zeros(3))
    t0 = time.perf_counter()
    for k in range(200, 200 + n_imu):
        vio.add_imu(k * 2_500_000, g + 0.01 * np.sin(k), np.full(3, 0.001))
    imu_us = (time.perf_counter() - t0) / n_imu * 1e6

    p = np.eye(15)
    phi = np.eye(15) + 0.001
    t0 = time.perf_counter()
    for _ in range(n_imu):
        p = phi @ p @ phi.T
        p *= 0.5
    raw_cov_us = (time.perf_counter() - t0) / n_imu * 1e6

    intr = CameraIntrinsics.from_fov(320, 240, 87.0)
    frames = _frames(n_frames, intr)
    stamp = vio.state.stamp_ns
    t0 = time.perf_counter()
    for k, (left, right) in enumerate(frames):
        vio.add_stereo(stamp + k * 66_666_667, left, right, intr, 0.095, BODY_FROM_CAMERA)
    update_ms = (time.perf_counter() - t0) / n_frames * 1e3

    pts = cv2.goodFeaturesToTrack(frames[0][0], 150, 0.01, 15).astype(np.float32)
    t0 = time.perf_counter()
    for (a, _), (b, _) in zip(frames[:-1], frames[1:]):
        cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(21, 21), maxLevel=3)
    klt_ms = (time.perf_counter() - t0) / max(n_frames - 1, 1) * 1e3

    figures = {
        "imu_step_us": imu_us,
        "raw_covariance_product_us": raw_cov_us,
        "image_update_ms": update_ms,
        "raw_klt_ms": klt_ms,
        "features_used_per_frame": vio.stats.features_used / max(vio.stats.frames, 1),
    }
    rows = [
        (
            "IMU propagation step (state + covariance)",
            f"{imu_us:.1f} us",
            f"{imu_us / raw_cov_us:.1f}x a bare 15x15 P' = F P F^T",
        ),
        (
            "stereo update (KLT, stereo match, MSCKF)",
            f"{update_ms:.1f} ms",
            f"{update_ms / klt_ms:.1f}x one pyramidal KLT pass",
        ),
        (
            "real-time budget at 400 Hz IMU + 15 Hz stereo",
            f"{(400 * imu_us / 1e6 + 15 * update_ms / 1e3):.2f} s per s",
            "< 1 is faster than real time",
        ),
    ]
    return BenchResult(figures, rows)
