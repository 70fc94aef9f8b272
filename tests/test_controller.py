"""The geometric controller: flatness mapping, and closed loop on a point mass with rate-driven attitude."""

from __future__ import annotations

import math

import numpy as np

from actors.controller.geometric import (
    ControllerConfig,
    GeometricController,
    Reference,
    hover_reference,
    reference_from_trajectory,
)
from actors.frames import quat_from_matrix, quat_to_matrix
from actors.messages import Trajectory
from actors.trajectory import min_jerk

G = 9.81


def test_hover_gives_weight_and_zero_rates():
    cfg = ControllerConfig(mass_kg=1.3)
    law = GeometricController(cfg)
    for yaw in (0.0, 1.0, -2.5):
        q = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
        thrust, rates = law.compute(hover_reference([1, 2, 3], yaw), [1, 2, 3], np.zeros(3), q)
        assert abs(thrust - 1.3 * G) < 1e-9
        np.testing.assert_allclose(rates, 0, atol=1e-12)


def test_flatness_thrust_and_rates_along_a_trajectory():
    """On the reference with the desired attitude, thrust is m |a + g| and the commanded rates equal the
    angular velocity of the desired attitude (finite differences of R_d along the trajectory)."""
    cfg = ControllerConfig()
    law = GeometricController(cfg)
    pr = min_jerk(np.zeros(3), [0.5, 0, 0], [0, 0, 0], [[3.0, 1.5, 0.5]], [2.0])
    h = 1e-5
    for t in np.linspace(0.2, 1.8, 7):

        def ref_at(tt):
            d = [pr.evaluate([[tt]], k)[0, :, 0] for k in range(4)]
            return Reference(d[0], d[1], d[2], d[3], 0.3)

        ref = ref_at(t)
        f = law.desired_thrust_vector(ref, ref.position_m, ref.velocity_mps)
        Rd = law.desired_attitude(f, 0.3)
        thrust, rates = law.compute(ref, ref.position_m, ref.velocity_mps, quat_from_matrix(Rd))
        acc = ref.acceleration_mps2 + [0, 0, G]
        assert abs(thrust - cfg.mass_kg * np.linalg.norm(acc)) < 1e-6

        def rd_at(tt):
            r = ref_at(tt)
            return law.desired_attitude(law.desired_thrust_vector(r, r.position_m, r.velocity_mps), 0.3)

        R1, R0 = rd_at(t + h), rd_at(t - h)
        W = Rd.T @ (R1 - R0) / (2 * h)  # the skew matrix of the body rates
        omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(rates[:2], omega[:2], atol=1e-4)


def _simulate(traj: Trajectory, p0, v0, yaw0, seconds, cfg=None, rate_tau_s=0.03):
    """A point mass pushed along its body z axis; the attitude follows a first-order lag of the body
    rates commanded (a stand-in for the flight controller's rate loop). 1 kHz physics, 100 Hz control."""
    cfg = cfg or ControllerConfig()
    law = GeometricController(cfg)
    dt = 1e-3
    p, v = np.array(p0, float), np.array(v0, float)
    R = np.array([[math.cos(yaw0), -math.sin(yaw0), 0], [math.sin(yaw0), math.cos(yaw0), 0], [0, 0, 1.0]])
    w = np.zeros(3)
    thrust, cmd = cfg.mass_kg * G, np.zeros(3)
    errors = []
    steps = int(seconds / dt)
    ctrl_every = int(round(1 / (cfg.rate_hz * dt)))
    for i in range(steps):
        t_ns = int(round(i * dt * 1e9))
        if i % ctrl_every == 0:
            ref = reference_from_trajectory(traj, t_ns)
            thrust, cmd = law.compute(ref, p, v, quat_from_matrix(R))
            errors.append(np.linalg.norm(ref.position_m - p))
        w += (cmd - w) * dt / rate_tau_s
        acc = R[:, 2] * thrust / cfg.mass_kg - [0, 0, G]
        p += v * dt + 0.5 * acc * dt**2
        v += acc * dt
        wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        R = R @ (np.eye(3) + wx * dt + 0.5 * wx @ wx * dt**2)
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
    return np.array(errors), p, R


def test_closed_loop_tracks_a_primitive():
    pr = min_jerk(np.zeros(3), np.zeros(3), np.zeros(3), [[4.0, 1.0, 0.8]], [3.0])
    traj = Trajectory(0, 0, (3.0,), pr.coeffs.copy(), yaw_rad=0.0)
    errors, p, _ = _simulate(traj, [0, 0, 0], [0, 0, 0], 0.0, 4.0)
    assert errors.max() < 0.1, errors.max()
    np.testing.assert_allclose(p, [4.0, 1.0, 0.8], atol=0.03)


def test_closed_loop_recovers_an_offset_and_turns_to_the_yaw():
    pr = min_jerk(np.zeros(3), np.zeros(3), np.zeros(3), [[2.0, 0.0, 0.0]], [2.5])
    traj = Trajectory(0, 0, (2.5,), pr.coeffs.copy(), yaw_rad=0.8)
    errors, p, R = _simulate(traj, [0.4, -0.3, 0.2], [0.3, 0, 0], -0.3, 5.0)
    assert errors[0] > 0.5
    assert errors[-50:].max() < 0.02
    assert abs(math.atan2(R[1, 0], R[0, 0]) - 0.8) < 0.02
    assert errors.max() < 0.8  # no overshoot beyond the initial error


def test_tilt_is_limited():
    cfg = ControllerConfig(max_tilt_rad=math.radians(20))
    law = GeometricController(cfg)
    ref = hover_reference([10.0, 0, 0], 0.0)  # far away: saturated feedback
    f = law.desired_thrust_vector(ref, np.zeros(3), np.zeros(3))
    tilt = math.acos(f[2] / np.linalg.norm(f))
    assert tilt <= math.radians(20) + 1e-9
    assert tilt > math.radians(19)


def test_quaternion_matrix_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = quat_from_matrix(R)
        assert abs(abs(q @ q2) - 1) < 1e-9
