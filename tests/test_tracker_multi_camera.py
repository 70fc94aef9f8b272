"""The multi-camera tracker adapter that the tracker actor and the post-flight count share."""

from __future__ import annotations

import numpy as np
import pytest

from actors.messages import Detections
from actors.tracker.bytetrack import ByteTrackConfig, ByteTracker
from actors.tracker.multi_camera import MultiCameraTracker, frame_rate_hz


def box(cx, cy, w=40.0, h=40.0):
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], np.float32)


def dets(stamp, cam, boxes, scores, classes=None):
    b = np.array(boxes, np.float32).reshape(-1, 4)
    c = np.zeros(len(b), np.int32) if classes is None else np.array(classes, np.int32)
    return Detections(stamp, cam, b, np.array(scores, np.float32), c)


def test_each_camera_is_tracked_alone_after_the_class_filter():
    """Interleaved cameras give the same tracks as one plain ByteTracker per camera fed only fruit boxes."""
    adapter = MultiCameraTracker(class_ids=(0,))
    plain = {"left": ByteTracker(), "right": ByteTracker()}
    for k in range(8):
        for cam, x in (("left", 100.0), ("right", 400.0)):
            fruit = [box(x + 4 * k, 100), box(x + 100, 200 - 2 * k)]
            other = box(x + 50, 300)  # a class the count does not want, right beside the fruit
            got = adapter.update(dets(k * 100, cam, [*fruit, other], [0.9, 0.8, 0.95], [0, 0, 1]))
            want = plain[cam].update(np.stack(fruit), np.array([0.9, 0.8], np.float32))
            assert got.camera == cam and got.stamp_ns == k * 100
            assert got.track_ids.tolist() == [t.track_id for t in want]
            np.testing.assert_allclose(got.boxes_xyxy, np.array([t.box_xyxy for t in want]).reshape(-1, 4))
            assert got.boxes_xyxy.dtype == np.float32 and got.track_ids.dtype == np.int64


def test_nested_boxes_are_one_fruit_only_when_asked():
    whole, part = box(200, 200), np.array([180, 180, 200, 200], np.float32)  # a quarter, inside
    ids = {}
    for share in (None, 0.6):
        t = MultiCameraTracker(nested_share=share)
        for k in range(4):
            out = t.update(dets(k, "c", [whole + 2 * k, part + 2 * k], [0.9, 0.7]))
        ids[share] = out.track_ids.tolist()
    assert len(ids[None]) == 2 and len(ids[0.6]) == 1


def test_history_holds_every_view_of_a_confirmed_track():
    """A track started after the first frame is held unconfirmed for a frame: `update` does not report it
    there, `history` does; frames with nothing in them are listed empty."""
    t = MultiCameraTracker()
    reported = {}
    for k in range(6):
        boxes = [] if k in (0, 1) else [box(100 + 3 * k, 100)]
        out = t.update(dets(10 * k, "c", boxes, [0.9] * len(boxes)))
        reported[10 * k] = out.track_ids.tolist()
    hist = t.history()
    assert sorted(hist) == [("c", 10 * k) for k in range(6)]
    assert reported[20] == [] and hist[("c", 20)].track_ids.tolist() == [1]
    for k in range(3, 6):
        assert hist[("c", 10 * k)].track_ids.tolist() == reported[10 * k] == [1]
        np.testing.assert_allclose(hist[("c", 10 * k)].boxes_xyxy[0], box(100 + 3 * k, 100))
    assert hist[("c", 0)].track_ids.size == 0 and hist[("c", 0)].boxes_xyxy.shape == (0, 4)


def test_a_cameras_frame_rate_sets_how_long_a_lost_track_is_kept():
    """ByteTrack keeps a lost track for `track_buffer` frames at 30 Hz, so fewer frames at a lower rate."""
    cfg = ByteTrackConfig(track_buffer=30)
    ids = {}
    for rate in (None, 5.0):
        t = MultiCameraTracker(cfg, frame_rates_hz=None if rate is None else {"c": rate})
        seen = []
        for k in range(30):
            boxes = [box(100, 100)] if k < 5 or k >= 20 else []  # gone for 15 frames
            seen.append(t.update(dets(k, "c", boxes, [0.9] * len(boxes))).track_ids.tolist())
        ids[rate] = seen[-1]
    assert ids[None] == [1]  # within 30 frames: the same fruit
    assert ids[5.0] != [1] and len(ids[5.0]) == 1  # 15 frames is past 5 at 5 Hz: a new track


def test_frame_rate_from_stamps():
    assert frame_rate_hz([0, 66_666_667, 133_333_333, 200_000_000]) == pytest.approx(15.0, rel=1e-6)
    assert frame_rate_hz([5]) == 30.0 and frame_rate_hz([5, 5]) == 30.0
