"""The estimator's batched routines against plain references: the MSCKF steps against the per-feature
loops of `msckf_reference`, batched IMU propagation against one full-covariance step at a time, and the
exponential map against scipy's rotations."""

import copy

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from msckf_reference import feature_jacobian as ref_jacobian
from msckf_reference import gated_features
from msckf_reference import nullspace_project as ref_nullspace
from msckf_reference import triangulate as ref_triangulate
from msckf_reference import views as ref_views
from scipy.spatial.transform import Rotation
from vio_scenario import BODY_FROM_CAMERA

from actors.estimator.imu_state import GRAVITY, IMU_DIM, MAX_WAITING_STEPS, FilterState, ImuNoiseModel
from actors.estimator.msckf import (
    Observation,
    StereoRig,
    feature_jacobians,
    msckf_update,
    nullspace_project,
    triangulate,
    views,
)
from actors.estimator.so3 import exp_so3, skew
from actors.estimator.vio import Vio, VioConfig
from actors.estimator.zupt import ZuptConfig

RIG = StereoRig(BODY_FROM_CAMERA, 0.095)


def _state(rng, n_clones=6):
    p0 = np.diag(rng.uniform(1e-5, 1e-3, IMU_DIM))
    s = FilterState(0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), p0)
    for k in range(n_clones):
        s.rotation = exp_so3(rng.normal(0, 0.1, 3))
        s.position = np.array([0.3 * k, rng.normal(0, 0.1), 2.0 + rng.normal(0, 0.05)])
        s.stamp_ns = k
        s.augment()
        s.cov = s.cov + np.diag(rng.uniform(0, 1e-4, s.cov.shape[0]))  # decorrelate the clones a little
    return s


def _tracks(rng, s, n_tracks, pixel_noise=0.002):
    """Tracks of random points over random runs of clones, with and without right matches, and a few
    degenerate ones (one view, points behind the cameras, observations of clones already gone)."""
    tracks = []
    for t in range(n_tracks):
        point = np.array([rng.uniform(3, 12), rng.uniform(-2, 2), rng.uniform(0.5, 3.5)])
        if t % 7 == 3:
            point = np.array([-8.0, 0.0, 2.0])  # behind every camera
        first = int(rng.integers(0, len(s.clones)))
        last = int(rng.integers(first, len(s.clones)))
        obs = []
        for k in range(first, last + 1):
            c = s.clones[k]
            wc = np.eye(4)
            wc[:3, :3], wc[:3, 3] = c.rotation, c.position
            cw = np.linalg.inv(wc @ BODY_FROM_CAMERA)
            pc = cw[:3, :3] @ point + cw[:3, 3]
            left = pc[:2] / pc[2] + rng.normal(0, pixel_noise, 2)
            right = (pc[:2] - [0.095, 0.0]) / pc[2] + rng.normal(0, pixel_noise, 2)
            obs.append(Observation(c.stamp_ns, left, right if rng.random() < 0.6 else None))
        if t % 5 == 1:
            obs.insert(0, Observation(-99, obs[0].left, None))  # a clone no longer in the window
        tracks.append(obs)
    return tracks


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_tracks=st.integers(1, 25))
def test_batched_views_triangulation_and_jacobians_match_the_per_feature_loops(seed, n_tracks):
    rng = np.random.default_rng(seed)
    s = _state(rng)
    tracks = _tracks(rng, s, n_tracks)
    v = views(s, tracks, RIG)
    points, ok = triangulate(v)
    counts = v.counts()
    for t, obs in enumerate(tracks):
        rows = ref_views(s, obs, RIG)
        assert counts[t] == len(rows)
        mine = np.flatnonzero(v.track == t)
        for j, (k, r_wc, centre, offset, xy) in zip(mine, rows):
            assert v.clone[j] == k and v.offset[j] == offset
            assert np.allclose(v.r_wc[j], r_wc) and np.allclose(v.centre[j], centre)
            assert np.allclose(v.xy[j], xy)
        ref = ref_triangulate(rows) if rows else None
        assert ok[t] == (ref is not None), t
        if ref is not None:
            assert np.allclose(points[t], ref, atol=1e-9 * max(1.0, np.abs(ref).max()))
    good = ok & (counts >= 1)
    if not good.any():
        return
    sub = v.subset(good)
    r, hx, hf, n_rows = feature_jacobians(s, sub, points[good], RIG)
    r_o, h_o, dof = nullspace_project(r, hx, hf, n_rows)
    for i, t in enumerate(np.flatnonzero(good)):
        rows = ref_views(s, tracks[t], RIG)
        rr, rhx, rhf = ref_jacobian(s, rows, points[t], RIG)
        m = 2 * len(rows)
        assert n_rows[i] == m
        assert np.allclose(r[i, :m], rr) and np.allclose(hx[i, :m], rhx) and np.allclose(hf[i, :m], rhf)
        assert not r[i, m:].any() and not hx[i, m:].any() and not hf[i, m:].any()
        if m <= 3:
            continue
        ro_ref, ho_ref = ref_nullspace(rr, rhx, rhf)
        k = dof[i]
        assert k == m - 3
        # Null-space bases may differ by a rotation: compare what the update uses of them.
        assert np.allclose(h_o[i, :k].T @ h_o[i, :k], ho_ref.T @ ho_ref, atol=1e-9)
        assert np.allclose(h_o[i, :k].T @ r_o[i, :k], ho_ref.T @ ro_ref, atol=1e-9)
        assert np.isclose(r_o[i, :k] @ r_o[i, :k], ro_ref @ ro_ref, atol=1e-12)
        assert np.allclose(r_o[i, k:], 0.0, atol=1e-12) and np.allclose(h_o[i, k:], 0.0, atol=1e-12)


def _reference_update(s, tracks, sigma):
    """The stacked update from the per-feature reference's gated features."""
    out = gated_features(s, tracks, RIG, sigma)
    passed = [g for g in out if isinstance(g, tuple)]
    rejected = sum(1 for g in out if isinstance(g, str))
    if passed:
        r = np.concatenate([g[0] for g in passed])
        h = np.vstack([g[1] for g in passed])
        s.ekf_update(h, r, sigma)
    return len(passed), rejected


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_tracks=st.integers(1, 30))
def test_batched_update_matches_the_per_feature_update(seed, n_tracks):
    rng = np.random.default_rng(seed)
    a, b = _state(np.random.default_rng(seed)), _state(np.random.default_rng(seed))
    tracks = _tracks(rng, a, n_tracks, pixel_noise=rng.choice([0.0005, 0.002, 0.02]))
    sigma = 1.0 / 170.0
    stats = msckf_update(a, tracks, RIG, sigma)
    used, rejected = _reference_update(b, tracks, sigma)
    assert (stats.features_used, stats.features_rejected) == (used, rejected)
    assert np.allclose(a.cov, b.cov, atol=1e-12, rtol=1e-7)
    assert np.allclose(a.position, b.position, atol=1e-10)
    assert np.allclose(a.rotation, b.rotation, atol=1e-10)
    for ca, cb in zip(a.clones, b.clones):
        assert np.allclose(ca.position, cb.position, atol=1e-10)


def _reference_step(s, accel, gyro, dt, noise):
    """One step with the whole covariance: P = Phi P Phi^T + Q, Phi the IMU transition beside identity."""
    if dt <= 0:
        return
    a = accel - s.accel_bias
    r0 = s.rotation
    dr = Rotation.from_rotvec((gyro - s.gyro_bias) * dt).as_matrix()
    r1 = r0 @ dr
    acc_world = 0.5 * (r0 + r1) @ a + GRAVITY
    s.position = s.position + s.velocity * dt + 0.5 * acc_world * dt * dt
    s.velocity = s.velocity + acc_world * dt
    s.rotation = r1
    n = s.cov.shape[0]
    phi = np.eye(n)
    phi[0:3, 0:3] = dr.T
    phi[0:3, 9:12] = -np.eye(3) * dt
    phi[3:6, 0:3] = -r0 @ skew(a) * dt
    phi[3:6, 12:15] = -r0 * dt
    phi[6:9, 3:6] = np.eye(3) * dt
    phi[6:9, 0:3] = -0.5 * r0 @ skew(a) * dt * dt
    phi[6:9, 12:15] = -0.5 * r0 * dt * dt
    q = np.zeros(n)
    q[0:3] = noise.gyro_noise_density**2 * dt
    q[3:6] = noise.accel_noise_density**2 * dt
    q[9:12] = noise.gyro_bias_random_walk**2 * dt
    q[12:15] = noise.accel_bias_random_walk**2 * dt
    s.cov = phi @ s.cov @ phi.T + np.diag(q)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    batches=st.lists(st.integers(1, 30), min_size=1, max_size=4),
    clones=st.integers(0, 3),
)
def test_batched_propagation_matches_one_full_covariance_step_at_a_time(seed, batches, clones):
    rng = np.random.default_rng(seed)
    noise = ImuNoiseModel()
    a = _state(np.random.default_rng(seed), clones)
    b = _state(np.random.default_rng(seed), clones)
    for s in (a, b):
        s.rotation = exp_so3(np.array([0.1, -0.2, 0.7]))
        s.velocity = np.array([1.0, 0.2, -0.1])
        s.gyro_bias, s.accel_bias = np.array([0.01, -0.02, 0.005]), np.array([0.05, 0.0, -0.03])
    for n in batches:
        acc = rng.normal(0, 2.0, (n, 3)) + [0.0, 0.0, 9.81]
        gyro = rng.normal(0, 1.5, (n, 3))
        dt = rng.choice([0.0025, 0.0024, 0.0, -0.001, 0.01], n)  # dt <= 0 is skipped
        a.propagate(acc, gyro, dt, noise)
        for k in range(n):
            _reference_step(b, acc[k], gyro[k], dt[k], noise)
    a.flush()
    assert np.allclose(a.rotation, b.rotation, atol=1e-12)
    assert np.allclose(a.velocity, b.velocity, atol=1e-11)
    assert np.allclose(a.position, b.position, atol=1e-11)
    assert np.allclose(a.cov, b.cov, atol=1e-15, rtol=1e-9)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.tuples(*[st.floats(-3.0, 3.0) for _ in range(3)]).map(np.array)
        | st.sampled_from([np.zeros(3), np.array([1e-12, 0.0, 0.0]), np.array([0.0, -3e-9, 2e-9])]),
        min_size=1,
        max_size=8,
    )
)
def test_exponential_map_matches_scipy(vectors):
    for phi in vectors:
        assert np.allclose(exp_so3(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-14)


def test_buffered_imu_samples_give_the_state_of_one_step_a_sample():
    """Vio applies its buffered samples in one batch; stepping a copy of the filter sample by sample,
    with the mean of each sample and the one before it, gives the same state (a repeated or late stamp
    is held, not stepped)."""
    rng = np.random.default_rng(5)
    vio = Vio(VioConfig(zupt=ZuptConfig(enabled=False)))
    g = np.array([0.0, 0.0, 9.81])
    for k in range(201):
        vio.add_imu(k * 2_500_000, g, np.zeros(3))
    ref = copy.deepcopy(vio.state)
    steps_before, ref_steps = vio.stats.imu_steps, 0
    prev = (g, np.zeros(3))
    stamps = [201 * 2_500_000 + k * 2_500_000 for k in range(300)]
    stamps[40] = stamps[39]  # a repeated stamp
    stamps[90] = stamps[80]  # a late one
    for k, stamp in enumerate(stamps):
        acc, gyro = g + rng.normal(0, 0.5, 3), rng.normal(0, 0.3, 3)
        vio.add_imu(stamp, acc, gyro)
        dt = (stamp - ref.stamp_ns) * 1e-9
        if dt > 0:
            ref.propagate(0.5 * (prev[0] + acc), 0.5 * (prev[1] + gyro), dt, vio.config.noise)
            ref.stamp_ns = stamp
            ref_steps += 1
        prev = (acc, gyro)
        if k % 7 == 0:
            vio.pose()
    st = vio.state
    st.flush()
    ref.flush()
    assert st.stamp_ns == ref.stamp_ns
    assert np.allclose(st.position, ref.position, atol=1e-12) and np.allclose(st.rotation, ref.rotation)
    assert np.allclose(st.cov, ref.cov, atol=1e-15, rtol=1e-9)
    assert vio.stats.imu_steps - steps_before == ref_steps == len(stamps) - 2


def test_the_published_covariance_keeps_growing_without_images():
    """With no images the covariance still follows the IMU, at most MAX_WAITING_STEPS samples behind."""
    vio = Vio(VioConfig(zupt=ZuptConfig(enabled=False)))
    g = np.array([0.0, 0.0, 9.81])
    sigmas = []
    for k in range(201 + 4 * MAX_WAITING_STEPS):
        vio.add_imu(k * 2_500_000, g, np.full(3, 0.01))
        if vio.initialized and k % 4 == 0:
            sigmas.append(vio.pose()[4][0, 0])
    assert sigmas[-1] > sigmas[len(sigmas) // 2] > sigmas[0]
    exact = vio.state
    exact.flush()
    behind = exact.cov[6, 6] - sigmas[-1]
    assert 0 <= behind <= exact.cov[6, 6] - sigmas[-MAX_WAITING_STEPS // 4 - 1]
