"""Pyramid collision checks against brute force on synthetic depth images (a wall, a pole, a gap)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from actors.frames import body_from_camera
from actors.planner.pyramids import PyramidSet, start_exit_time, world_to_camera
from actors.trajectory import min_jerk
from sim.depth_scenes import Scene, default_intrinsics, orchard_scene

R = 0.25
START_FREE = 0.3
NEAR = 1.0
K = default_intrinsics()
WORLD_FROM_CAMERA = np.eye(4)
WORLD_FROM_CAMERA[:3, 3] = [0.0, 0.0, 1.5]
WORLD_FROM_CAMERA = WORLD_FROM_CAMERA @ body_from_camera()

SCENES = {
    "wall": Scene(ground_z_m=0.0, boxes=[((3.0, -10.0, 0.0), (3.2, 10.0, 6.0))]),
    "pole": Scene(
        ground_z_m=0.0, cylinders=[(2.0, 0.0, 0.08, 0.0, 4.0)], boxes=[((6.0, -10, 0), (6.2, 10, 6))]
    ),
    "gap": Scene(
        ground_z_m=0.0,
        boxes=[
            ((2.5, -10.0, 0.0), (2.7, -0.45, 6.0)),
            ((2.5, 0.45, 0.0), (2.7, 10.0, 6.0)),
            ((6, -10, 0), (6.2, 10, 6)),
        ],
    ),
}


def _trajectories(rng, m=300):
    """Primitives from the camera position towards random goals in and around the view."""
    p0 = WORLD_FROM_CAMERA[:3, 3]
    v0 = np.c_[rng.uniform(0, 1.5, m), rng.uniform(-0.5, 0.5, m), rng.uniform(-0.3, 0.3, m)]
    goals = p0 + np.c_[rng.uniform(0.5, 4.5, m), rng.uniform(-2.5, 2.5, m), rng.uniform(-1.2, 1.2, m)]
    return min_jerk(p0, v0, np.zeros(3), goals, rng.uniform(1.5, 3.0, m))


def _brute_force_free(depth, prims, t0, samples=200):
    """Dense samples of each trajectory (after the start ball) against the back-projected depth image:
    no surface point within the radius, and beyond the near depth the whole ball in view and in front
    of the surface its pixels see (unknown space is not free)."""
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    valid = depth > 0
    z = depth[valid]
    pts = np.stack([(u[valid] - K.cx) / K.fx * z, (v[valid] - K.cy) / K.fy * z, z], axis=1)
    dirs = np.random.default_rng(0).normal(size=(60, 3))
    dirs = R * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    tree = cKDTree(pts)  # exact nearest surface point, only faster than a full distance matrix
    coeffs_c = world_to_camera(prims.coeffs, WORLD_FROM_CAMERA)
    out = np.zeros(len(prims), bool)
    for i in range(len(prims)):
        t = np.linspace(t0[i], prims.duration_s[i], samples)
        c = np.stack([np.polynomial.polynomial.polyval(t, coeffs_c[i, a]) for a in range(3)], axis=1)
        if tree.query(c)[0].min() < R:
            continue
        far = c[::2, 2] >= NEAR
        ball = (c[::2][far, None, :] + dirs[None]).reshape(-1, 3)
        if len(ball):
            zb = ball[:, 2]
            ub = np.floor(K.fx * ball[:, 0] / zb + K.cx + 0.5).astype(int)
            vb = np.floor(K.fy * ball[:, 1] / zb + K.cy + 0.5).astype(int)
            inside = (zb > 0) & (ub >= 0) & (ub < K.width) & (vb >= 0) & (vb < K.height)
            if not inside.all():
                continue
            seen = depth[vb, ub]
            if np.any((seen <= 0) | (zb >= seen)):
                continue
        out[i] = True
    return out


@pytest.mark.parametrize("name", sorted(SCENES))
def test_pyramid_verdicts_are_sound_against_brute_force(name):
    scene = SCENES[name]
    depth = scene.render(WORLD_FROM_CAMERA, K)
    rng = np.random.default_rng(11)
    prims = _trajectories(rng, 160)
    t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    pyr = PyramidSet(depth, K, R, near_depth_m=NEAR)
    free = pyr.trajectories_free(world_to_camera(prims.coeffs, WORLD_FROM_CAMERA), t0, prims.duration_s)
    brute = _brute_force_free(depth, prims, t0)
    # sound: nothing the pyramids call free collides under brute force ...
    assert not np.any(free & ~brute), np.nonzero(free & ~brute)
    # ... nor against the true geometry
    for i in np.nonzero(free)[0]:
        t = np.linspace(t0[i], prims.duration_s[i], 300)
        assert scene.distance(prims.take(i).position(t[None])[0].T).min() >= R - 1e-6
    # and useful: most of what brute force calls free is found free
    assert brute.sum() >= 8
    assert free[brute].mean() >= 0.35, (free.sum(), brute.sum())
    assert 0 < len(pyr.pyramids) < pyr.lookups


def test_wall_blocks_everything_beyond_it():
    depth = SCENES["wall"].render(WORLD_FROM_CAMERA, K)
    pyr = PyramidSet(depth, K, R, near_depth_m=NEAR)
    p0 = WORLD_FROM_CAMERA[:3, 3]
    ys = np.linspace(-1.0, 1.0, 9)
    through = min_jerk(
        p0, np.zeros(3), np.zeros(3), p0 + np.c_[np.full(9, 4.0), ys, np.zeros(9)], np.full(9, 2.5)
    )
    short = min_jerk(
        p0, np.zeros(3), np.zeros(3), p0 + np.c_[np.full(9, 2.0), ys, np.zeros(9)], np.full(9, 2.5)
    )
    for prims, expect in ((through, False), (short, True)):
        t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
        got = pyr.trajectories_free(world_to_camera(prims.coeffs, WORLD_FROM_CAMERA), t0, prims.duration_s)
        assert np.all(got == expect)


def test_gap_lets_a_centred_trajectory_through_but_not_an_offset_one():
    depth = SCENES["gap"].render(WORLD_FROM_CAMERA, K)
    pyr = PyramidSet(depth, K, R, near_depth_m=NEAR)
    p0 = WORLD_FROM_CAMERA[:3, 3]
    goals = p0 + np.array([[4.0, 0.0, 0.0], [4.0, 0.6, 0.0], [4.0, -0.6, 0.0]])
    prims = min_jerk(p0, np.zeros(3), np.zeros(3), goals, np.full(3, 2.5))
    t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    got = pyr.trajectories_free(world_to_camera(prims.coeffs, WORLD_FROM_CAMERA), t0, prims.duration_s)
    assert got.tolist() == [True, False, False]


def test_invalid_depth_is_not_free():
    depth = SCENES["wall"].render(WORLD_FROM_CAMERA, K)
    depth[:, 60:100] = 0.0  # a band of no returns straight ahead
    p0 = WORLD_FROM_CAMERA[:3, 3]
    prims = min_jerk(p0, np.zeros(3), np.zeros(3), p0 + [[2.0, 0.0, 0.0]], [2.5])
    t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    c = world_to_camera(prims.coeffs, WORLD_FROM_CAMERA)
    assert not PyramidSet(depth, K, R, near_depth_m=NEAR).trajectories_free(c, t0, prims.duration_s)[0]
    # counting no return as "nothing within 4 m" frees it again
    assert PyramidSet(depth, K, R, near_depth_m=NEAR, invalid_depth_m=4.0).trajectories_free(
        c, t0, prims.duration_s
    )[0]


def test_pyramids_are_reused_and_verdicts_do_not_depend_on_order():
    depth = SCENES["pole"].render(WORLD_FROM_CAMERA, K)
    rng = np.random.default_rng(3)
    p0 = WORLD_FROM_CAMERA[:3, 3]
    goals = p0 + np.c_[rng.uniform(1.5, 3.0, 200), rng.normal(0.8, 0.3, 200), rng.normal(0, 0.3, 200)]
    prims = min_jerk(p0, [0.5, 0, 0], np.zeros(3), goals, rng.uniform(2.0, 3.0, 200))
    t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    c = world_to_camera(prims.coeffs, WORLD_FROM_CAMERA)
    a = PyramidSet(depth, K, R, near_depth_m=NEAR)
    got_a = a.trajectories_free(c, t0, prims.duration_s)
    b = PyramidSet(depth, K, R, near_depth_m=NEAR)
    order = np.random.default_rng(4).permutation(200)
    got_b = np.zeros(200, bool)
    for i in order:  # one at a time, shuffled
        got_b[i] = b.trajectories_free(c[i : i + 1], t0[i : i + 1], prims.duration_s[i : i + 1])[0]
    assert np.array_equal(got_a, got_b)
    assert got_a.sum() > 50
    assert len(a.pyramids) == len(b.pyramids) < 0.5 * 200  # shared across candidates


def test_pyramid_faces_hold_the_ball():
    depth = SCENES["pole"].render(WORLD_FROM_CAMERA, K)
    pyr = PyramidSet(depth, K, R)
    p = pyr.grow(20, 60, 3.0)
    assert p is not None
    # the rectangle never contains a pixel nearer than the base, and the base is at least the requirement
    assert depth[p.v0 : p.v1 + 1, p.u0 : p.u1 + 1].min() >= 3.0 - 1e-6
    assert p.depth_m >= 3.0 - 1e-6
    # random points: inside (with the radius) means every point of the ball projects into the rectangle
    rng = np.random.default_rng(0)
    pts = rng.uniform([-3, -2, 0.1], [3, 2, 4], (4000, 3))
    inside = p.contains(pts, R)
    assert inside.sum() > 20
    dirs = rng.normal(size=(200, 3))
    dirs = R * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    for c in pts[inside][:50]:
        ball = c + dirs
        u = K.fx * ball[:, 0] / ball[:, 2] + K.cx
        v = K.fy * ball[:, 1] / ball[:, 2] + K.cy
        assert np.all((u >= p.u0 - 0.5) & (u <= p.u1 + 0.5) & (v >= p.v0 - 0.5) & (v <= p.v1 + 0.5))
        assert np.all(ball[:, 2] <= p.depth_m + 1e-9)


def test_a_piece_that_only_touches_its_next_pyramid_is_not_free():
    """Regression: a trajectory passing 0.17 m from a pole (found in a closed-loop flight). Walking back
    from its deep end it leaves one pyramid into a neighbour sharing that face; the neighbour holds the
    exit point only on its boundary, so the cut must not make progress and the check must fail."""
    scene = orchard_scene(length_m=11, poles=[(3.0, 0.1), (6.0, -0.25)], seed=0)
    world_from_camera = np.array(
        [
            [-0.006370166853, -0.103627527773, 0.994595775409, 0.720117696015],
            [-0.999560882123, 0.029443605483, -0.00333422043, 0.119519014818],
            [-0.028938968606, -0.994180270164, -0.103769583753, 1.440165401405],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    coeffs = np.array(
        [
            [
                0.720117696015,
                1.598385248716,
                0.532066200364,
                -0.513997135089,
                0.095595642247,
                -0.002847892448,
            ],
            [
                0.119519014818,
                0.160196179493,
                -0.084878800473,
                -0.303309523484,
                0.177090127064,
                -0.026385815298,
            ],
            [
                1.440165401405,
                -0.128421954905,
                0.078154685868,
                0.099674781108,
                -0.064650196821,
                0.009847130117,
            ],
        ]
    )[None]
    T = np.array([2.7112225480716448])
    t = np.linspace(0, T[0], 400)
    pts = np.stack([np.polynomial.polynomial.polyval(t, coeffs[0, a]) for a in range(3)], axis=1)
    assert scene.distance(pts).min() < 0.2  # it really passes too close for a 0.35 m radius
    depth = scene.render(world_from_camera, K)
    pyr = PyramidSet(depth, K, 0.35, invalid_depth_m=4.0, near_depth_m=NEAR)
    t0 = start_exit_time(coeffs, T, START_FREE)
    assert not pyr.trajectories_free(world_to_camera(coeffs, world_from_camera), t0, T)[0]


def test_sideways_passes_by_a_pole_are_sound():
    """Many trajectories that swerve round a pole from a tilted camera: free ones keep the radius."""
    scene = orchard_scene(length_m=12, poles=[(2.6, 0.05)], seed=4)
    rng = np.random.default_rng(5)
    bad = checked = 0
    for _ in range(6):
        pitch, roll = rng.uniform(-0.12, 0.12, 2)
        cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
        body = np.eye(4)
        body[:3, :3] = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array(
            [[1, 0, 0], [0, cr, -sr], [0, sr, cr]]
        )
        body[:3, 3] = [rng.uniform(0.0, 1.0), rng.uniform(-0.3, 0.3), 1.45]
        cam = body @ body_from_camera()
        depth = scene.render(cam, K)
        p0 = body[:3, 3]
        m = 120
        goals = p0 + np.c_[rng.uniform(1.5, 3.2, m), rng.uniform(-1.2, 1.2, m), rng.uniform(-0.3, 0.3, m)]
        v0 = np.c_[rng.uniform(0.5, 1.9, m), rng.uniform(-0.4, 0.4, m), np.zeros(m)]
        prims = min_jerk(p0, v0, np.zeros(3), goals, rng.uniform(2.0, 3.0, m))
        t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
        free = PyramidSet(depth, K, 0.35, invalid_depth_m=4.0, near_depth_m=NEAR).trajectories_free(
            world_to_camera(prims.coeffs, cam), t0, prims.duration_s
        )
        for i in np.nonzero(free)[0]:
            t = np.linspace(t0[i], prims.duration_s[i], 300)
            checked += 1
            bad += scene.distance(prims.take(i).position(t[None])[0].T).min() < 0.35 - 1e-6
    assert checked > 50
    assert bad == 0


def _random_depth(seed: int) -> np.ndarray:
    """A background at 2-6 m with random boxes nearer or farther, and some invalid pixels; float32, as a
    depth sensor gives (the pyramids compare depths at that precision)."""
    rng = np.random.default_rng(seed)
    depth = np.full((K.height, K.width), rng.uniform(2.0, 6.0))
    for _ in range(rng.integers(0, 8)):
        u0, v0 = rng.integers(0, K.width), rng.integers(0, K.height)
        du, dv = rng.integers(1, 60), rng.integers(1, 60)
        depth[v0 : v0 + dv, u0 : u0 + du] = rng.uniform(0.5, 6.0)
    depth[rng.random(depth.shape) < rng.uniform(0.0, 0.01)] = 0.0
    return depth.astype(np.float32)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    u=st.integers(0, K.width - 1),
    v=st.integers(0, K.height - 1),
    required=st.floats(0.5, 6.5),
)
def test_grown_pyramid_is_free_and_maximal_against_brute_force(seed, u, v, required):
    """Every pixel of the grown rectangle is at least the required depth, the base is its least depth,
    and no side can take one more row or column of pixels (or it is at the image's edge)."""
    depth = _random_depth(seed)
    pyr = PyramidSet(depth, K, R).grow(u, v, required)
    if depth[v, u] < required:
        assert pyr is None
        return
    rect = depth[pyr.v0 : pyr.v1 + 1, pyr.u0 : pyr.u1 + 1]
    assert rect.min() >= required and pyr.depth_m == rect.min()
    assert pyr.u0 <= u <= pyr.u1 and pyr.v0 <= v <= pyr.v1
    assert pyr.u0 == 0 or depth[pyr.v0 : pyr.v1 + 1, pyr.u0 - 1].min() < required
    assert pyr.u1 == K.width - 1 or depth[pyr.v0 : pyr.v1 + 1, pyr.u1 + 1].min() < required
    assert pyr.v0 == 0 or depth[pyr.v0 - 1, pyr.u0 : pyr.u1 + 1].min() < required
    assert pyr.v1 == K.height - 1 or depth[pyr.v1 + 1, pyr.u0 : pyr.u1 + 1].min() < required


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 40), remembered=st.booleans())
def test_batched_collision_checks_agree_with_one_candidate_at_a_time(seed, m, remembered):
    """The batched check (pyramids grown and looked up for many pieces at once, near-field clearance
    settled at anchor samples first) gives each trajectory the verdict it gets checked alone, on a fresh
    pyramid set, on random depth images, trajectories and remembered points."""
    rng = np.random.default_rng(seed)
    depth = _random_depth(seed)
    prims = _trajectories(rng, m)
    t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    c = world_to_camera(prims.coeffs, WORLD_FROM_CAMERA)
    mem = rng.uniform([-1.5, -1.0, 0.2], [1.5, 1.0, 1.6], (rng.integers(1, 200), 3)) if remembered else None
    batched = PyramidSet(depth, K, R, near_depth_m=NEAR, remembered_points_c=mem)
    got = batched.trajectories_free(c, t0, prims.duration_s)
    for i in range(m):
        alone = PyramidSet(depth, K, R, near_depth_m=NEAR, remembered_points_c=mem)
        assert got[i] == alone.trajectories_free(c[i : i + 1], t0[i : i + 1], prims.duration_s[i : i + 1])[0]


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 60))
def test_near_field_clearance_matches_every_sample_queried(seed, m):
    """Near-field verdicts (clearance settled at anchor samples where it can be) against the plain rule:
    the nearest surface point of every sample, unbounded, at least the radius plus half the largest gap."""
    rng = np.random.default_rng(seed)
    depth = _random_depth(seed) * rng.uniform(0.2, 1.0)  # near surfaces, so that the test bites
    prims = _trajectories(rng, m)
    c = world_to_camera(prims.coeffs, WORLD_FROM_CAMERA)
    t_from = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    t_to = np.minimum(t_from + rng.uniform(0.05, 1.0, m), prims.duration_s)
    pyr = PyramidSet(depth, K, R, near_depth_m=NEAR)
    got = pyr.near_free(c, t_from, t_to)
    v, u = np.nonzero((depth > 0) & (depth <= NEAR + R + 0.2))
    z = depth[v, u]
    pts = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1)
    for i in range(m):
        t = np.linspace(t_from[i], t_to[i], pyr.near_samples)
        pos = np.stack([np.polyval(c[i, a, ::-1], t) for a in range(3)], axis=1)
        uu, vv = K.fx * pos[:, 0] / pos[:, 2] + K.cx, K.fy * pos[:, 1] / pos[:, 2] + K.cy
        in_view = (pos[:, 2] > 1e-3) & (uu >= -0.5) & (uu <= K.width - 0.5) & (vv >= -0.5)
        in_view &= vv <= K.height - 0.5
        gap = np.linalg.norm(np.diff(pos, axis=0), axis=1).max()
        clear = len(pts) == 0 or cKDTree(pts).query(pos)[0].min() >= R + 0.5 * gap
        assert got[i] == (bool(in_view.all()) and clear)


def _positions(coeffs_c, t):
    return np.stack([np.polynomial.polynomial.polyval(t, coeffs_c[a]) for a in range(3)], axis=1)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 30))
def test_free_trajectories_keep_the_ball_inside_a_pyramid_at_dense_samples(seed, m):
    """The compiled check against brute force by dense sampling: wherever it calls a trajectory free,
    every sample beyond the near field has its ball inside one of the set's pyramids (tested against each
    pyramid's five planes), and every sample short of it is clear of the surface points; on random depth
    images and trajectories."""
    rng = np.random.default_rng(seed)
    depth = _random_depth(seed)
    prims = _trajectories(rng, m)
    t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    c = world_to_camera(prims.coeffs, WORLD_FROM_CAMERA)
    pyr = PyramidSet(depth, K, R, near_depth_m=NEAR)
    free = pyr.trajectories_free(c, t0, prims.duration_s)
    if not free.any():
        return
    normals = np.array([p.normals for p in pyr.pyramids]).reshape(-1, 4, 3)  # (P, 4, 3)
    bases = np.array([p.depth_m for p in pyr.pyramids])
    v, u = np.nonzero((depth > 0) & (depth <= NEAR + R + 0.2))
    z = depth[v, u].astype(float)
    tree = cKDTree(np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1))
    for i in np.nonzero(free)[0]:
        pos = _positions(c[i], np.linspace(t0[i], prims.duration_s[i], 400))
        lateral = np.einsum("pfa,sa->spf", normals, pos)  # (S, P, 4)
        held = ((lateral >= R - 1e-7).all(axis=2) & (pos[:, None, 2] <= bases[None] - R + 1e-7)).any(axis=1)
        clear = tree.query(pos)[0] >= R - 1e-3  # the near check's samples are sparser than these
        beyond = np.maximum.accumulate(pos[:, 2] >= NEAR)  # from the first sample at the near depth on
        assert held[beyond].all(), (i, np.nonzero(beyond & ~held)[0][:5])
        assert (clear | held)[~beyond].all(), (i, np.nonzero(~beyond & ~clear & ~held)[0][:5])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), radius=st.floats(0.05, 1.5))
def test_start_exit_time_against_dense_sampling(seed, radius):
    """The first time each trajectory is `radius` from its start, against 4001 samples of that distance:
    no sample before it is as far, the first sample beyond it is, and the distance there is the radius."""
    rng = np.random.default_rng(seed)
    prims = _trajectories(rng, 20)
    te = start_exit_time(prims.coeffs, prims.duration_s, radius)
    for i in range(len(prims)):
        t = np.linspace(0.0, prims.duration_s[i], 4001)
        dist = np.linalg.norm(_positions(prims.coeffs[i], t) - prims.coeffs[i, :, 0], axis=1)
        assert 0.0 < te[i] <= prims.duration_s[i]
        assert (dist[t < te[i] - 1e-9] < radius + 1e-9).all()
        if te[i] < prims.duration_s[i]:
            at = np.linalg.norm(_positions(prims.coeffs[i], np.array([te[i]]))[0] - prims.coeffs[i, :, 0])
            assert abs(at - radius) < 1e-9
        else:
            assert dist.max() < radius + 1e-9


@pytest.mark.timeout(120)
def test_one_trajectory_at_a_time_on_one_set_gives_the_batch_verdicts():
    """Trajectories checked one at a time on one set fill its room; a check whose first row finds it
    short must make room and finish, not retry for ever; and give the batch's verdicts. The bench's
    first orchard frame and candidates."""
    from actors.planner.rappids import PlannerConfig
    from canopy.bench import planner as bench

    k, frames = bench._frames(True)
    cfg = PlannerConfig(candidates_per_frame=300)
    prims = bench._compare_selection(0, frames[0], k, cfg, bench._Tally())
    depth, cam, _, _ = frames[0]
    cc = world_to_camera(prims.coeffs, cam)
    te = start_exit_time(prims.coeffs, prims.duration_s, cfg.start_free_radius_m)
    batch = bench._pyramids(depth, k, cfg).trajectories_free(cc, te, prims.duration_s)
    dur, shared = prims.duration_s, bench._pyramids(depth, k, cfg)
    one = [slice(i, i + 1) for i in range(len(te))]
    alone = [shared.trajectories_free(cc[s], te[s], dur[s])[0] for s in one]
    assert batch.any() and list(batch) == alone
    pts = np.array([[0.0, 0.0, 1.0], [0.2, -0.1, 2.0]])
    fresh = [bench._pyramids(depth, k, cfg).lookup_many(p[None])[0] >= 0 for p in pts]  # ids are per set
    assert list(bench._pyramids(depth, k, cfg).lookup_many(pts) >= 0) == fresh


@pytest.mark.parametrize("seed", [0, 1])
def test_footprint_refusal_never_refuses_what_the_pyramids_hold(seed):
    """`blocked_at` (a ball whose image footprint sees something nearer) refuses a trajectory without
    growing pyramids; it must only ever refuse ones the full pyramid check finds not free, both for a
    given start time and past the start's free radius (as the planner's candidate loop asks it). And a
    point `_may_fit` turns away is held by none of the pyramids grown."""
    from actors.planner.polyroots import WORKSPACE
    from actors.planner.pyramids import PRECHECK_SAMPLES, _may_fit, blocked_at, has_room, trajectory_free

    rng = np.random.default_rng(seed)
    scene = orchard_scene(length_m=12.0, poles=[(2.5, 0.2), (4.0, -0.4)], seed=seed)
    depth = scene.render(WORLD_FROM_CAMERA, K)
    prims = _trajectories(rng, 400)
    cc = world_to_camera(prims.coeffs, WORLD_FROM_CAMERA)
    t0 = start_exit_time(prims.coeffs, prims.duration_s, START_FREE)
    pyr = PyramidSet(depth, K, R, invalid_depth_m=4.0, near_depth_m=NEAR)
    ws = np.empty(WORKSPACE)
    refused = 0
    for i in range(len(prims)):
        f = pyr.frame() if has_room(pyr.frame()) else pyr.make_room()
        free = trajectory_free(f, cc[i], t0[i], prims.duration_s[i], ws, 0)
        given_start = blocked_at(f, cc[i], t0[i], prims.duration_s[i], PRECHECK_SAMPLES, -1.0)
        past_radius = blocked_at(f, cc[i], 0.0, prims.duration_s[i], PRECHECK_SAMPLES, START_FREE)
        assert not (free and (given_start or past_radius)), i
        refused += given_start
    assert 0.1 * len(prims) < refused  # it does refuse (most of these are blocked)
    z = rng.uniform(1.0, 4.0, 3000)
    u, v = rng.uniform(-10, K.width + 10, 3000), rng.uniform(-10, K.height + 10, 3000)
    points = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1)
    pyr.lookup_many(points)  # grows more pyramids
    f = pyr.frame()
    turned_away = np.array([not _may_fit(f, *p) for p in points])
    held = np.zeros(len(points), bool)
    for p in pyr.pyramids:
        held |= p.contains(points, R)
    assert turned_away.any() and not (turned_away & held).any()
