"""Simulated flights for the counting tests: an orchard, passes beside its trees, rendered fruit truth.

The ideal detector takes the renderer's FruitTruth boxes (visible part of every fruit showing at least
25%). Counting receives only a `FlightData` (frames, odometry, camera config, the mission's trees,
detections); the fruit table travels apart, for scoring.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np

from actors.messages import Detections, FruitTruth, Odometry
from actors.reconstruction.flight_data import CameraInfo, FlightData, FrameRef, TreeRef
from actors.reconstruction.score import FruitTable
from sim.cameras import make_rig
from sim.orchard import PART_FRUIT, Orchard
from sim.orchard_gen import OrchardLayout, build_orchard
from sim.paths import body_poses
from sim.render import FruitVisibility, Renderer


@dataclass
class SimFlight:
    flight: FlightData
    table: FruitTable
    frame_truth: list[FruitTruth]
    orchard: Orchard


def keep_fruit(orchard: Orchard, keep_ids: np.ndarray) -> Orchard:
    """The orchard without the fruit not in `keep_ids` (their faces and their rows of the fruit table)."""
    keep_ids = np.asarray(keep_ids)
    face_ok = (orchard.face_part != PART_FRUIT) | np.isin(orchard.face_fruit, keep_ids)
    row_ok = np.isin(orchard.fruit_id, keep_ids)
    return Orchard(
        orchard.vertices,
        orchard.faces[face_ok],
        orchard.face_part[face_ok],
        orchard.face_tree[face_ok],
        orchard.face_fruit[face_ok],
        orchard.fruit_id[row_ok],
        orchard.fruit_tree[row_ok],
        orchard.fruit_center[row_ok],
        orchard.fruit_radius[row_ok],
        orchard.trees,
        orchard.meta,
    )


def side_passes(
    x_range: tuple[float, float], row_y: float, offset_m: float, z_m: float, step_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Along +x on the -y side of a row, back along -x on the +y side: the left camera faces the trees."""
    xs = np.arange(x_range[0], x_range[1] + 1e-9, step_m)
    out = np.column_stack([xs, np.full_like(xs, row_y - offset_m), np.full_like(xs, z_m)])
    back = np.column_stack([xs[::-1], np.full_like(xs, row_y + offset_m), np.full_like(xs, z_m)])
    yaw = np.concatenate([np.zeros(len(xs)), np.full(len(xs), np.pi)])
    return np.concatenate([out, back]), yaw


def fly(
    orchard: Orchard,
    points_m: np.ndarray,
    yaw_rad: np.ndarray,
    width: int = 320,
    height: int = 240,
    frame_rate_hz: float = 30.0,
    render_images: bool = False,
    seed: int = 0,
) -> SimFlight:
    """Frames along the poses, with ideal detections (truth boxes, score 0.9) and true odometry."""
    rig = make_rig("side_pair", width=width, height=height)
    cam = rig.cameras[0]  # "left"
    intr = cam.intrinsics()
    renderer = Renderer(orchard, seed=seed)
    wb = body_poses(points_m, yaw_rad)
    dt_ns = int(round(1e9 / frame_rate_hz))
    frames, odom, dets, truth = [], [], {}, []
    rng = np.random.default_rng(seed)
    for k, pose in enumerate(wb):
        stamp = (k + 1) * dt_ns
        wc = pose @ cam.body_from_camera
        if render_images:
            out = renderer.render_rgb(wc, intr, rng=rng)
            ids, boxes, image, vis = out.fruit_ids, out.boxes_xyxy, out.image, out.visible
            frames.append(FrameRef(stamp, cam.name, lambda image=image: image, f"{k:06d}"))
        else:
            vis = truth_only(renderer, wc, intr)
            keep = vis.share >= 0.25
            ids, boxes = vis.fruit_ids[keep], vis.boxes_xyxy[keep]
            frames.append(FrameRef(stamp, cam.name, None, f"{k:06d}"))
        seen = (vis.fruit_ids, vis.share, vis.disc_px, vis.range_m)
        truth.append(FruitTruth(stamp, cam.name, ids, boxes, *seen))
        dets[(cam.name, stamp)] = Detections(
            stamp,
            cam.name,
            boxes.astype(np.float32),
            np.full(len(ids), 0.9, np.float32),
            np.zeros(len(ids), np.int32),
        )
        yaw = yaw_rad[k]
        q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        odom.append(Odometry(stamp, pose[:3, 3].copy(), q, np.zeros(3), np.zeros(3), source="truth"))
    trees = [TreeRef(t.tree_id, tuple(t.trunk_xy), t.row, t.index) for t in orchard.trees]
    flight = FlightData(
        {cam.name: CameraInfo(cam.name, intr, cam.body_from_camera)}, frames, odom, trees, dets
    )
    table = FruitTable(orchard.fruit_id, orchard.fruit_center, orchard.fruit_radius, orchard.fruit_tree)
    return SimFlight(flight, table, truth, orchard)


def truth_only(renderer: Renderer, wc: np.ndarray, intr) -> FruitVisibility:
    """Fruit truth without shading: primary rays, the fruit-id buffer, every fruit showing a pixel."""
    hits = renderer.cast(wc, intr)
    if "prim" in inspect.signature(renderer.fruit_index_image).parameters:
        fruit_img = renderer.fruit_index_image(hits.prim.reshape(hits.shape))
    else:
        fruit_img = renderer.fruit_index_image(hits)
    return renderer.fruit_visibility(wc, intr, fruit_img)


def small_orange_tree(n_fruit: int = 12, seed: int = 0, offset_m: float = 1.8, z_m: float = 1.4) -> Orchard:
    """One small orange tree with exactly `n_fruit` fruit, all of them in sight of the two side passes.

    The generator places fruit anywhere in the crown, some hidden from every side; the scene keeps
    `n_fruit` that a coarse pass sees from several poses and that do not touch each other.
    """
    orch = build_orchard(
        OrchardLayout(species="orange", jitter_m=0.0), seed, height_m=2.5, trunk_height_m=0.6,
        fruit_count=3 * n_fruit, leaf_density=0.15, ground_margin_m=3.0,
    )  # fmt: skip
    pts, yaw = side_passes((-1.2, 1.2), 0.0, offset_m, z_m, 0.3)
    coarse = fly(orch, pts, yaw, width=160, height=120)
    seen = {}
    for ft in coarse.frame_truth:
        for i in ft.fruit_ids:
            seen[int(i)] = seen.get(int(i), 0) + 1
    c, r = orch.fruit_center, orch.fruit_radius
    chosen: list[int] = []
    for i in np.argsort([-seen.get(int(f), 0) for f in orch.fruit_id], kind="stable"):
        if seen.get(int(orch.fruit_id[i]), 0) < 4:
            break
        if all(np.linalg.norm(c[i] - c[j]) > 2.5 * (r[i] + r[j]) for j in chosen):
            chosen.append(int(i))
        if len(chosen) == n_fruit:
            break
    assert len(chosen) == n_fruit, f"the generator gave too few visible, separated fruit ({len(chosen)})"
    return keep_fruit(orch, orch.fruit_id[sorted(chosen)])


def row_of_five_flight(
    seed: int, width: int, height: int, step_m: float, render_images: bool = False, trees: int = 5
):
    """The counting acceptance's scene (b): a row of 5 orange trees (or `trees`), the out-bound pass
    through the canopy beside them."""
    orch = build_orchard(
        OrchardLayout(species="orange", trees_per_row=trees, tree_spacing_m=2.6, jitter_m=0.2), seed,
        height_m=2.5, trunk_height_m=0.6,
        fruit_count=25, leaf_density=0.3, ground_margin_m=3.0,
    )  # fmt: skip
    xs = [t.trunk_xy[0] for t in orch.trees]
    pts, yaw = side_passes((min(xs) - 1.0, max(xs) + 1.0), 0.0, 1.8, 1.4, step_m)
    half = len(pts) // 2
    return fly(orch, pts[:half], yaw[:half], width, height, seed=seed, render_images=render_images)


def test_keep_fruit_drops_faces_and_rows():
    orch = small_orange_tree(12)
    assert orch.n_fruit == 12
    fruit_faces = orch.face_fruit[orch.face_part == PART_FRUIT]
    assert set(np.unique(fruit_faces)) == set(orch.fruit_id.tolist())


def test_fly_truth_boxes_project_the_fruit():
    """The ideal detections sit where the fruit centres project with the recorded poses."""
    orch = small_orange_tree(12)
    pts, yaw = side_passes((-0.5, 0.5), 0.0, 1.8, 1.4, 0.25)
    sim = fly(orch, pts, yaw)
    cam = sim.flight.cameras["left"]
    pose_track = sim.flight.poses()
    checked = 0
    for ft in sim.frame_truth:
        wc = pose_track.world_from_body(ft.stamp_ns) @ cam.body_from_camera
        for fid, b in zip(ft.fruit_ids, ft.boxes_xyxy):
            x = sim.table.center_m[list(sim.table.fruit_id).index(fid)]
            xc = np.linalg.inv(wc) @ np.append(x, 1.0)
            u = cam.intrinsics.fx * xc[0] / xc[2] + cam.intrinsics.cx + 0.5
            v = cam.intrinsics.fy * xc[1] / xc[2] + cam.intrinsics.cy + 0.5
            assert b[0] - 2 <= u <= b[2] + 2 and b[1] - 2 <= v <= b[3] + 2
            checked += 1
    assert checked > 10
