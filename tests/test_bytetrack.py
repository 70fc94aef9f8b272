"""ByteTrack's known behaviours, on scenes whose true identities are known."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.messages import Detections, Tracks
from actors.tracker.actor import TrackerActor
from actors.tracker.bytetrack import (
    BoxKalman,
    ByteTrackConfig,
    ByteTracker,
    assign,
    iou_matrix,
    nested_duplicates,
    xyah_to_xyxy,
    xyxy_to_xyah,
)
from runtime import Actor, Graph, Input, Output, Policy, SimClock


def box(cx, cy, w=40.0, h=40.0):
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def ids_of(tracks):
    return [t.track_id for t in tracks]


def test_iou_and_box_conversions_against_hand_values():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]])
    np.testing.assert_allclose(iou_matrix(a, b), [[50 / 150, 0.0, 1.0]])
    xyah = xyxy_to_xyah(np.array([10, 20, 50, 40]))
    np.testing.assert_allclose(xyah, [[30, 30, 2.0, 20]])
    np.testing.assert_allclose(xyah_to_xyxy(xyah), [[10, 20, 50, 40]])


def test_assign_is_optimal_and_gated():
    cost = np.array([[0.1, 0.2], [0.15, 0.9]])
    pairs, ur, uc = assign(cost, 0.5)
    assert sorted(pairs) == [(0, 1), (1, 0)] and ur == [] and uc == []  # 0.35 beats 0.1 + 0.9
    pairs, ur, uc = assign(np.array([[0.6, 0.7]]), 0.5)
    assert pairs == [] and ur == [0] and uc == [0, 1]


def test_nested_duplicates_drop_a_second_box_on_part_of_one_fruit():
    """Half a fruit boxed inside the whole (IoU 0.5, which NMS at 0.45-0.5 keeps) goes; a neighbour
    touching it stays; a better small box inside a large weak one removes the large one."""
    whole, half, neighbour = box(100, 100, 20, 20), np.array([90.0, 90, 100, 110]), box(121, 100, 20, 20)
    assert iou_matrix(whole[None], half[None])[0, 0] == pytest.approx(0.5)
    keep = nested_duplicates(np.stack([whole, half, neighbour]), np.array([0.6, 0.5, 0.4]), 0.6)
    assert keep.tolist() == [True, False, True]
    keep = nested_duplicates(np.stack([whole, half]), np.array([0.3, 0.7]), 0.6)
    assert keep.tolist() == [False, True]
    assert nested_duplicates(np.zeros((0, 4)), np.zeros(0), 0.6).shape == (0,)


_boxes = st.lists(
    st.tuples(*[st.floats(0, 200)] * 2, *[st.floats(1, 60)] * 2, st.floats(0.01, 1.0)), max_size=12
)


@settings(max_examples=60, deadline=None)
@given(_boxes)
def test_nested_duplicates_against_brute_force(rows):
    """Kept boxes never nest in each other; each dropped box nests in a kept one that scores higher."""
    b = np.array([[x, y, x + w, y + h] for x, y, w, h, _ in rows]).reshape(-1, 4)
    s = np.array([r[4] for r in rows])
    keep = nested_duplicates(b, s, 0.6)

    def nested(i, j):
        ix = max(0.0, min(b[i, 2], b[j, 2]) - max(b[i, 0], b[j, 0]))
        iy = max(0.0, min(b[i, 3], b[j, 3]) - max(b[i, 1], b[j, 1]))
        area = [(b[k, 2] - b[k, 0]) * (b[k, 3] - b[k, 1]) for k in (i, j)]
        return ix * iy >= 0.6 * min(area)

    kept = np.flatnonzero(keep)
    assert not any(nested(i, j) for i in kept for j in kept if i < j)
    for j in np.flatnonzero(~keep):
        assert any(nested(i, j) and s[i] >= s[j] for i in kept)


def test_kalman_learns_constant_velocity():
    kf = BoxKalman(1 / 20, 1 / 160)
    mean, cov = kf.initiate(np.array([100.0, 50.0, 1.0, 40.0]))
    for k in range(1, 40):
        mean, cov = kf.predict(mean[None], cov[None])
        mean, cov = mean[0], cov[0]
        mean, cov = kf.update(mean, cov, np.array([100.0 + 3 * k, 50.0 - 2 * k, 1.0, 40.0]))
    np.testing.assert_allclose(mean[4:6], [3.0, -2.0], atol=0.05)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_low_score_detection_keeps_a_track_alive():
    scores = [0.9] * 5 + [0.3] * 8 + [0.9] * 5  # an occlusion: the detector is unsure for 8 frames
    byte = ByteTracker(ByteTrackConfig(track_buffer=2))
    out = [byte.update(box(100 + 4 * k, 100)[None], [s]) for k, s in enumerate(scores)]
    assert all(len(o) == 1 for o in out)
    assert {o[0].track_id for o in out} == {1}
    # without the second association (low detections ignored), the track is lost through the gap
    no_byte = ByteTracker(ByteTrackConfig(track_buffer=2, low_thresh=0.4))
    out2 = [no_byte.update(box(100 + 4 * k, 100)[None], [s]) for k, s in enumerate(scores)]
    assert all(len(o) == 0 for o in out2[5:13])
    assert out2[13] == [] and out2[14][0].track_id != 1  # back as a new track (confirmed a frame later)


def test_missing_track_comes_back_with_its_id():
    tracker = ByteTracker(ByteTrackConfig(track_buffer=30))
    seen = {}
    for k in range(30):
        cx = 100 + 5 * k  # moving right at 5 px / frame; hidden for frames 10..15
        dets = np.zeros((0, 4)) if 10 <= k < 16 else box(cx, 200)[None]
        other = box(400, 100 + 2 * k)[None]
        out = tracker.update(np.concatenate([dets, other]), [0.9] * (len(dets) + 1))
        for t in out:
            seen.setdefault(k, {})[t.track_id] = t.box_xyxy
    ids_before = {i for k in range(10) for i in seen[k] if seen[k][i][0] < 350}
    ids_after = {i for k in range(16, 30) for i in seen[k] if seen[k][i][0] < 350}
    assert ids_before == ids_after and len(ids_before) == 1
    assert all(len(seen[k]) == 1 for k in range(10, 16))  # only the other box meanwhile
    assert tracker._next_id == 3  # exactly two tracks were ever made


def test_track_buffer_bounds_how_long_a_track_waits():
    tracker = ByteTracker(ByteTrackConfig(track_buffer=5))
    first = tracker.update(box(100, 100)[None], [0.9])[0].track_id
    for _ in range(7):
        tracker.update(np.zeros((0, 4)), [])
    assert tracker.lost == []  # removed after 5 frames
    again = tracker.update(box(100, 100)[None], [0.9])
    tracker.update(box(100, 100)[None], [0.9])
    assert again == [] or again[0].track_id != first
    assert tracker.tracked[0].track_id != first


def test_clutter_never_starts_a_track():
    rng = np.random.default_rng(0)
    tracker = ByteTracker()
    for _ in range(60):
        k = int(rng.integers(0, 20))
        xy = rng.uniform(0, 600, (k, 2))
        boxes = np.concatenate([xy, xy + rng.uniform(10, 60, (k, 2))], axis=1)
        # clutter at scores up to 0.1, plus steady weak boxes below the new-track threshold (0.6)
        steady = np.array([box(300, 300), box(100, 500)])
        out = tracker.update(
            np.concatenate([boxes, steady]), np.concatenate([rng.uniform(0, 0.1, k), [0.55, 0.3]])
        )
        assert out == []
    assert tracker._next_id == 1 and tracker.tracked == [] and tracker.lost == []


def test_new_track_is_confirmed_on_its_second_frame():
    tracker = ByteTracker()
    tracker.update(np.zeros((0, 4)), [])
    assert tracker.update(box(50, 50)[None], [0.8]) == []  # unconfirmed
    assert ids_of(tracker.update(box(52, 50)[None], [0.8])) == [1]
    # an unconfirmed track that is not seen again is dropped
    tracker.update(np.array([box(52, 50), box(300, 300)]), [0.8, 0.8])
    tracker.update(box(52, 50)[None], [0.8])
    assert [t.track_id for t in tracker.tracked] == [1] and tracker.lost == []


def test_moving_boxes_keep_their_identities():
    """Twelve fruit drift across the image (a flight past a tree), with jitter, dropouts and clutter."""
    rng = np.random.default_rng(7)
    n, frames = 12, 120
    grid = np.array([(700 + 150 * (i % 4), 100 + 200 * (i // 4)) for i in range(n)], float)
    start = grid + rng.uniform(-40, 40, (n, 2))  # apart, as fruit on one side of a tree are
    size = rng.uniform(30, 50, n)
    truth_of_track: dict[int, set[int]] = {}
    tracks_of_truth: dict[int, set[int]] = {i: set() for i in range(n)}
    tracker = ByteTracker()
    for k in range(frames):
        centres = start + np.array([-6.0 * k, 2 * np.sin(k / 5)])  # 6 px / frame to the left
        boxes, scores, who = [], [], []
        for i in range(n):
            if not (0 < centres[i, 0] < 1280) or rng.random() < 0.1:
                continue
            jit = rng.normal(0, 1.0, 4)
            boxes.append(box(*centres[i], size[i], size[i]) + jit)
            scores.append(rng.uniform(0.3, 0.95))
            who.append(i)
        for _ in range(3):  # clutter
            xy = rng.uniform(0, 1200, 2)
            boxes.append(np.concatenate([xy, xy + 30]))
            scores.append(rng.uniform(0.0, 0.1))
            who.append(-1)
        boxes = np.array(boxes)
        for t in tracker.update(boxes, np.array(scores)):
            j = int(np.argmax(iou_matrix(t.box_xyxy[None], boxes)[0]))
            assert who[j] >= 0  # never a track on clutter
            truth_of_track.setdefault(t.track_id, set()).add(who[j])
            tracks_of_truth[who[j]].add(t.track_id)
    assert all(len(v) == 1 for v in truth_of_track.values())  # no track ever jumps between fruit
    assert all(len(v) >= 1 for v in tracks_of_truth.values())  # every fruit is tracked
    # a fruit changes id only when it is lost before its velocity is known (a dropout, then weak
    # scores): rare, and bounded
    assert sum(len(v) for v in tracks_of_truth.values()) <= n + 2


def test_config_is_checked():
    with pytest.raises(ValueError, match="low_thresh < track_thresh"):
        ByteTrackConfig(track_thresh=0.1, low_thresh=0.2)


class _Dets(Actor):
    out = Output(Detections)

    def __init__(self, name, dets):
        super().__init__(name)
        self.dets = dets

    async def run(self):
        for d in self.dets:
            await self.clock.sleep_until(d.stamp_ns)
            await self.out.send(d)
        await self.clock.sleep_until(self.dets[-1].stamp_ns + 100_000_000)


class _Sink(Actor):
    inp = Input(Tracks)

    def __init__(self, name):
        super().__init__(name)
        self.got = []

    async def on_inp(self, msg):
        self.got.append(msg)


def test_tracker_actor_per_camera():
    dets = []
    for k in range(6):
        for cam, x in (("left", 100), ("right", 500)):
            b = box(x + 3 * k, 100)[None].astype(np.float32)
            dets.append(
                Detections(1_000_000 * (k + 1), cam, b, np.array([0.9], np.float32), np.array([0], np.int32))
            )
    g = Graph("trk")
    g.add(_Dets("det", dets))
    g.add(TrackerActor("tracker"))
    sink = g.add(_Sink("sink"))
    g.connect("det.out", "tracker.detections", Policy.BLOCK, capacity=64)
    g.connect("tracker.tracks", "sink.inp", Policy.BLOCK, capacity=64)
    asyncio.run(g.run(SimClock(), duration_s=1.0))
    assert [(m.stamp_ns, m.camera) for m in sink.got] == [(d.stamp_ns, d.camera) for d in dets]
    for m in sink.got:
        assert m.track_ids.tolist() == [1]  # each camera has its own tracker and ids
        assert m.boxes_xyxy.shape == (1, 4) and m.scores.dtype == np.float32
