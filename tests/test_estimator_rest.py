"""The filter at rest: no corners from sensor noise, zero-velocity updates on the ground and only there,
and the stationary start that made seed 9 of the CI flight diverge (a textureless view from the ground,
then one stray feature track at takeoff that the grown covariance let through)."""

import cv2
import numpy as np
from vio_scenario import BODY_FROM_CAMERA, Motion, euler_matrix

from actors.estimator.features import FrameFeatures, StereoTracker
from actors.estimator.vio import Vio, VioConfig
from actors.estimator.zupt import ZuptConfig
from actors.frames import quat_from_matrix
from actors.messages import CameraIntrinsics
from runtime import derive_rng
from sim.imu import ImuConfig, ImuModel, ImuNoise
from sim.truth import TrueState

INTR = CameraIntrinsics.from_fov(320, 240, 87.0, 58.0)
BASELINE_M = 0.095


def _noisy(image: np.ndarray, rng) -> np.ndarray:
    """The renderer's camera: a little blur, then read and shot noise of about 3 grey levels."""
    x = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 0.6)
    return np.clip(np.rint(x + rng.normal(0.0, 3.0, x.shape)), 0, 255).astype(np.uint8)


def test_tracker_takes_no_corners_from_sensor_noise():
    """The view from the ground: bare soil below a dark band, nothing but noise to track."""
    rng = derive_rng(0, "noise")
    flat = np.full((240, 320), 110.0)
    flat[:120] = 60.0
    textured = cv2.resize(rng.uniform(30, 220, (30, 40)), (320, 240), interpolation=cv2.INTER_NEAREST)
    tracker = StereoTracker()
    for _ in range(3):
        feats = tracker.process(_noisy(flat, rng), _noisy(flat, rng))
        assert len(feats.ids) == 0
    feats = StereoTracker().process(_noisy(textured, rng), _noisy(textured, rng))
    assert len(feats.ids) >= 100  # the floor does not starve a textured view


def imu_samples(motion, duration_s, seed=0, rate_hz=400.0, noise=None):
    imu = ImuModel(ImuConfig(rate_hz=rate_hz, noise=noise or ImuNoise()), derive_rng(seed, "imu"))
    return imu, [imu.sample(motion.state(t)) for t in np.arange(0.0, duration_s, 1.0 / rate_hz)]


def _run(vio, imu, frames):
    """Feed IMU samples and frames (stamp, FrameFeatures) in time order; the stats of every frame."""
    i, stats = 0, []
    for stamp, feats in frames:
        while i < len(imu) and imu[i].stamp_ns <= stamp:
            vio.add_imu(imu[i].stamp_ns, imu[i].accel_mps2, imu[i].gyro_rps)
            i += 1
        if vio.initialized:
            stats.append(vio.add_features(stamp, feats, INTR, BASELINE_M, BODY_FROM_CAMERA))
    return stats


def _empty() -> FrameFeatures:
    return FrameFeatures(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))


class Climb:
    """At rest, then straight up as the takeoff began in that flight: z = c (t - rest_s)^3."""

    def __init__(self, start, rest_s: float, c: float = 0.064) -> None:
        self.start, self.rest_s, self.c = np.asarray(start, float), rest_s, c

    def state(self, t: float) -> TrueState:
        tau = max(t - self.rest_s, 0.0)
        p = self.start + [0.0, 0.0, self.c * tau**3]
        v, a = np.array([0.0, 0.0, 3 * self.c * tau**2]), np.array([0.0, 0.0, 6 * self.c * tau])
        return TrueState(int(round(t * 1e9)), p, np.array([1.0, 0, 0, 0]), v, a, np.zeros(3), np.zeros(3))


def stray_track_start(config: VioConfig | None = None):
    """Seed 9's first 2.8 s, as flown: at rest until 2.05 s with nothing in view, then the climb;
    at 2.6 s a two-frame track of a noise corner (the very pixels of that flight) that claims 4 px of
    image motion the vehicle did not make."""
    motion = Climb(np.array([-3.48, 2.94, 0.0]), rest_s=2.05)
    _, imu = imu_samples(motion, 2.9, seed=9)
    stray = {
        2.6: ([79.0, 122.0], [np.nan, np.nan]),
        2.6 + 1 / 15: ([75.11, 122.74], [73.55, 122.72]),
    }
    frames = []
    for t in np.arange(0.0, 2.85, 1 / 15):
        hit = next((v for k, v in stray.items() if abs(k - t) < 1e-3), None)
        feats = (
            _empty() if hit is None else FrameFeatures(np.array([7]), np.array([hit[0]]), np.array([hit[1]]))
        )
        frames.append((int(round(t * 1e9)), feats))
    vio = Vio(config, initial_position_m=motion.start)
    stats = _run(vio, imu, frames)
    truth = motion.state(vio.state.stamp_ns * 1e-9)
    return vio, stats, truth


def test_a_stray_track_at_takeoff_cannot_move_the_state_after_a_stationary_start():
    """At rest the updates keep the covariance small: the track scrapes through its gate (it claims
    barely 3 pixel sigmas) but cannot move a state the filter is sure of."""
    vio, stats, truth = stray_track_start()
    assert sum(s.features_used + s.features_rejected for s in stats) == 1
    assert np.linalg.norm(vio.state.position - truth.position_m) < 0.01
    assert np.linalg.norm(vio.state.velocity - truth.velocity_mps) < 0.01
    assert vio.stats.zupt_updates >= 6  # 0.5 s to level, then at rest until 2.05 s in 0.2 s windows


def test_without_zero_velocity_updates_the_stray_track_gets_in():
    """The same start without ZUPT: the covariance grew on the ground, the gate opens (the failure)."""
    vio, stats, truth = stray_track_start(VioConfig(zupt=ZuptConfig(enabled=False)))
    assert sum(s.features_used for s in stats) == 1
    assert np.linalg.norm(vio.state.position - truth.position_m) > 0.1  # 0.3 m in one frame, as flown
    assert np.linalg.norm(vio.state.velocity - truth.velocity_mps) > 0.1


def test_zero_velocity_updates_hold_a_vehicle_at_rest():
    """20 s on the ground with turn-on biases: velocity stays ~0, position within a centimetre, and the
    gyro bias estimate converges to the IMU's true bias."""
    start = np.array([1.0, 2.0, 0.0])
    motion = Motion(start=start, rest_s=100.0)
    noise = ImuNoise(accel_bias_init_sigma_mps2=0.05, gyro_bias_init_sigma_rps=0.002)
    model, imu = imu_samples(motion, 20.0, seed=3, noise=noise)
    frames = [(int(round(t * 1e9)), _empty()) for t in np.arange(0.0, 20.0, 1 / 15)]
    vio = Vio(initial_position_m=start)
    _run(vio, imu, frames)
    assert np.linalg.norm(vio.state.velocity) < 0.005
    assert np.linalg.norm(vio.state.position - start) < 0.01
    assert np.linalg.norm(vio.state.gyro_bias - model.gyro_bias) < 3e-4
    assert vio.stats.zupt_updates > 0.9 * (19.5 / 0.2)
    assert vio.stats.frames_at_rest > 0.9 * vio.stats.frames
    # the same 20 s without them drifts (the reference this is measured against)
    free = Vio(VioConfig(zupt=ZuptConfig(enabled=False)), initial_position_m=start)
    _run(free, imu, frames)
    assert np.linalg.norm(free.state.position - start) > 0.1


class Hover:
    """Position hold: the few-centimetre, sub-degree wander of a controller holding a point."""

    def __init__(self, centre, still_s: float = 0.0):
        self.centre, self.still_s = np.asarray(centre, float), still_s

    def state(self, t: float) -> TrueState:
        def motion(tt):
            tt = max(tt - self.still_s, 0.0) + 1.0  # the wander is under way when the still part ends
            p = self.centre + 0.02 * np.array([np.sin(0.7 * tt), np.sin(1.1 * tt + 1), np.sin(1.7 * tt + 2)])
            ang = 0.005 * np.array([np.sin(2.3 * tt), np.sin(1.9 * tt + 0.5), np.sin(0.9 * tt)])
            return p, ang

        h = 1e-4
        (p0, a0), (p1, a1), (p2, a2) = motion(t - h), motion(t), motion(t + h)
        return TrueState(
            int(round(t * 1e9)),
            p1,
            quat_from_matrix(euler_matrix(*a1)),
            (p2 - p0) / (2 * h),
            (p2 - 2 * p1 + p0) / (h * h),
            (a2 - a0) / (2 * h),  # small angles: the body rate is the rate of the Euler angles
            np.zeros(3),
        )


def test_zero_velocity_updates_do_not_fire_in_a_hover():
    """The filter levels on a still first second (as it does on the ground), then the vehicle holds
    a point: no zero-velocity update after that second."""
    hover = Hover([0.0, 3.0, 2.0], still_s=1.0)
    model = ImuModel(ImuConfig(), derive_rng(4, "imu"))
    imu = [model.sample(hover.state(t)) for t in np.arange(0.0, 10.0, 1 / 400)]
    frames = [(int(round(t * 1e9)), _empty()) for t in np.arange(0.0, 10.0, 1 / 15)]
    vio = Vio(initial_position_m=hover.centre)
    _run(vio, imu, [f for f in frames if f[0] <= 1e9])
    at_start = vio.stats.zupt_updates
    assert at_start >= 1  # the still second is rest
    _run(vio, [s for s in imu if s.stamp_ns > vio.state.stamp_ns], [f for f in frames if f[0] > 1e9])
    assert vio.stats.zupt_updates == at_start
