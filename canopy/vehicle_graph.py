"""The vehicle's actor graph, the same in a simulated flight and on the RB5.

What differs between the two is only where the sensor streams come from (rendered, or a D455 and
a camera) and what the autopilot link talks to (the simulated flight controller over an in-memory
link, or PX4 over a serial port); both are arguments here. The flight log is wired the same way in
both (`add_recorder`); each names the streams it records.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from actors.autopilot.actor import AutopilotLink
from actors.autopilot.protocol import AutopilotConfig
from actors.controller.actor import ControllerActor
from actors.controller.geometric import ControllerConfig
from actors.estimator.actor import Estimator
from actors.estimator.vio import VioConfig
from actors.flight_manager.actor import FlightManagerActor
from actors.flight_manager.manager import ManagerConfig
from actors.mission import Mission
from actors.planner.actor import PlannerActor
from actors.planner.rappids import PlannerConfig
from actors.reconstruction.flight_data import TreeRef
from actors.recorder.actor import Recorder, connect_recorder
from actors.tracker.multi_camera import FRUIT_NESTED_SHARE, FRUIT_TRACKING
from actors.tracker.preview_actor import CountPreviewActor
from runtime import Graph, GraphError, RestartPolicy, WallClock, s_to_ns
from runtime.bytelink import ByteLink

if TYPE_CHECKING:  # the count needs the recon extra (pycolmap); the vehicle graph imports it only to count
    from actors.reconstruction.actor import ReconstructionActor
    from actors.reconstruction.count import CountConfig


@dataclass(frozen=True)
class SensorPorts:
    """Output ports ("actor.port") of the sensor streams the vehicle graph consumes."""

    imu: str | None = None
    stereo: str | None = None
    depth: str | None = None
    rgb: str | None = None
    truth: str | None = None  # the simulator's true odometry (estimator mode "truth")


@dataclass(frozen=True)
class VehicleSettings:
    estimator_mode: str = "vio"
    vio: VioConfig = field(default_factory=VioConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    manager: ManagerConfig = field(default_factory=ManagerConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    estimate_deadline_s: float = 0.5  # a staler estimate is a fault: hover, then land
    odometry_rate_hz: float = 100.0  # the estimator's output rate
    velocity_jumps: tuple = ()  # (stamp_ns, m/s) injected into the VIO's state (simulated faults only)


def add_vehicle(
    graph: Graph,
    mission: Mission,
    sensors: SensorPorts,
    settings: VehicleSettings | None = None,
    link: ByteLink | None = None,
    autopilot: AutopilotLink | None = None,
    restart: RestartPolicy | None = None,
) -> dict[str, object]:
    """Add estimator, planner, controller, autopilot link and flight manager; returns them by role.

    `autopilot`: an autopilot link actor named "autopilot" built by the caller (the daemon's, with
    TIMESYNC) instead of one from `settings.autopilot` and `link`. `restart`: every actor's policy.
    """
    s = settings or VehicleSettings()
    origin = np.asarray(mission.origin_m, float)
    est = graph.add(
        Estimator(
            "estimator",
            s.estimator_mode,
            origin,
            mission.origin_yaw_rad,
            odometry_rate_hz=s.odometry_rate_hz,
            vio=s.vio,
            velocity_jumps=s.velocity_jumps,
        ),
        restart,
    )
    speed = mission.cruise_speed_mps(s.planner.max_speed_mps)  # a mission planned slower is flown slower
    planner = graph.add(
        PlannerActor("planner", mission.waypoints_m, replace(s.planner, max_speed_mps=speed)), restart
    )
    controller = graph.add(ControllerActor("controller", s.controller), restart)
    autopilot = graph.add(autopilot or AutopilotLink("autopilot", s.autopilot, link=link), restart)
    manager = graph.add(
        FlightManagerActor(
            "manager", mission.waypoints_m, mission.height_m, s.manager, mission.origin_yaw_rad
        ),
        restart,
    )
    if sensors.imu:
        graph.connect(sensors.imu, "estimator.imu", policy="drop_oldest", capacity=256)
    if sensors.stereo:
        graph.connect(sensors.stereo, "estimator.stereo", policy="drop_oldest", capacity=2)
    if sensors.truth:
        graph.connect(sensors.truth, "estimator.truth", policy="drop_oldest", capacity=16)
    graph.connect(
        "autopilot.fc_odometry", "estimator.external", policy="drop_oldest", capacity=16, feedback=True
    )
    if sensors.depth:
        graph.connect(sensors.depth, "planner.depth", policy="latest")
    for dst in ("planner.odom", "controller.odom", "manager.odometry"):
        graph.connect(
            "estimator.odometry",
            dst,
            policy="drop_oldest" if dst == "planner.odom" else "latest",
            capacity=32,
        )
    graph.connect("estimator.odometry", "autopilot.odometry", policy="latest")
    graph.connect("planner.trajectory", "manager.proposal", policy="drop_oldest", capacity=4)
    graph.connect("manager.trajectory", "controller.trajectory", policy="latest")
    graph.connect("controller.setpoint", "autopilot.setpoint", policy="latest")
    graph.connect("manager.request", "autopilot.request", policy="block", capacity=8)
    graph.connect("manager.pilot_text", "autopilot.pilot_text", policy="drop_oldest", capacity=16)
    graph.connect("autopilot.state", "manager.fc_state", policy="drop_oldest", capacity=16, feedback=True)
    graph.connect("autopilot.state", "controller.fc_state", policy="drop_oldest", capacity=16, feedback=True)
    graph.connect("estimator.events", "manager.alerts", policy="drop_oldest", capacity=16)
    # the VIO levels itself on init_s of IMU at rest before its first estimate
    startup_s = s.vio.init_s if s.estimator_mode == "vio" else 0.0
    graph.watch("manager.odometry", s.estimate_deadline_s, startup_s=startup_s)
    graph.on_failsafe(manager.failsafe)
    return {
        "estimator": est,
        "planner": planner,
        "controller": controller,
        "autopilot": autopilot,
        "manager": manager,
    }


def add_recorder(
    graph: Graph,
    path: str | os.PathLike,
    sources: Mapping[str, str | Sequence[str] | None],
    capacity: Mapping[str, int] | None = None,
    **options: Any,
) -> Recorder:
    """Add the recorder ("recorder") of `sources`: each stream (a recorder port) -> the output or outputs
    ("actor.port", already in the graph) that feed it, or None (not recorded).

    Each is connected with `block` (the log must not lose data), in the order given, with a queue of
    64 unless `capacity` names the stream; a stream's message type is that of its first output.
    `options` go to `Recorder` (chunking, images, disk guard, metadata).
    """
    feeds = {k: [v] if isinstance(v, str) else list(v) for k, v in sources.items() if v}
    streams = {k: _output_type(graph, srcs[0]) for k, srcs in feeds.items()}
    recorder = graph.add(Recorder("recorder", path, streams, **options))
    for stream, srcs in feeds.items():
        for src in srcs:
            connect_recorder(graph, "recorder", {stream: src}, (capacity or {}).get(stream, 64))
    return recorder


def _output_type(graph: Graph, ref: str) -> type:
    actor, _, port = ref.partition(".")
    out = graph.actors[actor].outputs.get(port) if actor in graph.actors else None
    if out is None:
        raise GraphError(f"graph {graph.name}: no output {ref!r} to record")
    return out.msg_type


def add_post_flight_count(
    graph: Graph,
    log_path: str | Path,
    trees: list[TreeRef],
    config: CountConfig | None = None,
    out_dir: str | Path | None = None,
    count_to: str | None = None,
    events_to: str | None = None,
) -> ReconstructionActor:
    """The post-flight graph's reconstruction actor, counting from the closed log `log_path` (outputs
    beside it unless `out_dir`); its final count goes to `count_to` and its events to `events_to`
    ("actor.port", e.g. the telemetry's)."""
    from actors.reconstruction.actor import ReconstructionActor  # the recon extra: only when counting

    recon = graph.add(ReconstructionActor("reconstruction", log_path, trees, config, out_dir))
    if count_to:
        graph.connect("reconstruction.count", count_to, policy="block", capacity=4)
    if events_to:
        graph.connect("reconstruction.events", events_to, policy="drop_oldest", capacity=256)
    return recon


def add_count_preview(
    graph: Graph,
    trees: list[TreeRef],
    detections: str,
    frames: str,
    odometry: str,
    count_to: str | None = None,
    period_s: float = 1.0,
):
    """The in-flight count preview on the detector's stream ("actor.port" of detections, camera frames
    for their calibration, and the pose estimate), tracking as the post-flight count does; its
    `final: false` counts go to `count_to` (the telemetry's count input)."""
    trunks = [(t.tree_id, t.trunk_xy_m) for t in trees]
    preview = graph.add(
        CountPreviewActor("preview", trunks, FRUIT_TRACKING, None, FRUIT_NESTED_SHARE, period_s)
    )
    graph.connect(detections, "preview.detections", policy="drop_oldest", capacity=32)
    graph.connect(frames, "preview.frames", policy="latest")
    graph.connect(odometry, "preview.odometry", policy="latest")
    if count_to:
        graph.connect("preview.count", count_to, policy="drop_oldest", capacity=16)
    return preview


async def run_post_flight(graph: Graph, recon: ReconstructionActor, linger_s: float = 0.3) -> None:
    """Run the post-flight graph on the wall clock until the count is made, then `linger_s` more (a few
    telemetry ticks, so that the final count is queued to send before telemetry stops)."""
    clock = WallClock(workers=1)

    def started(_g: Graph) -> None:
        async def stop_when_counted() -> None:
            while not recon.done:
                await clock.sleep(s_to_ns(0.1))
            await clock.sleep(s_to_ns(linger_s))
            graph.request_stop()

        clock.spawn(stop_when_counted(), "post-flight")

    try:
        await graph.run(clock, seed=0, on_started=started)
    finally:
        clock.close()
