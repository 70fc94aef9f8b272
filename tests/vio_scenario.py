"""A smooth flight down a row gap with known motion: stereo frames and IMU samples for the VIO tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.frames import body_from_camera, quat_from_matrix
from actors.messages import CameraIntrinsics
from runtime import derive_rng
from sim.imu import ImuConfig, ImuModel, ImuNoise
from sim.orchard_gen import OrchardLayout, build_orchard
from sim.render import Renderer
from sim.truth import TrueState

BODY_FROM_CAMERA = body_from_camera((0.08, 0.0, 0.02))


def euler_matrix(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@dataclass
class Motion:
    """Start at rest for `rest_s`, then fly forward with gentle weaves (all smooth)."""

    start: np.ndarray
    speed_mps: float = 1.5
    rest_s: float = 1.0

    def _ramp(self, t):
        # a C2 ramp from 0 to 1 over 2 s after rest (smoothstep of degree 5)
        u = np.clip((t - self.rest_s) / 2.0, 0.0, 1.0)
        return u**3 * (10 - 15 * u + 6 * u * u)

    def pose(self, t):
        s = self._ramp(t)
        tt = max(t - self.rest_s, 0.0)
        u = min(tt / 2.0, 1.0)
        x = self.start[0] + self.speed_mps * (2.0 * (2.5 * u**4 - 3 * u**5 + u**6) + max(tt - 2.0, 0.0))
        y = self.start[1] + s * 0.3 * np.sin(0.6 * tt)
        z = self.start[2] + s * 0.2 * np.sin(0.9 * tt)
        rot = euler_matrix(
            s * 0.05 * np.sin(1.1 * tt), s * 0.04 * np.sin(0.7 * tt), s * 0.1 * np.sin(0.5 * tt)
        )
        return np.array([x, y, z]), rot

    def state(self, t, h=1e-4) -> TrueState:
        p0, r0 = self.pose(t - h)
        p1, r1 = self.pose(t)
        p2, r2 = self.pose(t + h)
        v = (p2 - p0) / (2 * h)
        a = (p2 - 2 * p1 + p0) / (h * h)
        dr = r1.T @ (r2 - r0) / (2 * h)
        w = np.array([dr[2, 1], dr[0, 2], dr[1, 0]])
        return TrueState(int(round(t * 1e9)), p1, quat_from_matrix(r1), v, a, w, np.zeros(3))


def make_flight(seed=0, duration_s=8.0, noise=True, image_hz=15.0, imu_hz=400.0, width=320, height=240):
    layout = OrchardLayout(rows=2, trees_per_row=5, tree_spacing_m=5.0, row_spacing_m=6.0)
    orchard = build_orchard(layout, seed)
    renderer = Renderer(orchard, seed=seed)
    motion = Motion(start=np.array([-1.0, 3.0, 2.0]))
    intr = CameraIntrinsics.from_fov(width, height, 87.0, 58.0)
    imu = ImuModel(
        ImuConfig(rate_hz=imu_hz, noise=ImuNoise() if noise else ImuNoise.ideal()), derive_rng(seed, "imu")
    )
    imu_t = np.arange(0.0, duration_s, 1.0 / imu_hz)
    imu_samples = [imu.sample(motion.state(t)) for t in imu_t]
    cam_t = np.arange(0.0, duration_s, 1.0 / image_hz)
    rng = derive_rng(seed, "stereo")
    frames, truth = [], []
    for t in cam_t:
        st = motion.state(t)
        p, r = motion.pose(t)
        wb = np.eye(4)
        wb[:3, :3], wb[:3, 3] = r, p
        left, right = renderer.render_stereo(wb @ BODY_FROM_CAMERA, intr, rng=rng if noise else None)
        frames.append((int(round(t * 1e9)), left, right))
        truth.append(st)
    return dict(orchard=orchard, intr=intr, imu=imu_samples, frames=frames, truth=truth, motion=motion)


def run_vio(flight, config=None):
    from actors.estimator.vio import Vio

    start = flight["truth"][0]
    vio = Vio(config, initial_position_m=start.position_m, initial_yaw_rad=0.0)
    imu = flight["imu"]
    i = 0
    estimates = []
    for stamp, left, right in flight["frames"]:
        while i < len(imu) and imu[i].stamp_ns <= stamp:
            vio.add_imu(imu[i].stamp_ns, imu[i].accel_mps2, imu[i].gyro_rps)
            i += 1
        vio.add_stereo(stamp, left, right, flight["intr"], 0.095, BODY_FROM_CAMERA)
        if vio.initialized:
            estimates.append((stamp, *vio.pose()))
    return vio, estimates
