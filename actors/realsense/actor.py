"""The D455 actor: depth, the infrared pair (emitter off by default) and the IMU through pyrealsense2.

librealsense calls back on its own threads; the callback only copies the buffers into a bounded queue
(the frames are recycled after it returns). The actor takes them off the queue in a worker through
`clock.run_blocking`, converts them with `actors.realsense.convert` and merges gyro and accelerometer
with `ImuMerger`. Device timestamps are mapped to the runtime clock by `DeviceClockMapper`.
"""

from __future__ import annotations

import queue
from typing import Any

import numpy as np

from actors.messages import CameraIntrinsics, DepthFrame, Event, ImuSample, StereoFrame
from actors.realsense.convert import (
    DeviceClockMapper,
    body_from_imu_rotation,
    extrinsic_matrix,
    intrinsics_from_rs,
    invert_transform,
    video_messages,
)
from actors.realsense.imu_merge import ImuMerger
from runtime import Actor, Output

_FORWARD = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)


def require_pyrealsense2() -> Any:
    """Import pyrealsense2, or say how to get it."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise RuntimeError(
            "the D455 needs pyrealsense2, which is not installed: pip install 'canopy[realsense]' "
            f"(or set cameras.d455.enabled = false in the vehicle file) [{exc}]"
        ) from None
    return rs


class D455Actor(Actor):
    depth = Output(DepthFrame, "metres along z, 0 invalid; in the left infrared camera")
    stereo = Output(StereoFrame, "rectified infrared pair, y8")
    imu = Output(ImuSample, "gyro rate, accelerometer interpolated, body FLU")
    events = Output(Event, "device opened, frames dropped")

    def __init__(
        self,
        name: str,
        serial: str = "",
        width_px: int = 848,
        height_px: int = 480,
        rate_hz: int = 30,
        gyro_rate_hz: int = 400,
        accel_rate_hz: int = 250,
        emitter: str = "off",
        max_depth_m: float = 6.0,
        body_from_camera=None,
        camera_from_imu=None,
        queue_size: int = 256,
        stereo_binning: int = 1,
        depth_binning: int = 1,
    ) -> None:
        super().__init__(name)
        if emitter not in ("off", "on"):
            raise ValueError(f"d455 {name}: emitter must be 'off' or 'on', got {emitter!r}")
        self.serial = serial
        self.size = (int(width_px), int(height_px))
        self.rate_hz = None  # driven by the device, not by a tick
        self.video_hz = int(rate_hz)
        self.gyro_hz, self.accel_hz = int(gyro_rate_hz), int(accel_rate_hz)
        self.emitter = emitter
        self.max_depth_m = float(max_depth_m)
        self.stereo_binning, self.depth_binning = int(stereo_binning), int(depth_binning)
        self.body_from_camera = np.asarray(
            body_from_camera if body_from_camera is not None else _FORWARD, float
        )
        self.camera_from_imu = None if camera_from_imu is None else np.asarray(camera_from_imu, float)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.mapper = DeviceClockMapper()
        self.merger: ImuMerger | None = None
        self.pipeline = None
        self.intrinsics: CameraIntrinsics | None = None
        self.baseline_m = 0.0
        self.depth_scale_m = 0.001
        self._gyro_stream: Any = None

    # -- device -----------------------------------------------------------------------------
    def _start(self) -> str:
        """Blocking: configure and start the pipeline; returns a description for the event."""
        rs = require_pyrealsense2()
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        w, h = self.size
        cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, self.video_hz)
        cfg.enable_stream(rs.stream.infrared, 1, w, h, rs.format.y8, self.video_hz)
        cfg.enable_stream(rs.stream.infrared, 2, w, h, rs.format.y8, self.video_hz)
        cfg.enable_stream(rs.stream.gyro, rs.format.motion_xyz32f, self.gyro_hz)
        cfg.enable_stream(rs.stream.accel, rs.format.motion_xyz32f, self.accel_hz)
        pipeline = rs.pipeline()
        profile = cfg.resolve(rs.pipeline_wrapper(pipeline))
        device = profile.get_device()
        for sensor in device.query_sensors():
            if sensor.supports(rs.option.global_time_enabled):
                sensor.set_option(rs.option.global_time_enabled, 1)
        depth_sensor = device.first_depth_sensor()
        if depth_sensor.supports(rs.option.emitter_enabled):
            depth_sensor.set_option(rs.option.emitter_enabled, 1 if self.emitter == "on" else 0)
        self.depth_scale_m = float(depth_sensor.get_depth_scale())
        depth_profile = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        ir1 = profile.get_stream(rs.stream.infrared, 1)
        ir2 = profile.get_stream(rs.stream.infrared, 2)
        accel = profile.get_stream(rs.stream.accel)
        i = depth_profile.get_intrinsics()
        self.intrinsics = intrinsics_from_rs(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy, i.coeffs)
        e = ir1.get_extrinsics_to(ir2)
        self.baseline_m = float(np.linalg.norm(e.translation))
        if self.camera_from_imu is None:
            e = depth_profile.get_extrinsics_to(accel)
            self.camera_from_imu = invert_transform(extrinsic_matrix(e.rotation, e.translation))
        body_imu = np.eye(4)
        body_imu[:3, :3] = body_from_imu_rotation(self.body_from_camera, self.camera_from_imu)
        self.merger = ImuMerger(body_imu)
        self._gyro_stream = rs.stream.gyro
        pipeline.start(cfg, self._on_frame)
        self.pipeline = pipeline
        name = device.get_info(rs.camera_info.name)
        serial = device.get_info(rs.camera_info.serial_number)
        sb, db = self.stereo_binning, self.depth_binning
        return (
            f"{name} {serial}: {w}x{h} at {self.video_hz} Hz (infrared out at {w // sb}x{h // sb}, depth "
            f"at {w // db}x{h // db}), baseline {self.baseline_m * 1000:.1f} mm"
        )

    def _on_frame(self, frame: Any) -> None:
        """librealsense's thread: copy out, never block."""
        arrival = self.clock.now_ns()
        try:
            if frame.is_frameset():
                fs = frame.as_frameset()
                d, l, r = fs.get_depth_frame(), fs.get_infrared_frame(1), fs.get_infrared_frame(2)
                if not (d and l and r):
                    return
                item = (
                    "video",
                    arrival,
                    d.get_timestamp(),
                    np.asanyarray(d.get_data()).copy(),
                    np.asanyarray(l.get_data()).copy(),
                    np.asanyarray(r.get_data()).copy(),
                )
            elif frame.is_motion_frame():
                m = frame.as_motion_frame()
                v = m.get_motion_data()
                kind = "gyro" if m.get_profile().stream_type() == self._gyro_stream else "accel"
                item = (kind, arrival, m.get_timestamp(), (v.x, v.y, v.z))
            else:
                return
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def _take(self) -> list:
        """Blocking (a worker thread): what has arrived, waiting up to 0.2 s for the first item."""
        try:
            items = [self._queue.get(timeout=0.2)]
        except queue.Empty:
            return []
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                return items

    # -- lifecycle ----------------------------------------------------------------------------
    async def setup(self) -> None:
        if self.pipeline is None:
            text = await self.clock.run_blocking(self._start)
            await self.events.send(Event(self.clock.now_ns(), self.name, "d455_open", text))

    async def teardown(self) -> None:
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline = None

    async def run(self) -> None:
        reported = 0
        while True:
            self.waiting = True  # nothing in hand while the worker waits on the device
            try:
                items = await self.clock.run_blocking(self._take)
            finally:
                self.waiting = False
            for item in items:
                await self.handle_item(item)
            if self.dropped > reported:
                await self.events.send(
                    Event(
                        self.clock.now_ns(),
                        self.name,
                        "d455_dropped",
                        f"{self.dropped} frames dropped",
                        "warning",
                    )
                )
                reported = self.dropped

    async def handle_item(self, item: tuple) -> None:
        """One queued item (video frameset or motion sample) -> messages."""
        kind, arrival, device_ms = item[:3]
        stamp = self.mapper.map(int(round(device_ms * 1e6)), arrival)
        if kind == "video":
            depth, stereo = video_messages(
                stamp,
                item[3],
                item[4],
                item[5],
                self.depth_scale_m,
                self.max_depth_m,
                self.intrinsics,
                self.baseline_m,
                self.body_from_camera,
                self.stereo_binning,
                self.depth_binning,
            )
            await self.depth.send(depth)
            await self.stereo.send(stereo)
            return
        merged = (
            self.merger.add_gyro(stamp, item[3]) if kind == "gyro" else self.merger.add_accel(stamp, item[3])
        )
        for sample in merged:
            await self.imu.send(sample)
