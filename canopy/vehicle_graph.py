"""The vehicle's actor graph, the same in a simulated flight and on the RB5.

What differs between the two is only where the sensor streams come from (rendered, or a D455 and
a camera) and what the autopilot link talks to (the simulated flight controller over an in-memory
link, or PX4 over a serial port); both are arguments here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
from runtime import Graph, RestartPolicy
from runtime.bytelink import ByteLink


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
        ),
        restart,
    )
    planner = graph.add(PlannerActor("planner", mission.waypoints_m, s.planner), restart)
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
    graph.connect("autopilot.state", "manager.fc_state", policy="drop_oldest", capacity=16, feedback=True)
    graph.watch("manager.odometry", s.estimate_deadline_s)
    graph.on_failsafe(manager.failsafe)
    return {
        "estimator": est,
        "planner": planner,
        "controller": controller,
        "autopilot": autopilot,
        "manager": manager,
    }
