"""The rigid motion about z that best lays an estimated trajectory onto the true one (scoring only).

Visual-inertial odometry is metric and sees gravity, so what it can drift in is a translation and a
heading: the fit is Umeyama's closed form without scale, with the rotation restricted to yaw. It is
fitted on the trajectory alone (positions at the estimate's stamps), never on the landmarks it will move.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from actors.messages import Odometry


@dataclass(frozen=True)
class YawAlignment:
    """x -> rotation @ x + translation_m, the rotation about world z by `yaw_rad`."""

    yaw_rad: float = 0.0
    translation_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        return xyz @ self.rotation.T + np.asarray(self.translation_m, dtype=np.float64)


def fit_yaw_alignment(src: np.ndarray, dst: np.ndarray) -> YawAlignment:
    """The yaw and translation minimising sum |R src_i + t - dst_i|^2 over paired points.

    With the centred points a, b the sum is smallest where R maximises sum b . R a, which for a rotation
    about z is at yaw = atan2(sum a_x b_y - a_y b_x, sum a_x b_x + a_y b_y); then t = mean(b) - R mean(a).
    One pair fixes only the translation; none, nothing.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"alignment: {len(src)} estimated positions against {len(dst)} true ones")
    if not len(src):
        return YawAlignment(0.0, np.zeros(3))
    sc, dc = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - sc, dst - dc
    s = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    c = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    yaw = float(np.arctan2(s, c)) if (s or c) else 0.0
    out = YawAlignment(yaw, np.zeros(3))
    return YawAlignment(yaw, dc - out.rotation @ sc)


def paired_positions(estimate: list[Odometry], truth: list[Odometry]) -> tuple[np.ndarray, np.ndarray]:
    """(estimated, true) positions at the estimate's stamps that lie within the truth's span; the truth
    is interpolated linearly between its stamps."""
    if not estimate or not truth:
        return np.zeros((0, 3)), np.zeros((0, 3))
    ts = np.array([o.stamp_ns for o in truth], dtype=np.int64)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    tp = np.array([np.asarray(truth[k].position_m, dtype=np.float64) for k in order]).reshape(-1, 3)
    es = np.array([o.stamp_ns for o in estimate], dtype=np.int64)
    ep = np.array([np.asarray(o.position_m, dtype=np.float64) for o in estimate]).reshape(-1, 3)
    inside = (es >= ts[0]) & (es <= ts[-1])
    es, ep = es[inside], ep[inside]
    t = (es - ts[0]).astype(np.float64)  # relative stamps keep float64 exact at nanoseconds
    tt = (ts - ts[0]).astype(np.float64)
    true = np.column_stack([np.interp(t, tt, tp[:, k]) for k in range(3)]).reshape(-1, 3)
    return ep, true


def ate_aligned_rmse_m(estimated: np.ndarray, true: np.ndarray) -> float | None:
    """RMS position error after the yaw-and-translation alignment of the estimate onto the truth."""
    estimated = np.asarray(estimated, dtype=np.float64).reshape(-1, 3)
    true = np.asarray(true, dtype=np.float64).reshape(-1, 3)
    if not len(estimated):
        return None
    moved = fit_yaw_alignment(estimated, true).apply(estimated)
    return float(np.sqrt(np.mean(np.sum((moved - true) ** 2, axis=1))))
