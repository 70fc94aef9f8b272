"""ByteTrack over several cameras: one tracker per camera, with the class and nested-box filters in front.

The tracker actor uses it frame by frame; the post-flight count uses it over a whole flight and then asks
for every confirmed track's boxes in every frame (`history`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from actors.messages import Detections, Tracks
from actors.tracker.bytetrack import ByteTrackConfig, ByteTracker, nested_duplicates

# How fruit are tracked, in flight (the preview) and after it (the count). Fruit boxes are a few pixels
# and move about their own size between frames, so boxes are matched with buffered IoU. The detector
# scores correct boxes on such small fruit well below the 0.5 that ByteTrack's split was tuned to on
# pedestrians, so the split sits lower, and the matching cost is IoU alone: weighting it by scores that
# low would leave most true matches above the gate.
FRUIT_TRACKING = ByteTrackConfig(match_buffer=0.3, track_thresh=0.3, new_track_margin=0.05, fuse_score=False)
FRUIT_NESTED_SHARE = 0.6  # boxes this much inside a better one are the same fruit


def frame_rate_hz(stamps_ns: Sequence[int], default: float = 30.0) -> float:
    """A camera's frame rate from its frame stamps (median interval); `default` with too few frames."""
    if len(stamps_ns) < 2:
        return default
    dt = float(np.median(np.diff(np.array(stamps_ns, dtype=np.int64)))) / 1e9
    return 1.0 / dt if dt > 0 else default


def _tracks(stamp_ns: int, camera: str, rows: list[tuple[int, np.ndarray, float]]) -> Tracks:
    return Tracks(
        stamp_ns,
        camera,
        np.array([r[0] for r in rows], dtype=np.int64),
        np.array([r[1] for r in rows], dtype=np.float32).reshape(-1, 4),
        np.array([r[2] for r in rows], dtype=np.float32),
    )


class MultiCameraTracker:
    """Per-camera ByteTrackers fed each camera's detections in time order.

    `class_ids` keeps only those detector classes (None: all). `nested_share` drops a box that lies this
    much inside a better-scoring one (None: off): a detector can put a second box on the visible part of
    one fruit, and two tracks on one fruit would count it twice. `frame_rates_hz` sets a camera's rate
    (ByteTrack keeps lost tracks for a time, counted in frames); other cameras use the config's.
    """

    def __init__(
        self,
        config: ByteTrackConfig | None = None,
        class_ids: tuple[int, ...] | None = None,
        nested_share: float | None = None,
        frame_rates_hz: Mapping[str, float] | None = None,
    ) -> None:
        self.config = config or ByteTrackConfig()
        self.class_ids = class_ids
        self.nested_share = nested_share
        self.frame_rates_hz = dict(frame_rates_hz or {})
        self.trackers: dict[str, ByteTracker] = {}
        self._stamps: dict[str, list[int]] = {}  # per camera, the stamp of each update (ByteTrack's frame)

    def _tracker(self, camera: str) -> ByteTracker:
        if camera not in self.trackers:
            rate = self.frame_rates_hz.get(camera)
            cfg = self.config if rate is None else replace(self.config, frame_rate_hz=rate)
            self.trackers[camera] = ByteTracker(cfg)
            self._stamps[camera] = []
        return self.trackers[camera]

    def _filtered(self, det: Detections) -> tuple[np.ndarray, np.ndarray]:
        if self.class_ids is None:
            keep = np.ones(len(det.scores), bool)
        else:
            keep = np.isin(det.class_ids, self.class_ids)
        boxes, scores = det.boxes_xyxy[keep], det.scores[keep]
        if self.nested_share is not None and len(scores) > 1:
            keep = nested_duplicates(boxes, scores, self.nested_share)
            boxes, scores = boxes[keep], scores[keep]
        return boxes, scores

    def update(self, det: Detections) -> Tracks:
        """One frame of one camera: the confirmed tracks matched in it."""
        tracker = self._tracker(det.camera)
        self._stamps[det.camera].append(det.stamp_ns)
        matched = tracker.update(*self._filtered(det))
        return _tracks(det.stamp_ns, det.camera, [(t.track_id, t.box_xyxy, t.score) for t in matched])

    def history(self) -> dict[tuple[str, int], Tracks]:
        """Per (camera, stamp) updated so far, every confirmed track's box in that frame, ordered by track
        id, including each track's first frame (which ByteTrack holds unconfirmed, so `update` did not
        report it): to triangulate a fruit, every view of it counts."""
        rows: dict[tuple[str, int], list[tuple[int, np.ndarray, float]]] = {}
        for cam, tracker in self.trackers.items():
            stamps = self._stamps[cam]
            for s in stamps:
                rows.setdefault((cam, s), [])
            for t in tracker.confirmed:
                for frame_id, box, score in t.history:
                    rows[(cam, stamps[frame_id - 1])].append((t.track_id, box, score))
        return {key: _tracks(key[1], key[0], sorted(r, key=lambda x: x[0])) for key, r in rows.items()}
