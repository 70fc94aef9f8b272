"""Stereo-inertial odometry: IMU propagation at its own rate, an MSCKF update per stereo frame, and
zero-velocity updates while the IMU says the vehicle is at rest.

Starts at rest: roll, pitch and the gyro bias come from the first `init_s` of IMU samples; position
and yaw from the takeoff pose the mission gives (a real flight knows where it took off). At rest no
frame is cloned (as OpenVINS does): identical poses add nothing but parallax-free tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.estimator.features import FrameFeatures, StereoTracker, TrackerConfig
from actors.estimator.imu_state import GRAVITY, IMU_DIM, FilterState, ImuNoiseModel
from actors.estimator.msckf import Observation, StereoRig, UpdateStats, msckf_update
from actors.estimator.zupt import RestDetector, ZuptConfig, zupt_update
from actors.frames import quat_from_matrix
from actors.messages import CameraIntrinsics
from runtime.config_schema import setting


@dataclass(frozen=True)
class VioConfig:
    """The filter's parameters: the vehicle file's `[estimator.vio]` table and its nested tables."""

    max_clones: int = setting(11, "camera poses kept in the sliding window", ge=1)
    pixel_sigma: float = setting(1.0, "feature measurement noise", unit="pixels", gt=0)
    chi2_prob: float = setting(0.95, "chi-square gate of a feature track's update", gt=0, lt=1)
    init_s: float = setting(0.5, "stationary IMU time used to level the filter", unit="s", gt=0)
    initial_position_sigma_m: float = setting(0.01, "initial position sigma", unit="m", ge=0)
    initial_yaw_sigma_rad: float = setting(0.01, "initial yaw sigma", unit="rad", ge=0)
    initial_tilt_sigma_rad: float = setting(0.01, "initial roll and pitch sigma", unit="rad", ge=0)
    initial_velocity_sigma_mps: float = setting(0.02, "initial velocity sigma", unit="m/s", ge=0)
    initial_gyro_bias_sigma_rps: float = setting(0.002, "initial gyro bias sigma", unit="rad/s", ge=0)
    initial_accel_bias_sigma_mps2: float = setting(
        0.05, "initial accelerometer bias sigma", unit="m/s^2", ge=0
    )
    noise: ImuNoiseModel = setting(default_factory=ImuNoiseModel, doc="the IMU's noise densities")
    tracker: TrackerConfig = setting(default_factory=TrackerConfig, doc="the stereo feature tracker")
    zupt: ZuptConfig = setting(default_factory=ZuptConfig, doc="zero-velocity updates at rest")


@dataclass
class VioStats:
    imu_steps: int = 0
    frames: int = 0
    features_used: int = 0
    features_rejected: int = 0
    update_rows: int = 0
    zupt_updates: int = 0
    frames_at_rest: int = 0


def _level(mean_accel: np.ndarray, yaw: float) -> np.ndarray:
    """world_from_body (Z-Y-X) with roll and pitch from the specific force at rest, and the given yaw.

    At rest the IMU measures R^T (0, 0, g) = g (-sin p, sin r cos p, cos r cos p).
    """
    f = mean_accel / np.linalg.norm(mean_accel)
    roll = np.arctan2(f[1], f[2])
    pitch = np.arctan2(-f[0], np.hypot(f[1], f[2]))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    r_tilt = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]) @ r_tilt


class Vio:
    def __init__(
        self,
        config: VioConfig | None = None,
        initial_position_m=(0.0, 0.0, 0.0),
        initial_yaw_rad: float = 0.0,
    ) -> None:
        self.config = config or VioConfig()
        self.initial_position = np.asarray(initial_position_m, dtype=float)
        self.initial_yaw = float(initial_yaw_rad)
        self.state: FilterState | None = None
        self.tracker = StereoTracker(self.config.tracker)
        self.stats = VioStats()
        self._init_samples: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._last_imu: tuple[np.ndarray, np.ndarray] | None = None
        self._tracks: dict[int, list[Observation]] = {}
        self._rest = RestDetector(self.config.zupt)
        self.at_rest = False  # the last finished IMU window passed the rest test

    @property
    def initialized(self) -> bool:
        return self.state is not None

    # -- IMU ----------------------------------------------------------------------------------
    def _initialize(self) -> None:
        stamps = [s for s, _, _ in self._init_samples]
        acc = np.mean([a for _, a, _ in self._init_samples], axis=0)
        gyro = np.mean([g for _, _, g in self._init_samples], axis=0)
        rot = _level(acc, self.initial_yaw)
        c = self.config
        cov = np.zeros((IMU_DIM, IMU_DIM))
        cov[0:2, 0:2] = np.eye(2) * c.initial_tilt_sigma_rad**2
        cov[2, 2] = c.initial_yaw_sigma_rad**2
        cov[3:6, 3:6] = np.eye(3) * c.initial_velocity_sigma_mps**2
        cov[6:9, 6:9] = np.eye(3) * c.initial_position_sigma_m**2
        cov[9:12, 9:12] = np.eye(3) * c.initial_gyro_bias_sigma_rps**2
        cov[12:15, 12:15] = np.eye(3) * c.initial_accel_bias_sigma_mps2**2
        # The measured specific force at rest is R^T (-g) + b_a: attribute its residual to the bias.
        accel_bias = acc - rot.T @ (-GRAVITY)
        self.state = FilterState(
            stamps[-1], rot, np.zeros(3), self.initial_position.copy(), gyro, accel_bias, cov
        )

    def add_imu(self, stamp_ns: int, accel: np.ndarray, gyro: np.ndarray) -> None:
        accel, gyro = np.asarray(accel, float), np.asarray(gyro, float)
        if self.state is None:
            self._init_samples.append((stamp_ns, accel, gyro))
            if (stamp_ns - self._init_samples[0][0]) * 1e-9 >= self.config.init_s:
                self._initialize()
            self._last_imu = (accel, gyro)
            return
        dt = (stamp_ns - self.state.stamp_ns) * 1e-9
        if dt > 0:
            a0, g0 = self._last_imu if self._last_imu is not None else (accel, gyro)
            self.state.propagate(0.5 * (a0 + accel), 0.5 * (g0 + gyro), dt, self.config.noise)
            self.state.stamp_ns = stamp_ns
            self.stats.imu_steps += 1
        self._last_imu = (accel, gyro)
        if self.config.zupt.enabled:
            window = self._rest.add(stamp_ns, accel, gyro)
            if window is not None:
                noise = self.config.noise
                self.at_rest = self._rest.at_rest(window, self.state, noise) and zupt_update(
                    self.state, window, noise, self.config.zupt
                )
                self.stats.zupt_updates += self.at_rest

    # -- stereo -------------------------------------------------------------------------------
    def add_stereo(
        self,
        stamp_ns: int,
        left: np.ndarray,
        right: np.ndarray | None,
        intrinsics: CameraIntrinsics,
        baseline_m: float,
        body_from_camera: np.ndarray,
    ) -> UpdateStats | None:
        """Track features in a stereo pair and update; None until the filter is initialised."""
        if self.state is None:
            return None
        feats = self.tracker.process(left, right)
        return self.add_features(stamp_ns, feats, intrinsics, baseline_m, body_from_camera)

    def add_features(
        self,
        stamp_ns: int,
        feats: FrameFeatures,
        intrinsics: CameraIntrinsics,
        baseline_m: float,
        body_from_camera: np.ndarray,
    ) -> UpdateStats | None:
        """The update from one frame's feature observations (pixels; right NaN where unmatched)."""
        st = self.state
        if st is None:
            return None
        dt = (stamp_ns - st.stamp_ns) * 1e-9
        if dt > 0 and self._last_imu is not None:  # hold the last reading up to the frame's stamp
            st.propagate(self._last_imu[0], self._last_imu[1], dt, self.config.noise)
            st.stamp_ns = stamp_ns
        if self.at_rest:
            self.stats.frames += 1
            self.stats.frames_at_rest += 1
            return UpdateStats()
        st.augment()
        clone_stamp = st.clones[-1].stamp_ns
        k_inv = np.linalg.inv(intrinsics.matrix())
        left_n = (np.c_[feats.left_px, np.ones(len(feats.ids))] @ k_inv.T)[:, :2]
        right_n = (np.c_[feats.right_px, np.ones(len(feats.ids))] @ k_inv.T)[:, :2]
        seen = set()
        for fid, ln, rn in zip(feats.ids.tolist(), left_n, right_n):
            seen.add(fid)
            obs = Observation(clone_stamp, ln, None if np.isnan(rn).any() else rn)
            self._tracks.setdefault(fid, []).append(obs)
        # Tracks that ended are used now; so are tracks reaching into the clone about to leave.
        ready = [fid for fid in self._tracks if fid not in seen]
        oldest = st.clones[0].stamp_ns if len(st.clones) > self.config.max_clones else None
        if oldest is not None:
            ready += [
                f for f in seen if self._tracks[f][0].clone_stamp_ns == oldest and len(self._tracks[f]) >= 3
            ]
        rig = StereoRig(np.asarray(body_from_camera, float), float(baseline_m))
        sigma = self.config.pixel_sigma / intrinsics.fx
        used = [self._tracks.pop(f) for f in ready]
        stats = msckf_update(st, [t for t in used if len(t) >= 2], rig, sigma, self.config.chi2_prob)
        if oldest is not None:
            st.marginalize(0)
            for fid in list(self._tracks):
                obs = [o for o in self._tracks[fid] if o.clone_stamp_ns != oldest]
                if obs:
                    self._tracks[fid] = obs
                else:
                    del self._tracks[fid]
        self.stats.frames += 1
        self.stats.features_used += stats.features_used
        self.stats.features_rejected += stats.features_rejected
        self.stats.update_rows += stats.rows
        return stats

    # -- output ---------------------------------------------------------------------------------
    def pose(self):
        """(position, quaternion wxyz, velocity, body rate, 9x9 covariance of p, v, attitude)."""
        st = self.state
        gyro = self._last_imu[1] if self._last_imu is not None else np.zeros(3)
        idx = np.r_[6:9, 3:6, 0:3]
        cov = st.cov[np.ix_(idx, idx)]
        return st.position.copy(), quat_from_matrix(st.rotation), st.velocity.copy(), gyro - st.gyro_bias, cov
