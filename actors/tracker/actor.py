"""The tracker actor: detections in, the tracks matched in that frame out (one tracker per camera)."""

from __future__ import annotations

from actors.messages import Detections, Tracks
from actors.tracker.bytetrack import ByteTrackConfig
from actors.tracker.multi_camera import MultiCameraTracker
from runtime import Actor, Input, Output


class TrackerActor(Actor):
    detections = Input(Detections, "per-frame boxes, in frame order per camera")
    tracks = Output(Tracks, "confirmed tracks matched in that frame")

    def __init__(
        self,
        name: str,
        config: ByteTrackConfig | None = None,
        class_ids: tuple[int, ...] | None = None,
        nested_share: float | None = None,
    ):
        """`class_ids`: track only these classes (None: all); `nested_share`: drop boxes nested this much
        in a better one (None, the default: every box is tracked)."""
        super().__init__(name)
        self.tracker = MultiCameraTracker(config, class_ids, nested_share)

    async def on_detections(self, det: Detections) -> None:
        await self.tracks.send(self.tracker.update(det))
