"""Planner and controller actors in a graph under the sim clock, flying a point-mass vehicle past poles.

The vehicle and the depth camera here are test stand-ins (a point mass whose attitude follows the
commanded body rates through a lag; depth ray cast from analytic shapes), not the simulator.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from actors.controller.actor import ControllerActor
from actors.controller.geometric import ControllerConfig
from actors.frames import body_from_camera, quat_from_matrix, quat_to_matrix
from actors.messages import DepthFrame, Odometry, RateThrustSetpoint
from actors.planner.actor import PlannerActor
from runtime import Actor, Graph, Input, Output, Policy, SimClock
from sim.depth_scenes import default_intrinsics, orchard_scene

G = 9.81


class Vehicle(Actor):
    """Point mass along body z, attitude from lagged body rates; 200 Hz physics, odometry at 100 Hz."""

    setpoint = Input(RateThrustSetpoint)
    odom = Output(Odometry)

    def __init__(self, name, start, mass_kg):
        super().__init__(name, rate_hz=200.0)
        self.p, self.v = np.array(start, float), np.zeros(3)
        self.R, self.w = np.eye(3), np.zeros(3)
        self.mass = mass_kg
        self.thrust, self.cmd = mass_kg * G, np.zeros(3)
        self.n = 0
        self.trail = []

    async def tick(self):
        sp = self.setpoint.latest()
        if sp is not None:
            self.thrust, self.cmd = sp.thrust_n, sp.body_rates_rps
        dt = 1 / 200
        self.w += (self.cmd - self.w) * dt / 0.03
        acc = self.R[:, 2] * self.thrust / self.mass - [0, 0, G]
        self.p = self.p + self.v * dt + 0.5 * acc * dt * dt
        self.v = self.v + acc * dt
        wx = np.array([[0, -self.w[2], self.w[1]], [self.w[2], 0, -self.w[0]], [-self.w[1], self.w[0], 0]])
        R = self.R @ (np.eye(3) + wx * dt + 0.5 * wx @ wx * dt * dt)
        x = R[:, 0] / math.sqrt(R[:, 0] @ R[:, 0])  # re-orthonormalise (Gram-Schmidt)
        y = R[:, 1] - (x @ R[:, 1]) * x
        y /= math.sqrt(y @ y)
        z = np.array([x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]])
        self.R = np.column_stack([x, y, z])
        self.n += 1
        if self.n % 2 == 0:
            now = self.clock.now_ns()
            self.trail.append(self.p.copy())
            await self.odom.send(
                Odometry(
                    now, self.p.copy(), quat_from_matrix(self.R), self.v.copy(), self.w.copy(), None, "truth"
                )
            )


class DepthCamera(Actor):
    depth = Output(DepthFrame)

    def __init__(self, name, vehicle, scene):
        super().__init__(name, rate_hz=10.0)
        self.vehicle, self.scene, self.k = vehicle, scene, default_intrinsics()
        self.bfc = body_from_camera()

    async def tick(self):
        wfb = np.eye(4)
        wfb[:3, :3] = quat_to_matrix(quat_from_matrix(self.vehicle.R))
        wfb[:3, 3] = self.vehicle.p
        d = self.scene.render(wfb @ self.bfc, self.k)
        await self.depth.send(DepthFrame(self.clock.now_ns(), d, self.k, self.bfc))


def _flight(seed):
    scene = orchard_scene(length_m=11, poles=[(3.0, 0.1), (6.0, -0.25)], seed=seed)
    cfg = ControllerConfig(mass_kg=1.2)
    g = Graph("flight")
    vehicle = g.add(Vehicle("vehicle", [0, 0, 1.5], cfg.mass_kg))
    g.add(DepthCamera("camera", vehicle, scene))
    planner = g.add(PlannerActor("planner", np.array([[8.5, 0.0, 1.5]])))
    g.add(ControllerActor("controller", cfg))
    g.connect("camera.depth", "planner.depth", Policy.LATEST)
    g.connect("vehicle.odom", "planner.odom", Policy.DROP_OLDEST, 16)
    g.connect("vehicle.odom", "controller.odom", Policy.LATEST, feedback=True)
    g.connect("planner.trajectory", "controller.trajectory", Policy.LATEST)
    g.connect("controller.setpoint", "vehicle.setpoint", Policy.LATEST, feedback=True)
    res = asyncio.run(g.run(SimClock(), seed=seed, duration_s=7.5))
    return scene, np.array(vehicle.trail), planner, res


@pytest.mark.slow
def test_actors_fly_past_poles_to_the_last_waypoint_deterministically():
    scene, trail, planner, res = _flight(0)
    assert scene.distance(trail).min() >= 0.25
    assert planner.planner.path.done, trail[-1]
    assert np.linalg.norm(trail[-1] - [8.5, 0.0, 1.5]) < 0.8
    assert np.abs(trail[:, 2] - 1.5).max() < 0.6
    s = planner.summary()
    assert s["frames"] >= 70 and s["decisions"].get("new", 0) > 25
    assert 0 < s["pyramids_per_frame"] < 100
    _, trail2, _, res2 = _flight(0)
    assert res2.trace_digest == res.trace_digest
    np.testing.assert_array_equal(trail, trail2)
