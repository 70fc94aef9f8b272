"""The simulated IMU: gravity on the up axis, rates, noise densities and bias random walk."""

from __future__ import annotations

import numpy as np
import pytest

from actors.frames import quat_to_matrix
from runtime import derive_rng
from sim.imu import GRAVITY_MPS2, ImuConfig, ImuModel, ImuNoise, ideal_reading
from sim.truth import TrueState

RATE = 400.0
DT_NS = int(1e9 / RATE)


def _state(t_ns, q=(1.0, 0, 0, 0), acc=(0, 0, 0), w=(0, 0, 0), alpha=(0, 0, 0)):
    z = np.zeros(3)
    return TrueState(
        t_ns, z, np.asarray(q, float), z, np.asarray(acc, float), np.asarray(w, float), np.asarray(alpha)
    )


def test_stationary_imu_reads_plus_g_up_and_zero_rate_within_noise():
    imu = ImuModel(ImuConfig(), derive_rng(7, "imu"))
    samples = [imu.sample(_state(k * DT_NS)) for k in range(4000)]  # 10 s
    acc = np.array([s.accel_mps2 for s in samples])
    gyr = np.array([s.gyro_rps for s in samples])
    n = ImuNoise()
    sig_a = n.accel_noise_density * np.sqrt(RATE) / np.sqrt(len(acc)) + n.accel_bias_random_walk * np.sqrt(
        10.0
    )
    sig_g = n.gyro_noise_density * np.sqrt(RATE) / np.sqrt(len(gyr)) + n.gyro_bias_random_walk * np.sqrt(10.0)
    np.testing.assert_allclose(acc.mean(axis=0), [0.0, 0.0, GRAVITY_MPS2], atol=4 * sig_a)
    np.testing.assert_allclose(gyr.mean(axis=0), 0.0, atol=4 * sig_g)
    # the per-sample scatter is the white-noise density times sqrt(rate)
    assert acc.std(axis=0).mean() == pytest.approx(n.accel_noise_density * np.sqrt(RATE), rel=0.1)
    assert gyr.std(axis=0).mean() == pytest.approx(n.gyro_noise_density * np.sqrt(RATE), rel=0.1)


def test_tilted_and_accelerating_readings_by_hand():
    # rolled +90 degrees about body x: the body's +y (left) axis points up
    q_roll = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)
    f, _ = ideal_reading(_state(0, q=q_roll))
    np.testing.assert_allclose(f, [0.0, GRAVITY_MPS2, 0.0], atol=1e-12)
    # free fall reads zero; accelerating up at 1 g reads 2 g
    np.testing.assert_allclose(ideal_reading(_state(0, acc=(0, 0, -GRAVITY_MPS2)))[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(
        ideal_reading(_state(0, acc=(0, 0, GRAVITY_MPS2)))[0], [0, 0, 2 * GRAVITY_MPS2]
    )
    # yawed 90 degrees left, accelerating along world +x: the body sees it on its -y (right) axis
    q_yaw = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))
    f, w = ideal_reading(_state(0, q=q_yaw, acc=(2.0, 0, 0), w=(0, 0, 0.5)))
    np.testing.assert_allclose(f, [0.0, -2.0, GRAVITY_MPS2], atol=1e-12)
    np.testing.assert_allclose(w, [0, 0, 0.5])


def test_lever_arm_adds_centripetal_acceleration():
    # spinning at 2 rad/s about z, an IMU 0.1 m forward feels omega^2 r towards the axis
    f, _ = ideal_reading(_state(0, w=(0, 0, 2.0)), lever_arm_m=(0.1, 0.0, 0.0))
    np.testing.assert_allclose(f, [-0.4, 0.0, GRAVITY_MPS2], atol=1e-12)
    f, _ = ideal_reading(_state(0, alpha=(0, 0, 3.0)), lever_arm_m=(0.1, 0.0, 0.0))
    np.testing.assert_allclose(f, [0.0, 0.3, GRAVITY_MPS2], atol=1e-12)


def test_quaternion_matrix_is_a_rotation():
    q = np.array([0.3, -0.2, 0.5, 0.7])
    r = quat_to_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_bias_random_walk_variance_grows_linearly_with_time():
    k_a, k_g = 4.0e-4, 4.8e-5
    noise = ImuNoise(0.0, k_a, 0.0, k_g)
    stamps = np.arange(1, 1601) * DT_NS  # 4 s
    ends1, ends4 = [], []
    for s in range(300):
        imu = ImuModel(ImuConfig(noise=noise), derive_rng(s, "imu"))
        imu.sample(_state(0))
        a, g = imu.simulate(stamps, np.zeros((1600, 3)), np.zeros((1600, 3)))
        ends1.append(np.concatenate([a[399], g[399] * k_a / k_g]))
        ends4.append(np.concatenate([a[-1], g[-1] * k_a / k_g]))
    v1, v4 = np.var(ends1, axis=0).mean(), np.var(ends4, axis=0).mean()
    assert v1 == pytest.approx(k_a**2 * 1.0, rel=0.15)
    assert v4 == pytest.approx(k_a**2 * 4.0, rel=0.15)


def test_allan_deviation_of_white_noise_is_the_density():
    n_density = 2.0e-3
    imu = ImuModel(ImuConfig(noise=ImuNoise(n_density, 0.0, 0.0, 0.0)), derive_rng(1, "imu"))
    t = 400 * 200  # 200 s
    a, _ = imu.simulate(np.arange(t) * DT_NS, np.zeros((t, 3)), np.zeros((t, 3)))
    for tau_s in (0.1, 1.0):
        m = int(tau_s * RATE)
        means = a[: (t // m) * m].reshape(-1, m, 3).mean(axis=1)
        adev = np.sqrt(0.5 * np.mean(np.diff(means, axis=0) ** 2))
        assert adev == pytest.approx(n_density / np.sqrt(tau_s), rel=0.1)


def test_deterministic_per_seed_and_loop_equals_batch():
    def run(seed):
        imu = ImuModel(ImuConfig(), derive_rng(seed, "imu"))
        return np.array([imu.sample(_state(k * DT_NS)).accel_mps2 for k in range(200)])

    assert np.array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))
    batch = ImuModel(ImuConfig(), derive_rng(3, "imu"))
    f = np.tile([0.0, 0.0, GRAVITY_MPS2], (200, 1))
    a, _ = batch.simulate(np.arange(200) * DT_NS, f, np.zeros((200, 3)))
    np.testing.assert_allclose(a, run(3), rtol=0, atol=1e-12)


def test_saturation():
    imu = ImuModel(ImuConfig(noise=ImuNoise.ideal()))
    s = imu.sample(_state(0, acc=(1000.0, 0, 0), w=(100.0, 0, 0)))
    assert s.accel_mps2[0] == pytest.approx(16 * GRAVITY_MPS2)
    assert s.gyro_rps[0] == pytest.approx(np.radians(2000.0))
