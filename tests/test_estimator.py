"""The stereo-inertial filter against known answers: exact IMU integration, analytic Jacobians
against finite differences, perfect features giving the true trajectory, and a rendered flight."""

import numpy as np
import pytest
from msckf_reference import feature_jacobian
from msckf_reference import views as reference_views
from vio_scenario import BODY_FROM_CAMERA, Motion

from actors.estimator.features import FrameFeatures
from actors.estimator.imu_state import FilterState
from actors.estimator.msckf import Observation, StereoRig, triangulate, views
from actors.estimator.so3 import exp_so3
from actors.estimator.vio import Vio, VioConfig
from actors.estimator.zupt import ZuptConfig
from actors.frames import quat_from_matrix, quat_to_matrix
from actors.messages import CameraIntrinsics
from runtime import derive_rng
from sim.imu import ImuConfig, ImuModel, ImuNoise

INTR = CameraIntrinsics.from_fov(320, 240, 87.0, 58.0)


def imu_stream(motion, duration_s, noise=False, rate_hz=400.0):
    imu = ImuModel(
        ImuConfig(rate_hz=rate_hz, noise=ImuNoise() if noise else ImuNoise.ideal()), derive_rng(1, "imu")
    )
    return [imu.sample(motion.state(t)) for t in np.arange(0.0, duration_s, 1.0 / rate_hz)]


def test_imu_propagation_follows_the_true_motion():
    motion = Motion(start=np.array([0.0, 0.0, 2.0]))
    # propagation alone: no zero-velocity updates (the ideal IMU's slow start of motion looks like rest)
    vio = Vio(VioConfig(zupt=ZuptConfig(enabled=False)), initial_position_m=motion.start)
    for s in imu_stream(motion, 6.0):
        vio.add_imu(s.stamp_ns, s.accel_mps2, s.gyro_rps)
    truth = motion.state(vio.state.stamp_ns * 1e-9)
    assert np.linalg.norm(vio.state.position - truth.position_m) < 2e-3
    assert np.linalg.norm(vio.state.velocity - truth.velocity_mps) < 2e-3
    assert np.allclose(vio.state.rotation, quat_to_matrix(truth.orientation_wxyz), atol=1e-4)


def test_initial_levelling_recovers_roll_and_pitch():
    vio = Vio(initial_yaw_rad=0.3)
    r_true = exp_so3(np.array([0.05, -0.08, 0.3]))
    for k in range(300):
        vio.add_imu(k * 2_500_000, r_true.T @ np.array([0.0, 0.0, 9.81]), np.zeros(3))
    assert vio.initialized
    up_true, up_est = r_true[2], vio.state.rotation[2]
    assert np.linalg.norm(up_true - up_est) < 1e-9
    assert np.allclose(vio.state.accel_bias, 0.0, atol=1e-9)


def _state_with_clones(rng):
    st = FilterState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.eye(15) * 1e-4)
    for k in range(4):
        st.rotation = exp_so3(rng.normal(0, 0.1, 3))
        st.position = np.array([0.5 * k, rng.normal(0, 0.1), 2.0])
        st.stamp_ns = k
        st.augment()
    return st


def test_feature_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    st = _state_with_clones(rng)
    rig = StereoRig(BODY_FROM_CAMERA, 0.095)
    point = np.array([6.0, 0.4, 2.3])
    obs = []
    for c in st.clones:
        wc = np.eye(4)
        wc[:3, :3], wc[:3, 3] = c.rotation, c.position
        cw = np.linalg.inv(wc @ BODY_FROM_CAMERA)
        pc = cw[:3, :3] @ point + cw[:3, 3]
        obs.append(Observation(c.stamp_ns, pc[:2] / pc[2] + 0.001, (pc[:2] - [0.095, 0]) / pc[2]))
    rows = reference_views(st, obs, rig)
    r0, hx, hf = feature_jacobian(st, rows, point, rig)
    eps = 1e-6
    for col in range(st.cov.shape[0]):
        if col < 15:
            continue
        dx = np.zeros(st.cov.shape[0])
        dx[col] = eps
        saved = [(c.rotation.copy(), c.position.copy()) for c in st.clones]
        st.correct(dx)
        r1, _, _ = feature_jacobian(st, reference_views(st, obs, rig), point, rig)
        for c, (rot, pos) in zip(st.clones, saved):
            c.rotation, c.position = rot, pos
        # residual = z - h(x): its derivative is -H
        assert np.allclose(-(r1 - r0) / eps, hx[:, col], atol=1e-4), col
    for axis in range(3):
        d = np.zeros(3)
        d[axis] = eps
        r1, _, _ = feature_jacobian(st, rows, point + d, rig)
        assert np.allclose(-(r1 - r0) / eps, hf[:, axis], atol=1e-4)


def test_triangulation_recovers_a_point_from_noise_free_views():
    rng = np.random.default_rng(4)
    st = _state_with_clones(rng)
    rig = StereoRig(BODY_FROM_CAMERA, 0.095)
    point = np.array([5.0, -0.7, 1.4])
    obs = []
    for c in st.clones:
        wc = np.eye(4)
        wc[:3, :3], wc[:3, 3] = c.rotation, c.position
        cw = np.linalg.inv(wc @ BODY_FROM_CAMERA)
        pc = cw[:3, :3] @ point + cw[:3, 3]
        obs.append(Observation(c.stamp_ns, pc[:2] / pc[2], None))
    points, ok = triangulate(views(st, [obs], rig))
    assert ok[0] and np.allclose(points[0], point, atol=1e-6)


def synthetic_run(noise_px, duration_s=8.0, seed=0):
    """The filter fed exact projections of random landmarks (plus pixel noise) along a known flight."""
    motion = Motion(start=np.array([-1.0, 3.0, 2.0]))
    imu = imu_stream(motion, duration_s, noise=True)
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-2, 25, 4000), rng.uniform(0, 6, 4000), rng.uniform(0, 5, 4000)]
    k = INTR.matrix()
    vio = Vio(initial_position_m=motion.start)
    i, errors, travelled, last = 0, [], 0.0, motion.start
    for t in np.arange(0.0, duration_s, 1 / 15):
        stamp = int(round(t * 1e9))
        while i < len(imu) and imu[i].stamp_ns <= stamp:
            vio.add_imu(imu[i].stamp_ns, imu[i].accel_mps2, imu[i].gyro_rps)
            i += 1
        p, r = motion.pose(t)
        wb = np.eye(4)
        wb[:3, :3], wb[:3, 3] = r, p
        cw = np.linalg.inv(wb @ BODY_FROM_CAMERA)
        pc = pts @ cw[:3, :3].T + cw[:3, 3]
        uv = pc[:, :2] / pc[:, 2:3] @ k[:2, :2].T + k[:2, 2]
        pr = pc - [0.095, 0, 0]
        uvr = pr[:, :2] / pr[:, 2:3] @ k[:2, :2].T + k[:2, 2]
        ok = (
            (pc[:, 2] > 0.5)
            & (pc[:, 2] < 15)
            & (uv[:, 0] > 0)
            & (uv[:, 0] < 320)
            & (uv[:, 1] > 0)
            & (uv[:, 1] < 240)
        )
        ids = np.flatnonzero(ok)[:120]
        feats = FrameFeatures(
            ids,
            uv[ids] + rng.normal(0, noise_px, (len(ids), 2)),
            uvr[ids] + rng.normal(0, noise_px, (len(ids), 2)),
        )
        if vio.initialized:
            vio.add_features(stamp, feats, INTR, 0.095, BODY_FROM_CAMERA)
            errors.append(np.linalg.norm(vio.state.position - p))
            travelled += np.linalg.norm(p - last)
            last = p
    return np.sqrt(np.mean(np.square(errors))), travelled, vio


def test_perfect_features_give_the_true_trajectory():
    ate, dist, vio = synthetic_run(noise_px=0.0)
    assert dist > 8.0 and ate < 0.002 * dist
    assert vio.stats.features_used > 200


def test_noisy_features_stay_within_half_a_percent():
    ate, dist, vio = synthetic_run(noise_px=0.5)
    assert ate < 0.005 * dist
    cov = vio.state.cov[6:9, 6:9]
    assert np.all(np.linalg.eigvalsh(cov) > 0)  # still a valid covariance


@pytest.mark.slow
def test_rendered_flight_down_a_row_gap():
    """Real rendering, real KLT: under 1.5 % of the distance on a short flight."""
    from vio_scenario import make_flight, run_vio

    flight = make_flight(seed=2, duration_s=3.5, noise=True)
    vio, est = run_vio(flight)
    truth = {s.stamp_ns: s for s in flight["truth"]}
    err = np.array([np.linalg.norm(e[1] - truth[e[0]].position_m) for e in est])
    pos = np.array([s.position_m for s in flight["truth"]])
    dist = np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()
    assert np.sqrt(np.mean(err**2)) < 0.015 * dist
    assert quat_from_matrix(vio.state.rotation)[0] > 0.99
