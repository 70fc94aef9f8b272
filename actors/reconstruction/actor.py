"""The reconstruction actor: collects a flight's frames, detections and odometry, counts after landing.

On an `Event` of kind "landed" (or "flight_end", "count") it runs the post-flight count off the event
loop and publishes the final `FruitCount`; with `out_dir` it also writes the count's files there.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from actors.messages import Detections, Event, FruitCount, Odometry, RgbFrame
from actors.reconstruction.count import CountConfig, CountError, count_flight
from actors.reconstruction.flight_data import CameraInfo, FlightData, FrameRef, TreeRef
from actors.reconstruction.outputs import write_outputs
from runtime import Actor, Input, Output

COUNT_EVENTS = ("landed", "flight_end", "count")


class ReconstructionActor(Actor):
    frames = Input(RgbFrame, "camera frames: stamps and camera config (pixels only if keep_images)")
    detections = Input(Detections, "the detector's boxes per frame")
    odometry = Input(Odometry, "the estimator's poses")
    events = Input(Event, "a 'landed' event starts the count")
    count = Output(FruitCount, "the final count, once per flight")
    failures = Output(Event, "a count that could not be made")

    def __init__(
        self,
        name: str,
        trees: list[TreeRef],
        config: CountConfig | None = None,
        out_dir: str | Path | None = None,
        keep_images: bool = False,
        detect: Callable | None = None,
    ) -> None:
        super().__init__(name)
        self.trees = list(trees)
        self.config = config or CountConfig()
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.keep_images = keep_images
        self.detect = detect  # used only when no detections arrive (then keep_images must be on)
        self.cameras: dict[str, CameraInfo] = {}
        self.frame_refs: list[FrameRef] = []
        self.dets: dict[tuple[str, int], Detections] = {}
        self.odom: list[Odometry] = []
        self.result = None

    async def on_frames(self, f: RgbFrame) -> None:
        if f.camera not in self.cameras:
            self.cameras[f.camera] = CameraInfo(f.camera, f.intrinsics, np.asarray(f.body_from_camera))
        image = f.image if self.keep_images else None
        load = (lambda image=image: image) if image is not None else None
        self.frame_refs.append(FrameRef(f.stamp_ns, f.camera, load, f"{f.camera}/{f.stamp_ns}"))

    async def on_detections(self, d: Detections) -> None:
        self.dets[(d.camera, d.stamp_ns)] = d

    async def on_odometry(self, o: Odometry) -> None:
        self.odom.append(o)

    async def on_events(self, e: Event) -> None:
        if e.kind not in COUNT_EVENTS or self.result is not None:
            return
        flight = FlightData(dict(self.cameras), list(self.frame_refs), list(self.odom), self.trees,
                            dict(self.dets) if self.dets or self.detect is None else None)  # fmt: skip
        try:
            self.result = await self.clock.run_blocking(count_flight, flight, self.config, self.detect)
            if self.out_dir is not None:
                await self.clock.run_blocking(write_outputs, self.result, self.out_dir, flight)
        except (CountError, ValueError) as exc:
            await self.failures.send(Event(self.clock.now_ns(), self.name, "count_failed", str(exc), "error"))
            return
        await self.count.send(
            FruitCount(self.clock.now_ns(), self.result.count, dict(self.result.per_tree), True)
        )
