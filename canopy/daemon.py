"""The onboard daemon: the vehicle's actor graph from its vehicle file, on the wall clock.

`build_daemon_graph` assembles it: the sensors the file chooses (D455 depth, infrared pair and IMU, the
RGB camera through OpenCV, or the flight controller's IMU mapped to our clock by TIMESYNC), the
autopilot link over the configured serial URL, then the vehicle part (estimator, planner, controller,
flight manager) from `canopy.vehicle_graph.add_vehicle`, the same builder the simulated flight uses;
then detector, telemetry and the recorder (`canopy.vehicle_graph.add_recorder`, as in the simulated
flight). Operator commands from telemetry go to the flight manager.

On SIGINT / SIGTERM, `land_and_stop` asks the flight manager to land (`request_land`: airborne it
lands, on the ground it disarms) and waits for it to report "landed" (the flight controller disarmed)
up to `daemon.land_timeout_s` (`disarm_timeout_s` on the ground), and for the last command's
acknowledgement; then the graph stops and the recorder closes the log. It never disarms a vehicle
that is still armed in the air: when the landing times out PX4 stays in its own land mode.
A calibration run (`fly=False`) has no vehicle part: nothing is commanded, a signal just stops it.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from actors.autopilot.protocol import AutopilotConfig
from actors.autopilot.timesync import TimesyncAutopilotLink
from actors.camera.actor import CameraActor
from actors.camera.opencv_camera import CaptureSource
from actors.detector.actor import DetectorActor
from actors.messages import CameraIntrinsics
from actors.mission import Mission, MissionError
from actors.realsense.actor import D455Actor, require_pyrealsense2
from actors.reconstruction.flight_data import TreeRef
from actors.recorder.views import ImageOptions
from actors.telemetry.actor import Telemetry, connect_telemetry
from actors.telemetry.health import graph_health
from actors.telemetry.mqtt import LinkConfig, parse_broker
from canopy.vehicle_config import VehicleConfig, VehicleConfigError, read_secret
from canopy.vehicle_graph import (
    SensorPorts,
    VehicleSettings,
    add_count_preview,
    add_post_flight_count,
    add_recorder,
    add_vehicle,
    run_post_flight,
)
from runtime import Graph, Policy, RestartPolicy, WallClock, s_to_ns

CLEAN_STOPS = ("landed", "disarmed", "no_link", "not_flying")  # outcomes of a stop that exit 0

# --------------------------------------------------------------------------------------- the graph


@dataclass
class DaemonGraph:
    graph: Graph
    config: VehicleConfig
    rates: dict[str, str] = field(default_factory=dict)  # actor -> what paces it, for --dry-run
    notes: list[str] = field(default_factory=list)  # what is not ready to fly
    log_path: Path | None = None
    autopilot: Any = None  # the TimesyncAutopilotLink
    manager: Any = None  # the FlightManagerActor (None in a calibration run)
    trees: list | None = None  # the mission's trees (TreeRef), for the post-flight count per tree
    mission: Mission | None = None  # what it flies (recorded in the log's metadata)


def _pose_or_identity(m) -> np.ndarray:
    """A mount from the file, or the identity until it is calibrated."""
    return np.asarray(m, float) if m is not None else np.eye(4)


def rgb_intrinsics(cfg: VehicleConfig) -> CameraIntrinsics | None:
    rgb = cfg.cameras.rgb
    if None in (rgb.fx_px, rgb.fy_px, rgb.cx_px, rgb.cy_px, rgb.distortion):
        return None
    return CameraIntrinsics(
        rgb.width_px, rgb.height_px, rgb.fx_px, rgb.fy_px, rgb.cx_px, rgb.cy_px, tuple(rgb.distortion)
    )


def readiness(cfg: VehicleConfig, calibration_run: bool = False) -> list[str]:
    """What stops this vehicle from flying: missing calibration, model, secrets (none: ready).

    A calibration run (recording the board for `canopy calibrate`, nothing flies) needs no calibration.
    """
    problems = []
    if not calibration_run and cfg.mission.file is None:
        problems.append(
            f"{cfg.source}: mission.file: not set; the daemon flies a mission "
            "(`canopy study heights` writes one; --calibration-run records without flying)"
        )
    missing = [] if calibration_run else cfg.missing_calibration()
    if missing:
        problems.append(
            f"{cfg.source}: not calibrated, missing {', '.join(missing)} "
            "(run `canopy calibrate --config FILE`)"
        )
    if cfg.detector.enabled and not cfg.resolve(cfg.detector.model_path).is_file():
        problems.append(
            f"{cfg.source}: detector.model_path: {cfg.resolve(cfg.detector.model_path)} does not exist"
        )
    if cfg.cameras.d455.enabled:
        try:
            require_pyrealsense2()
        except RuntimeError as exc:
            problems.append(f"{cfg.source}: cameras.d455.enabled: {exc}")
    if cfg.telemetry.enabled:
        for kind in ("password", "command_token"):
            try:
                read_secret(cfg, kind)
            except VehicleConfigError as exc:
                problems.append(str(exc))
    return problems


def load_mission(cfg: VehicleConfig) -> Mission:
    """The mission of `mission.file`, its start yaw checked against `estimator.initial_yaw_rad`."""
    path = cfg.resolve(cfg.mission.file)
    try:
        mission = Mission.load(path)
    except FileNotFoundError:
        raise VehicleConfigError(f"{cfg.source}: mission.file: {path} does not exist") from None
    except (MissionError, ValueError) as exc:
        raise VehicleConfigError(f"{cfg.source}: mission.file: {exc}") from None  # exc names the file
    yaw = cfg.estimator.initial_yaw_rad
    if yaw != 0.0 and not math.isclose(yaw, mission.origin_yaw_rad, abs_tol=1e-6):
        raise VehicleConfigError(
            f"{cfg.source}: estimator.initial_yaw_rad: {yaw} differs from the mission's origin yaw "
            f"{mission.origin_yaw_rad} ({path}); the vehicle starts at the mission's origin"
        )
    return mission


def vehicle_settings(cfg: VehicleConfig) -> VehicleSettings:
    """`VehicleSettings` for `add_vehicle`: the file's sections are the actors' configs."""
    est = cfg.estimator
    return VehicleSettings(
        estimator_mode=est.mode,
        vio=est.vio,
        odometry_rate_hz=est.odometry_rate_hz,
        planner=cfg.planner,
        controller=cfg.controller,
        autopilot=AutopilotConfig(),  # unused: the daemon passes its own TIMESYNC link
    )


def telemetry_actor(cfg: VehicleConfig, g: Graph) -> Telemetry:
    """The telemetry actor of the vehicle file, reporting `g`'s health."""
    t = cfg.telemetry
    host, port = parse_broker(t.broker)
    secrets = {}
    for kind in ("password", "command_token"):
        try:
            secrets[kind] = read_secret(cfg, kind)
        except VehicleConfigError:
            secrets[kind] = None  # a dry run reports it through readiness()
    return Telemetry(
        "telemetry",
        cfg.vehicle_id,
        LinkConfig(
            host=host,
            port=port,
            username=t.username,
            password=secrets["password"] if t.username is not None else None,
            tls=t.tls,
            tls_ca_file=str(cfg.resolve(t.tls_ca_file)) if t.tls_ca_file else None,
            tls_insecure=t.tls_insecure,
        ),
        command_token=secrets["command_token"] or "",
        state_hz=t.state_hz,
        health=lambda: graph_health(g),
    )


def build_daemon_graph(
    cfg: VehicleConfig,
    log_path: Path | None = None,
    fly: bool = True,
) -> DaemonGraph:
    """The vehicle's graph. Constructs actors only: no device, file or socket is opened until it runs.

    With `fly` and a `mission.file`, the vehicle part comes from `canopy.vehicle_graph.add_vehicle`;
    without (a calibration run, or a file not ready to fly) only the sensors, the autopilot link,
    detector, recorder and telemetry are built, and nothing commands the vehicle.
    """
    g = Graph(f"daemon-{cfg.vehicle_id}")
    out = DaemonGraph(g, cfg, log_path=log_path)
    restart = RestartPolicy(kind="on_failure", max_restarts=5)
    out.autopilot = autopilot_link(cfg, out.rates)
    events = ["autopilot.events", *add_sensors(g, cfg, out.rates, restart)]
    d455 = cfg.cameras.d455
    imu = "autopilot.imu" if cfg.imu.source == "flight_controller" else ("d455.imu" if d455.enabled else None)
    mission = load_mission(cfg) if fly and cfg.mission.file is not None else None
    if mission is not None:
        vio = cfg.estimator.mode == "vio"
        ports = SensorPorts(
            imu=imu if vio else None,
            stereo="d455.stereo" if vio and d455.enabled else None,
            depth="d455.depth" if d455.enabled else None,
            rgb="rgb.frames" if cfg.cameras.rgb.enabled else None,
        )
        add_vehicle_part(out, mission, ports, restart)
        events += ["manager.events", "estimator.events", "controller.events"]
    else:
        g.add(out.autopilot, restart)
        what = "calibration run" if not fly else "no mission.file"
        out.notes.append(f"{what}: no estimator, planner, controller or flight manager; nothing is commanded")
    if cfg.detector.enabled:
        det = cfg.detector
        g.add(DetectorActor("detector", replace(det, model_path=cfg.resolve(det.model_path))), restart)
        out.rates["detector"] = f"per RGB frame, {cfg.resolve(det.model_path).name}"
        g.connect("rgb.frames", "detector.frames", Policy.DROP_OLDEST, 1)
    if cfg.telemetry.enabled:
        add_telemetry(out, events, restart)
    if cfg.recorder.enabled:
        add_flight_log(out, imu, events)
    g.order()  # refuse a loop without a feedback edge now
    return out


def autopilot_link(cfg: VehicleConfig, rates: dict[str, str]) -> TimesyncAutopilotLink:
    """The MAVLink link to PX4 over the file's URL, with TIMESYNC (and the FC's IMU if it is the source)."""
    ap = cfg.autopilot
    fc_imu = cfg.imu.source == "flight_controller"
    link = TimesyncAutopilotLink(
        "autopilot",
        AutopilotConfig(
            url=ap.link_url,
            system_id=ap.system_id,
            component_id=ap.component_id,
            target_system=ap.target_system,
            target_component=ap.target_component,
            max_thrust_n=ap.max_thrust_n,
            heartbeat_timeout_s=ap.heartbeat_timeout_s,
            odometry_to_fc_hz=ap.odometry_to_fc_hz if cfg.estimator.mode == "vio" else 0.0,
        ),
        timesync_period_s=cfg.imu.timesync_period_s,
        imu_rate_hz=cfg.imu.fc_rate_hz if fc_imu else None,
    )
    rates["autopilot"] = f"{ap.link_url}; heartbeat 1 Hz, TIMESYNC every {cfg.imu.timesync_period_s:g} s" + (
        f", HIGHRES_IMU asked at {cfg.imu.fc_rate_hz:g} Hz" if fc_imu else ""
    )
    return link


def add_sensors(g: Graph, cfg: VehicleConfig, rates: dict[str, str], restart: RestartPolicy) -> list[str]:
    """The D455 and the RGB camera the file enables; returns their event outputs."""
    events = []
    d455 = cfg.cameras.d455
    if d455.enabled:
        g.add(
            D455Actor(
                "d455",
                serial=d455.serial,
                width_px=d455.width_px,
                height_px=d455.height_px,
                rate_hz=d455.rate_hz,
                gyro_rate_hz=d455.gyro_rate_hz,
                accel_rate_hz=d455.accel_rate_hz,
                emitter=d455.emitter,
                max_depth_m=d455.max_depth_m,
                stereo_binning=d455.stereo_binning,
                depth_binning=d455.depth_binning,
                body_from_camera=_pose_or_identity(d455.body_from_camera),
                camera_from_imu=None
                if d455.camera_from_imu is None
                else np.asarray(d455.camera_from_imu, float),
            ),
            restart,
        )
        rates["d455"] = (
            f"depth + infrared {d455.width_px}x{d455.height_px} at {d455.rate_hz} Hz, "
            f"IMU {d455.gyro_rate_hz} Hz (accel {d455.accel_rate_hz} Hz), emitter {d455.emitter}"
        )
        events.append("d455.events")
    rgb = cfg.cameras.rgb
    if rgb.enabled:
        intr = rgb_intrinsics(cfg)
        if intr is None:  # a dry run of an uncalibrated file: nominal 90 degrees until calibrated
            intr = CameraIntrinsics.from_fov(rgb.width_px, rgb.height_px, 90.0)
        kw = {"width_px": rgb.width_px, "height_px": rgb.height_px, "rate_hz": rgb.rate_hz}
        if rgb.pipeline is not None:
            source = CaptureSource(pipeline=rgb.pipeline, **kw)
        elif rgb.video_file is not None:
            source = CaptureSource(video_file=str(cfg.resolve(rgb.video_file)), **kw)
        else:
            source = CaptureSource(device=rgb.device if rgb.device is not None else 0, **kw)
        camera = CameraActor(
            "rgb", source, intr, _pose_or_identity(rgb.body_from_camera), time_offset_s=rgb.time_offset_s
        )
        g.add(camera, restart)
        rates["rgb"] = f"{rgb.rate_hz:g} Hz, {rgb.width_px}x{rgb.height_px}, {source.describe()}"
        events.append("rgb.events")
    return events


def add_vehicle_part(out: DaemonGraph, mission: Mission, ports: SensorPorts, restart: RestartPolicy) -> None:
    """Estimator, planner, controller and flight manager on the daemon's autopilot link."""
    cfg = out.config
    parts = add_vehicle(
        out.graph, mission, ports, vehicle_settings(cfg), autopilot=out.autopilot, restart=restart
    )
    out.manager, out.mission = parts["manager"], mission
    out.trees = TreeRef.from_mission(mission)
    est, pc, cc = cfg.estimator, cfg.planner, cfg.controller
    out.rates["estimator"] = f"{est.mode}: odometry at {est.odometry_rate_hz:g} Hz"
    out.rates["planner"] = (
        f"per depth frame, {pc.candidates_per_frame} candidates, <= {pc.max_speed_mps:g} m/s"
    )
    out.rates["controller"] = f"{cc.rate_hz:g} Hz"
    out.rates["manager"] = (
        f"20 Hz, {len(mission.waypoints_m)} waypoints at {mission.height_m:g} m; "
        "SIGINT/SIGTERM: land, or disarm on the ground"
    )
    if ports.depth is None:
        out.notes.append("no D455: no depth for the planner (in the mission its timeout lands the vehicle)")


def add_telemetry(out: DaemonGraph, events: list[str], restart: RestartPolicy) -> None:
    """MQTT to the ground station: state, events and health out; validated commands to the manager."""
    g, cfg, t = out.graph, out.config, out.config.telemetry
    host, port = parse_broker(t.broker)
    g.add(telemetry_actor(cfg, g), restart)
    out.rates["telemetry"] = f"MQTT {host}:{port}, state {t.state_hz:g} Hz, health 1 Hz"
    flying = out.manager is not None
    connect_telemetry(
        g,
        "telemetry",
        odometry="estimator.odometry" if flying else None,
        fc_state="autopilot.state",
        events=list(events),
    )
    if flying:  # validated commands close a loop (the manager's events): feedback
        g.connect("telemetry.command", "manager.command", Policy.BLOCK, 8, feedback=True)
    if out.trees is not None and cfg.detector.enabled and cfg.cameras.rgb.enabled:
        add_count_preview(
            g, out.trees, "detector.detections", "rgb.frames", "estimator.odometry", "telemetry.count"
        )
        out.rates["preview"] = "per detection; fruit tracks so far per tree to telemetry, at most 1 Hz"


def add_flight_log(out: DaemonGraph, imu: str | None, events: list[str]) -> None:
    """The recorder of every stream the graph has, and telemetry's events both ways."""
    g, cfg, r = out.graph, out.config, out.config.recorder
    flying, telemetry = out.manager is not None, cfg.telemetry.enabled
    sources = {
        "fc_state": "autopilot.state",
        "attitude": "autopilot.attitude",
        "imu": imu,
        "odometry": "estimator.odometry" if flying else None,
        "autopilot_request": "manager.request" if flying else None,
        "trajectory": "manager.trajectory" if flying else None,
        "detections": "detector.detections" if cfg.detector.enabled else None,
        "commands": "telemetry.command" if telemetry else None,
        "rgb": "rgb.frames" if cfg.cameras.rgb.enabled else None,
        "stereo": "d455.stereo" if r.stereo_depth and cfg.cameras.d455.enabled else None,
        "depth": "d455.depth" if r.stereo_depth and cfg.cameras.d455.enabled else None,
        "events": [*events, "telemetry.events_out"] if telemetry else events,
    }
    path = out.log_path or Path(cfg.resolve(r.log_dir)) / f"{cfg.vehicle_id}.mcap"
    out.log_path = path
    add_recorder(
        g,
        path,
        sources,
        capacity={"rgb": 8, "stereo": 8, "depth": 8},  # images: a short queue (back-pressure, never loss)
        chunk_s=r.chunk_s,
        images=ImageOptions(r.image_encoding, r.jpeg_quality),
        min_free_bytes=int(r.min_free_mb * 1e6),
        floor_free_bytes=int(r.floor_free_mb * 1e6),
        metadata={
            "vehicle_id": cfg.vehicle_id,
            "vehicle_file": cfg.source,
            **({"mission": json.dumps(out.mission.to_dict())} if out.mission is not None else {}),
        },
        live=cfg.foxglove,
    )
    out.rates["recorder"] = f"MCAP {path}, images {r.image_encoding}, chunks of <= {r.chunk_s:g} s"
    if cfg.foxglove.enabled:
        exposed = " (no authentication: exposed to the network)" if cfg.foxglove.exposed else ""
        out.rates["foxglove"] = f"live view ws://{cfg.foxglove.host}:{cfg.foxglove.port}{exposed}"
    if telemetry:
        g.connect("recorder.events_out", "telemetry.events", Policy.DROP_OLDEST, 256, feedback=True)


def describe(dg: DaemonGraph) -> str:
    """The graph as text: actors (class, what paces them), then connections with policy and capacity."""
    g = dg.graph
    lines = [f"graph {g.name}: {len(g.actors)} actors, {len(g.connections)} connections", "actors:"]
    for name in g.order():
        a = g.actors[name]
        cls = f"{type(a).__module__}:{type(a).__qualname__}"
        lines.append(f"  {name:<12} {cls:<48} {dg.rates.get(name, 'reactive')}")
    lines.append("connections:")
    for c in g.connections:
        extra = ", feedback" if c.feedback else ""
        lines.append(f"  {c.src:<28} -> {c.dst:<30} {c.policy.value} x{c.capacity}{extra}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------- stopping


async def land_and_stop(dg: DaemonGraph, clock, reason: str, link_wait_s: float = 3.0) -> str:
    """Ask the flight manager to land (or disarm on the ground), wait for "landed", then stop the graph.

    Returns the outcome: landed (it was armed), disarmed (on the ground), no_link (nothing to talk to),
    land_timeout / disarm_timeout, disarm_failed, or not_flying (no flight manager: nothing commanded).
    """
    g, manager, autopilot, d = dg.graph, dg.manager, dg.autopilot, dg.config.daemon
    try:
        if manager is None:
            return "not_flying"
        if manager.done:  # the flight ended by itself (mission complete): landed and disarmed already
            return "landed"
        on_ground = manager.on_ground  # the manager's own choice: disarm on the ground, else land
        manager.request_land(reason)
        begun = clock.now_ns()
        limit = s_to_ns(d.disarm_timeout_s if on_ground else d.land_timeout_s)
        step = s_to_ns(0.05)
        while not manager.done:
            waited = clock.now_ns() - begun
            fc = manager.fc
            if (fc is None or not fc.link_ok) and waited > s_to_ns(link_wait_s):
                return "no_link"
            if waited > limit:
                return "disarm_timeout" if on_ground else "land_timeout"
            await clock.sleep(step)
        # landed: let the last command (the disarm on the ground) be acknowledged before the link goes
        while autopilot is not None and autopilot.commands_pending and clock.now_ns() - begun < limit:
            await clock.sleep(step)
        results = dict(autopilot.command_results) if autopilot is not None else {}
        if on_ground and not results.get("disarm", False):
            return "disarm_failed" if "disarm" in results else "disarm_timeout"
        return "disarmed" if on_ground else "landed"
    finally:
        g.request_stop()


# --------------------------------------------------------------------------------------- running


def log_file_name(cfg: VehicleConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime())
    return Path(cfg.resolve(cfg.recorder.log_dir)) / f"{cfg.vehicle_id}-{stamp}.mcap"


async def run_daemon(dg: DaemonGraph, echo: Callable[[str], None] = print) -> dict:
    """Run until SIGINT / SIGTERM has been handled by `land_and_stop` (a second signal stops at once)."""
    g = dg.graph
    loop = asyncio.get_running_loop()
    clock = WallClock(workers=dg.config.daemon.workers)
    signals_seen: list[int] = []
    outcome: dict[str, str] = {}

    async def stop(name: str) -> None:
        outcome["stop"] = await land_and_stop(dg, clock, name)

    def on_signal(sig: int) -> None:
        signals_seen.append(sig)
        name = signal.Signals(sig).name
        if len(signals_seen) == 1:
            echo(f"canopy daemon: {name}: landing or disarming, then closing the log")
            clock.spawn(stop(name), "daemon:stop")
        else:
            echo(f"canopy daemon: second {name}: stopping now")
            g.request_stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig)
    try:
        result = await g.run(
            clock, seed=0, on_started=lambda _g: echo(f"canopy daemon: running ({len(g.actors)} actors)")
        )
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        clock.close()
    manager = dg.manager
    count = None
    if outcome.get("stop") == "landed":
        count = await count_after_landing(dg, echo)
    return {
        "count": count,
        "stop": outcome.get("stop", "interrupted"),
        "phases": [p for _, p in manager.phases] if manager is not None else [],
        "requests": list(dg.autopilot.command_results) if dg.autopilot is not None else [],
        "timesync_offset_ns": dg.autopilot.proto.filter.offset_ns if dg.autopilot is not None else None,
        "log": str(dg.log_path) if dg.log_path else None,
        "actors": {n: h.status for n, h in result.health.items()},
        "failsafe": result.failsafe_reasons,
    }


# --------------------------------------------------------------------------------------- after landing


def build_post_flight_graph(dg: DaemonGraph):
    """The post-flight graph: the reconstruction actor counting from the closed log, telemetry publishing
    its final count (and its events). Returns the graph and the actor; None when there is nothing to
    count (no log, no mission trees, or no detector, whose boxes the count uses)."""
    cfg = dg.config
    if dg.log_path is None or dg.trees is None or not cfg.detector.enabled:
        return None
    g = Graph(f"post-flight-{cfg.vehicle_id}")
    telemetry = cfg.telemetry.enabled
    if telemetry:
        g.add(telemetry_actor(cfg, g))
    recon = add_post_flight_count(
        g,
        dg.log_path,
        dg.trees,
        count_to="telemetry.count" if telemetry else None,
        events_to="telemetry.events" if telemetry else None,
    )
    return g, recon


async def count_after_landing(dg: DaemonGraph, echo: Callable[[str], None] = print) -> dict | None:
    """Count the flight from its closed log (a child process at nice 19) and publish the final count;
    returns what the summary reports of it, or None when there is nothing to count."""
    try:
        built = build_post_flight_graph(dg)
    except ImportError as exc:  # the count needs the recon extra, which this machine lacks
        echo(f"canopy daemon: cannot count on this machine: {exc}")
        return {"error": f"cannot count on this machine: {exc}", "log": str(dg.log_path)}
    if built is None:
        return None
    g, recon = built
    echo(f"canopy daemon: landed; counting from {dg.log_path} at low priority")
    await run_post_flight(g, recon)
    r = recon.result
    if r is None:
        echo(f"canopy daemon: {recon.error}")
        return {"error": recon.error, "log": str(dg.log_path)}
    echo(f"canopy daemon: counted {r.count} fruit; {r.count_json}")
    return r.summary()
