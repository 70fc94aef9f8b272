"""The count preview actor: the detector's stream in, the fruit tracks confirmed so far per tree out
(`FruitCount` with `final` False) at most once every `period_s` (see preview.py)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from actors.messages import CameraIntrinsics, Detections, FruitCount, Odometry, RgbFrame
from actors.tracker.bytetrack import ByteTrackConfig
from actors.tracker.preview import CountPreview
from runtime import Actor, Input, Output, s_to_ns


def _world_from_body(o: Odometry) -> np.ndarray:
    m = np.eye(4)
    w, x, y, z = np.asarray(o.orientation_wxyz, float)
    m[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    m[:3, 3] = o.position_m
    return m


class CountPreviewActor(Actor):
    detections = Input(Detections, "the detector's boxes, in frame order per camera")
    frames = Input(RgbFrame, "camera frames, for their intrinsics and extrinsics only (wire latest)")
    odometry = Input(Odometry, "the current pose estimate (wire latest)")
    count = Output(FruitCount, "the preview, final False")

    def __init__(
        self,
        name: str,
        trees: Sequence[tuple[int, tuple[float, float]]],
        tracker: ByteTrackConfig | None = None,
        class_ids: tuple[int, ...] | None = None,
        nested_share: float | None = None,
        period_s: float = 1.0,
    ) -> None:
        """`trees`: (tree id, trunk (x, y) in metres) of the mission."""
        super().__init__(name)
        self.preview = CountPreview(trees, tracker, class_ids, nested_share)
        self.period_ns = s_to_ns(period_s)
        self.cameras: dict[str, tuple[CameraIntrinsics, np.ndarray]] = {}
        self.pose: Odometry | None = None
        self._next_ns: int | None = None
        self._sent: tuple[int, dict] | None = None

    async def on_frames(self, f: RgbFrame) -> None:
        self.cameras[f.camera] = (f.intrinsics, np.asarray(f.body_from_camera, float))

    async def on_odometry(self, o: Odometry) -> None:
        self.pose = o

    async def on_detections(self, d: Detections) -> None:
        cam = self.cameras.get(d.camera)
        wc = None
        if cam is not None and self.pose is not None:
            wc = _world_from_body(self.pose) @ cam[1]
        self.preview.update(d, cam[0] if cam else None, wc)
        now = self.clock.now_ns()
        if self._next_ns is not None and now < self._next_ns:
            return
        now_state = (self.preview.count, self.preview.per_tree())
        if now_state == self._sent:
            return  # unchanged: the retained message already says so
        self._next_ns, self._sent = now + self.period_ns, now_state
        await self.count.send(FruitCount(now, now_state[0], now_state[1], False))
