"""The in-flight count preview: each track on the trunk nearest the ray through its box centre, checked
against a brute-force search along the ray, and on a camera in an alley between two rows of trees."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.messages import CameraIntrinsics, Detections, FruitCount, Odometry, RgbFrame
from actors.tracker.preview import CountPreview, nearest_trunk, pixel_rays_camera, ray_trunk_distances
from actors.tracker.preview_actor import CountPreviewActor
from runtime import Actor, Graph, Input, Output, Policy, SimClock

coord = st.floats(-10, 10, allow_nan=False)
unit = st.floats(-1, 1, allow_nan=False)


def _brute(origin, direction, trunks, reach_m=40.0, step_m=0.004):
    """Min over points sampled along the ray (every `step_m` of ground travel, up to `reach_m`: past every
    trunk) of the horizontal distance to each trunk's line."""
    horiz = np.linalg.norm(np.asarray(direction)[:2])
    t = np.arange(0.0, reach_m, step_m) / horiz
    pts = np.asarray(origin)[:2] + t[:, None] * np.asarray(direction)[:2]
    return np.array([np.min(np.linalg.norm(pts - tr, axis=1)) for tr in trunks])


@settings(max_examples=100, deadline=None)
@given(
    st.tuples(coord, coord, st.floats(0, 5)),
    st.tuples(unit, unit, unit).filter(lambda d: np.linalg.norm(d[:2]) > 0.01),
    st.lists(st.tuples(coord, coord), min_size=1, max_size=6),
)
def test_nearest_trunk_matches_a_brute_force_search_along_the_ray(origin, direction, trunks):
    d = np.array(direction) / np.linalg.norm(direction)
    trunks = np.array(trunks)
    got = ray_trunk_distances(np.array(origin), d, trunks)
    want = _brute(origin, d, trunks)
    # sampling overestimates by at most half a step
    assert np.all(got <= want + 1e-9) and np.all(want - got <= 0.002 + 1e-9)
    k = nearest_trunk(np.array(origin), d, trunks)
    assert want[k] <= want.min() + 0.004


def test_a_straight_down_ray_takes_the_trunk_nearest_the_camera():
    assert (
        nearest_trunk(np.array([1.0, 1.0, 3.0]), np.array([0.0, 0.0, -1.0]), np.array([[5, 5], [1.5, 0.5]]))
        == 1
    )
    assert nearest_trunk(np.zeros(3), np.array([1.0, 0, 0]), np.zeros((0, 2))) == -1


def test_pixel_rays_invert_the_projection_with_distortion():
    intr = CameraIntrinsics(320, 240, 200.0, 190.0, 160.3, 118.7, (-0.2, 0.05, 0.001, -0.002, 0.0))
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), np.ones(50)]) * rng.uniform(1, 5, (50, 1))
    k = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]])
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, np.array(intr.distortion))
    rays = pixel_rays_camera(uv.reshape(-1, 2) + 0.5, intr)  # boxes are continuous pixels
    want = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    assert np.allclose(rays, want, atol=1e-5)


# two rows along x (y = -2 and y = +2), trees every 4 m; the camera flies the alley at y = 0, z = 1.5
TREES = [(i + 10 * row, (4.0 * i, -2.0 + 4.0 * row)) for row in (0, 1) for i in range(4)]
INTR = CameraIntrinsics.from_fov(320, 240, 90.0)
LEFT = np.array(
    [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float
)  # body FLU, camera looks left


def _box(world_from_camera, p, half=4.0):
    pc = np.linalg.inv(world_from_camera) @ np.append(p, 1.0)
    u = INTR.fx * pc[0] / pc[2] + INTR.cx + 0.5
    v = INTR.fy * pc[1] / pc[2] + INTR.cy + 0.5
    return [u - half, v - half, u + half, v + half]


def _fruit():
    """Fruit in the crowns of the left row (y = +2): near each trunk, off it by up to 0.6 m."""
    rng = np.random.default_rng(3)
    out = []
    for tree, (x, y) in TREES[4:]:
        for _ in range(3):
            out.append(
                (
                    tree,
                    np.array(
                        [x + rng.uniform(-0.6, 0.6), y + rng.uniform(-0.5, 0.3), 1.5 + rng.uniform(-0.3, 0.3)]
                    ),
                )
            )
    return out


def _frame(k: int, fruit):
    """Frame k: the camera 2 cm further along the alley; the boxes of the fruit in view, and which."""
    pose = np.eye(4)
    pose[:3, 3] = [1.0 + 0.02 * k, 0.0, 1.5]
    wc = pose @ LEFT
    boxes, trees = [], []
    for tree, p in fruit:
        b = _box(wc, p)
        if b[0] >= 0 and b[2] <= INTR.width and b[1] >= 0 and b[3] <= INTR.height:
            boxes.append(b)
            trees.append(tree)
    n = len(boxes)
    stamp = (k + 1) * 100_000_000
    det = Detections(
        stamp,
        "left",
        np.array(boxes, np.float32).reshape(-1, 4),
        np.full(n, 0.9, np.float32),
        np.zeros(n, np.int32),
    )
    return det, wc, trees, pose


def test_preview_puts_each_confirmed_track_on_its_tree():
    """Every fruit in view in 3 or more frames gets one track, on the trunk it hangs by."""
    fruit = _fruit()
    preview = CountPreview(TREES)
    for k in range(150):
        det, wc, _trees, _pose = _frame(k, fruit)
        preview.update(det, INTR, wc)
    want = _want(fruit, 150)
    assert sum(want.values()) >= 6  # fruit of at least two trees came into view
    assert preview.per_tree() == want and preview.count == sum(want.values())


def _want(fruit, frames: int) -> dict[str, int]:
    """Per tree, the fruit that were in view in at least 3 frames (a track is confirmed on its second)."""
    seen = np.zeros(len(fruit), int)
    for k in range(frames):
        _det, _wc, trees, pose = _frame(k, fruit)
        for i, (_t, p) in enumerate(fruit):
            b = _box(pose @ LEFT, p)
            seen[i] += b[0] >= 0 and b[2] <= INTR.width and b[1] >= 0 and b[3] <= INTR.height
    out = {str(t): 0 for t, _ in TREES}
    for (tree, _p), n in zip(fruit, seen):
        out[str(tree)] += int(n >= 3)
    return out


class _Feed(Actor):
    det = Output(Detections)
    frames = Output(RgbFrame)
    odom = Output(Odometry)

    async def run(self):
        fruit = _fruit()
        blank = np.zeros((INTR.height, INTR.width, 3), np.uint8)
        for k in range(120):
            det, _wc, _trees, pose = _frame(k, fruit)
            await self.clock.sleep_until(det.stamp_ns)
            still = np.zeros(3)
            await self.odom.send(
                Odometry(det.stamp_ns, pose[:3, 3].copy(), np.array([1.0, 0, 0, 0]), still, still)
            )
            await self.frames.send(RgbFrame(det.stamp_ns, "left", blank, INTR, LEFT))
            await self.det.send(det)


class _Sink(Actor):
    inp = Input(FruitCount)

    def __init__(self, name):
        super().__init__(name)
        self.got = []

    async def on_inp(self, msg):
        self.got.append(msg)


def test_preview_actor_publishes_at_most_once_a_second_and_never_final():
    g = Graph("preview")
    g.add(_Feed("feed"))
    g.add(CountPreviewActor("preview", TREES, period_s=1.0))
    sink = g.add(_Sink("sink"))
    g.connect("feed.odom", "preview.odometry", Policy.LATEST)
    g.connect("feed.frames", "preview.frames", Policy.LATEST)
    g.connect("feed.det", "preview.detections", Policy.BLOCK, 16)
    g.connect("preview.count", "sink.inp", Policy.BLOCK, 16)
    asyncio.run(g.run(SimClock(), duration_s=8.0))
    got = sink.got
    assert got and not any(c.final for c in got)
    stamps = np.array([c.stamp_ns for c in got])
    assert np.all(np.diff(stamps) >= 1_000_000_000)
    assert got[-1].count > 0 and sum(got[-1].per_tree.values()) == got[-1].count
    assert set(got[-1].per_tree) == {str(t) for t, _ in TREES}
    assert all(got[-1].per_tree[str(t)] == 0 for t, _ in TREES[:4])  # nothing on the row behind
