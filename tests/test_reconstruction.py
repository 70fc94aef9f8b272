"""Triangulation (real pycolmap), clustering, tree assignment and scoring against known answers."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from actors.messages import CameraIntrinsics, Odometry
from actors.poses import PoseTrack
from actors.reconstruction.assign import assign_trees
from actors.reconstruction.cluster import cluster_landmarks
from actors.reconstruction.count import CountConfig
from actors.reconstruction.evidence import REASONS, fruit_evidence
from actors.reconstruction.score import FruitTable, score, visible_truth
from actors.reconstruction.triangulate import (
    FrameObservations,
    TriangulationConfig,
    map_without_poses,
    triangulate_known_poses,
)

INTR = CameraIntrinsics.from_fov(640, 480, 90, 70)
# world_from_camera rotation of a camera looking along +y (x right = +x, y down = -z, z forward = +y)
R_SIDE = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


def project(points, wc):
    xc = (points - wc[:3, 3]) @ wc[:3, :3]
    uv = xc[:, :2] / xc[:, 2:] * [INTR.fx, INTR.fy] + [INTR.cx + 0.5, INTR.cy + 0.5]
    ok = (xc[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < INTR.width) & (uv[:, 1] > 0) & (uv[:, 1] < INTR.height)
    return uv, ok


def scene(
    points, n_frames=20, step=0.1, noise_px=0.5, seed=0, key_of=None, poses=True, wobble=0.0, radius_m=None,
    noise_radii=None,
):  # fmt: skip
    """Frames past the points; boxes 20 px, or the size a fruit of `radius_m` has at its depth. Box
    centres scatter by `noise_px`, or by `noise_radii` of the fruit's radius in the image."""
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n_frames):
        yaw = wobble * np.sin(k / 3)
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        wc = np.eye(4)
        wc[:3, :3] = rz @ R_SIDE
        wc[:3, 3] = [-1.0 + step * k, 0.05 * np.sin(k) * wobble, 1.2]
        uv, ok = project(points, wc)
        idx = np.flatnonzero(ok)
        keys = tuple(("cam", int(key_of(i, k) if key_of else i)) for i in idx)
        depth = (points[idx] - wc[:3, 3]) @ wc[:3, 2]
        size = np.full(len(idx), 20.0) if radius_m is None else 2 * radius_m * INTR.fx / depth
        wh = None if radius_m is None else 2 * radius_m * np.stack([INTR.fx / depth, INTR.fy / depth], 1)
        spread = noise_px if noise_radii is None else noise_radii * size[:, None] / 2
        frames.append(
            FrameObservations(
                f"f{k}", "cam", np.linalg.inv(wc) if poses else None, keys,
                uv[idx] + rng.normal(0, 1.0, (len(idx), 2)) * spread, size, wh,
            )
        )  # fmt: skip
    return frames


def test_known_pose_triangulation_recovers_points():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, 3, 0.5], [1, 4.5, 2], (15, 3))
    lm = triangulate_known_poses(scene(pts), {"cam": INTR})
    assert len(lm) == 15 and lm.metric
    for x, key in zip(lm.xyz, lm.keys):
        assert np.linalg.norm(x - pts[key[1]]) < 0.03  # 0.5 px noise at 4 m, 2 m baseline
    assert lm.reproj_error_px.max() < 1.5 and (lm.n_obs == 20).all()
    # the COLMAP model is complete: 20 posed images, 15 points
    assert lm.reconstruction.num_reg_images() == 20 and lm.reconstruction.num_points3D() == 15


def test_broken_tracks_are_joined_and_neighbours_are_not():
    """One fruit whose track id switches halfway is one landmark; two fruit 10 cm apart stay two."""
    pts = np.array([[0.0, 3.5, 1.0], [0.1, 3.5, 1.0], [0.6, 4.0, 1.5]])
    lm = triangulate_known_poses(scene(pts, key_of=lambda i, k: i + 100 * (k >= 10)), {"cam": INTR})
    assert len(lm) == 3
    assert lm.stats["merged"] == 3  # each point's two halves, nothing else
    for x, keys in zip(lm.xyz, lm.merged_keys):
        assert {k[1] % 100 for k in keys} == {keys[0][1] % 100}
        assert np.linalg.norm(x - pts[keys[0][1] % 100]) < 0.03


def _edit(frames, fn):
    """Frames with their observations rewritten: fn(k, keys, uv, wh) -> (keys, uv, wh)."""
    out = []
    for k, f in enumerate(frames):
        keys, uv, wh = fn(k, list(f.keys), f.uv.copy(), f.box_wh_px.copy())
        out.append(replace(f, keys=tuple(keys), uv=uv, box_size_px=wh.mean(axis=1), box_wh_px=wh))
    return out


def test_fragments_of_a_partly_hidden_fruit_are_joined():
    """After an id switch the fruit shows only its left part: boxes half as wide, centres half a radius
    off. The tolerance scales with the fruit's size in the image, not the small box, so it joins."""
    pts = np.array([[0.0, 3.5, 1.0], [0.6, 4.0, 1.5]])
    r = 0.08  # a large fruit: 7 px radius at 3.5 m, so the offsets stand clear of the 2 px floor

    def hide(k, keys, uv, wh):
        for j, key in enumerate(keys):
            if key[1] == 0 and k >= 10:
                keys[j] = ("cam", 100)
                uv[j, 0] -= 0.5 * wh[j, 0] / 2  # half a radius to the left
                wh[j, 0] /= 2
        return keys, uv, wh

    frames = _edit(scene(pts, radius_m=r), hide)
    lm = triangulate_known_poses(frames, {"cam": INTR}, TriangulationConfig(fruit_radius_m=r))
    assert len(lm) == 2 and lm.stats["merged"] == 1
    joined = [keys for keys in lm.merged_keys if len(keys) == 2]
    assert sorted(k[1] for k in joined[0]) == [0, 100]
    strict = TriangulationConfig(fruit_radius_m=r, merge_radius_share=0.1, merge_min_px=0.5)
    assert len(triangulate_known_poses(frames, {"cam": INTR}, strict)) == 3


def test_a_near_fruits_scattered_box_centres_keep_its_landmark():
    """A near fruit (17 px radius) seen through moving gaps in the leaves: box centres scatter 6 px
    about its centre, within its outline. Its mean reprojection error passes the fixed 4 px, but not
    the tolerance that scales with the fruit's size in the image, so it stays with most of its views."""
    r = 0.08
    frames = scene(np.array([[0.0, 1.5, 1.0]]), noise_px=6.0, radius_m=r, seed=4)
    lm = triangulate_known_poses(frames, {"cam": INTR}, TriangulationConfig(fruit_radius_m=r))
    assert len(lm) == 1 and lm.reproj_error_px[0] > 4.0
    assert np.linalg.norm(lm.xyz[0] - [0.0, 1.5, 1.0]) < 0.05
    assert lm.n_obs[0] >= 15  # of 20: the few beyond its outline's share go
    # held to a tenth of its radius (2 px), few of its views fit any one point
    fixed = TriangulationConfig(fruit_radius_m=r, merge_radius_share=0.1)
    assert triangulate_known_poses(frames, {"cam": INTR}, fixed).n_obs.sum() <= 5


def test_two_boxes_on_one_fruit_join_and_touching_fruit_stay_apart():
    """A leaf splits a fruit's outline into two boxes for a few frames (a second track in the same
    frames): one landmark. Two fruit 2.2 radii apart, always seen together, stay two."""
    r = 0.08
    pts = np.array([[0.0, 3.5, 1.0], [0.4, 3.5, 1.3], [0.4 + 2.2 * r, 3.5, 1.3]])

    def split(k, keys, uv, wh):
        j = [key[1] for key in keys].index(0) if ("cam", 0) in keys else None
        if j is not None and 8 <= k < 12:
            half = wh[j, 0] / 4
            keys.append(("cam", 200))
            uv = np.vstack([uv, uv[j] + [half, 0]])
            wh = np.vstack([wh, wh[j] * [0.5, 1]])
            uv[j, 0] -= half
            wh[j, 0] /= 2
        return keys, uv, wh

    frames = _edit(scene(pts, radius_m=r), split)
    lm = triangulate_known_poses(frames, {"cam": INTR}, TriangulationConfig(fruit_radius_m=r))
    assert len(lm) == 3 and lm.stats["merged"] == 1
    for x, keys in zip(lm.xyz, lm.merged_keys):
        assert np.linalg.norm(x - pts[keys[0][1] % 200]) < 0.03


def test_position_sigma_is_the_landmarks_spread_under_box_noise():
    """The reported sigma (the largest standard deviation of a landmark's position, from its views'
    geometry and the box centres' scatter the flight shows) against the truth: box centres stray by a
    tenth of the fruit's radius in the image, and over noise draws each point's error (along its
    loosest direction, depth, seen from the side) has about that spread."""
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, 3, 0.5], [1, 4.5, 2], (15, 3))
    cfg = TriangulationConfig(fruit_radius_m=0.04)
    # the noise drawn, in pixels: a tenth of each fruit's radius in the image (its depth is y, seen from
    # the side), per axis
    drawn_px = np.median(0.1 * INTR.fx * 0.04 / pts[:, 1])
    err, sig = [], []
    for seed in range(12):
        frames = scene(pts, seed=seed, radius_m=0.04, noise_radii=0.1)
        lm = triangulate_known_poses(frames, {"cam": INTR}, cfg)
        assert len(lm) == 15
        order = [key[1] for key in lm.keys]
        err.append(np.linalg.norm(lm.xyz - pts[order], axis=1))
        sig.append(lm.position_sigma_m)
        # the flight's own residual scale, in units of the 1 px box-centre floor: the noise drawn
        assert 0.8 < lm.stats["residual_scale"] / (drawn_px / cfg.reproj_sigma_px) < 1.25
    err, sig = np.array(err), np.array(sig)
    ratio = np.sqrt(np.mean(err**2, axis=0)) / sig.mean(axis=0)  # per point over the draws
    assert 0.8 < np.median(ratio) < 1.3, ratio  # the error's other axes add a little to its norm
    assert np.all(sig < 0.02)  # a tenth of the radius (0.6-0.9 px) over a 2 m stretch of path


def _ten_far_and_one_short() -> list[FrameObservations]:
    """Ten fruit (4 cm) seen over 20 frames 10 cm apart, and an eleventh (key 50) at 3.5 m seen only in 3
    more frames 1 cm apart, with box sizes from its true depth."""
    rng = np.random.default_rng(3)
    far = rng.uniform([-1, 3, 0.5], [1, 4.5, 2], (10, 3))
    base = scene(far, n_frames=20, radius_m=0.04)
    short = scene(np.array([[-0.9, 3.5, 1.2]]), n_frames=3, step=0.01, radius_m=0.04, key_of=lambda i, k: 50)
    return base + [FrameObservations("s" + f.name, *astuple_tail(f)) for f in short]


def test_a_fruit_counts_once_its_views_pin_it_down():
    """Fruit seen from a 2 m stretch of the path are located to millimetres and count. One seen in 3
    frames 1 cm apart gets a landmark (the depth prior places it from its box sizes) but its depth is
    loose by the prior's spread, decimetres: it might be any fruit along those rays, so it does not."""
    lm = triangulate_known_poses(
        _ten_far_and_one_short(), {"cam": INTR}, TriangulationConfig(fruit_radius_m=0.04)
    )
    assert len(lm) == 11
    ev = fruit_evidence(lm, 0.04, CountConfig().max_position_sigma_radii)
    short_one = [key[1] == 50 for key in lm.keys]
    assert ev.counted.tolist() == [not s for s in short_one]
    assert lm.position_sigma_m[short_one][0] > 0.1 and lm.position_sigma_m[~np.array(short_one)].max() < 0.01
    assert ev.summary() == {"not_located": 1, "not_fruit_coloured": 0, "not_one_fruit": 0}


def test_a_view_shows_no_more_of_a_fruit_than_its_fruit_pixels():
    """Whole-fruit boxes on three points. The second's boxes hold fruit pixels for a tenth of its disc
    (a fruit behind a lattice of leaves): its fruit share is that tenth, and it still counts, since its
    views show fruit colour. The third's boxes hold none (a box on a leaf that stays put): it is located
    as well as the others, but not fruit, so it does not count. The first shows all of itself in both
    measures."""
    r = 0.04
    pts = np.array([[0.0, 3.5, 1.0], [0.6, 4.0, 1.5], [-0.5, 3.8, 1.3]])
    frames = []
    for f in scene(pts, radius_m=r):
        disc = np.pi * (f.box_wh_px[:, 0] / 2) * (f.box_wh_px[:, 1] / 2)  # px of the whole fruit's disc
        colour = np.array([{0: 1.0, 1: 0.1, 2: 0.0}[k[1]] for k in f.keys])
        frames.append(replace(f, fruit_px=colour * disc))
    lm = triangulate_known_poses(frames, {"cam": INTR}, TriangulationConfig(fruit_radius_m=r))
    box = {k[1]: sh for k, sh in zip(lm.keys, lm.seen_share)}
    fruit = {k[1]: sh for k, sh in zip(lm.keys, lm.fruit_share)}
    for k in (0, 1, 2):  # the scene's boxes are 2 f r / z: up to 7.4% small off the axis (see above)
        assert box[k].min() >= 0.92 and box[k].max() <= 1.01
    np.testing.assert_allclose(fruit[0], 1.0, atol=0.05)
    np.testing.assert_allclose(fruit[1], 0.1, atol=0.01)
    np.testing.assert_allclose(fruit[2], 0.0)
    ev = fruit_evidence(lm, r, CountConfig().max_position_sigma_radii)
    got = {k[1]: (bool(c), int(why)) for k, c, why in zip(lm.keys, ev.counted, ev.reason)}
    assert got == {0: (True, -1), 1: (True, -1), 2: (False, REASONS.index("not_fruit_coloured"))}


def test_a_box_over_a_bunch_is_not_one_fruit():
    """Boxes three fruit wide and two high around one landmark (a bunch boxed as one): nine times a
    whole fruit's box at its depth, far beyond the spread of box size against depth that the scene's
    well-seen fruit show, so it does not stand for one fruit."""
    r = 0.04
    rng = np.random.default_rng(5)
    pts = np.vstack([rng.uniform([-1, 3, 0.5], [1, 4.5, 2], (8, 3)), [[0.1, 3.6, 1.1]]])

    def bunch(k, keys, uv, wh):
        wh[[key[1] == 8 for key in keys]] *= [3.0, 3.0]
        return keys, uv, wh

    lm = triangulate_known_poses(
        _edit(scene(pts, radius_m=r), bunch), {"cam": INTR}, TriangulationConfig(fruit_radius_m=r)
    )
    ev = fruit_evidence(lm, r, CountConfig().max_position_sigma_radii)
    why = {k[1]: int(w) for k, w in zip(lm.keys, ev.reason)}
    assert why == {**{i: -1 for i in range(8)}, 8: REASONS.index("not_one_fruit")}


def _sphere_image(c_cam: np.ndarray, r: float) -> tuple[float, float, int]:
    """Brute force: width and height of the pixels whose rays meet the sphere, and how many they are."""
    u0, v0 = INTR.fx * c_cam[0] / c_cam[2] + INTR.cx, INTR.fy * c_cam[1] / c_cam[2] + INTR.cy
    m = 4 * INTR.fx * r / c_cam[2]
    uu, vv = np.meshgrid(np.arange(u0 - m, u0 + m), np.arange(v0 - m, v0 + m))
    rays = np.stack([(uu - INTR.cx) / INTR.fx, (vv - INTR.cy) / INTR.fy, np.ones_like(uu)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    hit = np.linalg.norm(np.cross(rays, c_cam), axis=-1) <= r  # ray passes within r of the centre
    return float(np.ptp(uu[hit]) + 1), float(np.ptp(vv[hit]) + 1), int(hit.sum())


def test_a_whole_fruit_shows_all_of_itself_anywhere_in_the_image():
    """Fruit 1.2 m away passing from the image centre to its corners, where they image over 1.3 times
    larger than pi (f r / z)^2, boxed and counted pixel by pixel: every view shows about all of it (its
    box a little more: the box of an ellipse tilted toward a corner is more than 4 / pi of its area)."""
    r = 0.04
    pts = np.array([[x, 1.2, 1.2 + dz] for x in (-0.6, 0.0, 0.6) for dz in (-0.7, 0.0, 0.7)])
    frames, stretch = [], []
    for f in scene(pts, n_frames=24, radius_m=r, noise_px=0.0):
        wc = np.linalg.inv(f.cam_from_world)
        cams = [(pts[key[1]] - wc[:3, 3]) @ wc[:3, :3] for key in f.keys]
        img = np.array([_sphere_image(c, r) for c in cams])
        frames.append(replace(f, box_wh_px=img[:, :2], box_size_px=img[:, :2].mean(1), fruit_px=img[:, 2]))
        stretch += [np.linalg.norm(c) / c[2] for c in cams]  # 1 / cos(theta)
    assert max(stretch) > 1.3
    lm = triangulate_known_poses(frames, {"cam": INTR}, TriangulationConfig(fruit_radius_m=r))
    assert len(lm) == len(pts)
    box, fruit = np.concatenate(lm.seen_share), np.concatenate(lm.fruit_share)
    assert fruit.min() >= 0.95 and fruit.max() <= 1.05, (fruit.min(), fruit.max())
    assert box.min() >= 0.95 and box.max() <= 1.10, (box.min(), box.max())


def test_short_or_unseen_tracks_are_not_landmarks():
    pts = np.array([[0.0, 3.5, 1.0]])
    no_prior = TriangulationConfig(depth_prior=False)
    assert len(triangulate_known_poses(scene(pts, n_frames=2), {"cam": INTR}, no_prior)) == 0  # 2 < 3
    assert len(triangulate_known_poses(scene(pts, n_frames=1), {"cam": INTR})) == 0  # one ray: never


def astuple_tail(f: FrameObservations) -> tuple:
    return f.camera, f.cam_from_world, f.keys, f.uv, f.box_size_px


def test_depth_prior_places_low_parallax_tracks():
    """Rays meeting at under 1 degree leave the depth to the box size: a fruit of 4 cm radius at 3.5 m.

    Ten well-seen fruit calibrate the size-depth relation; the eleventh is seen in 3 frames 1 cm apart.
    Without the prior it is dropped (rays too parallel); with it, it lands within 10% of its depth.
    """
    frames = _ten_far_and_one_short()
    cfg = TriangulationConfig(fruit_radius_m=0.04)
    lm = triangulate_known_poses(frames, {"cam": INTR}, cfg)
    assert len(lm) == 11 and lm.stats["depth_prior"] == 1
    assert abs(lm.stats["depth_prior_scale"] - 1.0) < 0.05  # calibrated on the ten
    got = lm.xyz[[k[1] for k in lm.keys].index(50)]
    assert abs(got[1] - 3.5) < 0.35 and abs(got[0] + 0.9) < 0.05 and abs(got[2] - 1.2) < 0.05
    without = triangulate_known_poses(frames, {"cam": INTR}, TriangulationConfig(depth_prior=False))
    assert len(without) == 10 and 50 not in [k[1] for k in without.keys]


def test_incremental_mapping_without_poses_up_to_similarity(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform([-2, 3, 0.0], [2, 5, 2.5], (60, 3))
    lm = map_without_poses(scene(pts, poses=False, noise_px=0.3, wobble=0.03), {"cam": INTR}, tmp_path)
    assert not lm.metric and len(lm) >= 50 and lm.reconstruction.num_reg_images() == 20
    a, b = lm.xyz, pts[[k[1] for k in lm.keys]]
    ma, mb = a.mean(0), b.mean(0)
    u, s, vt = np.linalg.svd((b - mb).T @ (a - ma))
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    scale = (s * np.diag(d)).sum() / ((a - ma) ** 2).sum()
    resid = np.linalg.norm(scale * (a - ma) @ rot.T + mb - b, axis=1)
    assert np.median(resid) < 0.03  # the shape is right, up to scale and pose


def test_dbscan_merges_within_eps_and_keeps_neighbours_apart():
    rng = np.random.default_rng(2)
    fruit = np.array([[0, 0, 1.0], [0.1, 0, 1.0], [1, 1, 2.0]])
    pts = np.concatenate([f + rng.normal(0, 0.005, (3, 3)) for f in fruit])
    cl = cluster_landmarks(pts, np.ones(len(pts)), fruit_radius_m=0.04)
    assert len(cl) == 3 and sorted(cl.sizes.tolist()) == [3, 3, 3]
    for f in fruit:
        assert np.min(np.linalg.norm(cl.centres - f, axis=1)) < 0.01
    weighted = cluster_landmarks(np.array([[0, 0, 0], [0.02, 0, 0]]), np.array([3.0, 1.0]), 0.04)
    np.testing.assert_allclose(weighted.centres, [[0.005, 0, 0]])
    assert len(cluster_landmarks(np.zeros((0, 3)))) == 0


def test_nearest_trunk_against_brute_force():
    rng = np.random.default_rng(3)
    trunks = {i: tuple(rng.uniform(-10, 10, 2)) for i in (3, 7, 11, 20)}
    pts = rng.uniform(-10, 10, (200, 3))
    got = assign_trees(pts, trunks)
    ids = list(trunks)
    brute = [ids[int(np.argmin([np.hypot(*(p[:2] - np.array(trunks[i]))) for i in ids]))] for p in pts]
    assert got.tolist() == brute
    far = assign_trees(np.array([[100.0, 0, 0]]), trunks, max_distance_m=5)
    assert far.tolist() == [-1] and assign_trees(pts, {}).tolist() == [-1] * 200


def test_score_counts_duplicates_and_misses_separately():
    table = FruitTable(
        np.array([10, 11, 12, 13]),
        np.array([[0, 0, 1.0], [1, 0, 1], [2, 0, 1], [3, 0, 1]]),
        np.full(4, 0.04),
        np.array([0, 0, 1, 1]),
    )
    truth = visible_truth(
        [np.array([10, 11, 12]), np.array([10, 11, 12, 13]), np.array([10, 11, 12]), [13]], 3
    )
    assert truth.tolist() == [10, 11, 12]  # 13 was seen in 2 frames only
    # fruit 10 twice (a duplicate), 11 found on the wrong tree, 12 missed (estimate 10 cm off: > 2 radii)
    est = np.array([[0, 0, 1.0], [0.01, 0, 1.0], [1.02, 0, 1.0], [2.1, 0, 1.0]])
    s = score(est, np.array([0, 0, 1, 1]), table, truth)
    assert s["ground_truth"] == 3 and s["matched"] == 2 and s["error_pct"] == pytest.approx(100 / 3)
    assert s["precision"] == pytest.approx(0.5) and s["recall"] == pytest.approx(2 / 3)
    assert s["tree_accuracy"] == pytest.approx(0.5)


def test_pose_track_interpolates():
    def od(t, x, yaw):
        return Odometry(
            t,
            np.array([x, 0, 0.0]),
            np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
            np.zeros(3),
            np.zeros(3),
        )

    track = PoseTrack([od(0, 0.0, 0.0), od(100, 1.0, np.pi / 2)])
    m = track.world_from_body(50)
    np.testing.assert_allclose(m[:3, 3], [0.5, 0, 0])
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    np.testing.assert_allclose(m[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(track.world_from_body(500)[:3, 3], [1, 0, 0])  # held at the end
    assert track.covers(100) and not track.covers(101)
