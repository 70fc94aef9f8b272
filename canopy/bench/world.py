"""World speed: physics steps per second, a hovering flight's real-time factor, collision checks per second.

Beside them: real time itself (1,000 physics steps per simulated second) and a brute-force distance to
every triangle of the same orchard, the baseline the collision index is there to beat.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from canopy.bench import BenchResult
from runtime import Actor, Graph, SimClock
from runtime.bytelink import ByteLink, MemoryLink
from sim.collision import CollisionIndex, CollisionMonitor
from sim.orchard_gen import OrchardLayout, build_orchard
from sim.quadrotor import Quadrotor, QuadrotorParams
from sim.rate_control import RateController
from sim.world import World, WorldConfig


class _HoverCompanion(Actor):
    """Streams setpoints at 50 Hz, asks for offboard and arms at 1 s, then holds 2 m on a PD loop."""

    def __init__(self, name: str, link: ByteLink) -> None:
        super().__init__(name)
        self.link = link
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self.mav.robust_parsing = True
        self.z = self.vz = 0.0
        self.hover = QuadrotorParams().hover_thrust_fraction

    async def run(self) -> None:
        t, step = 0, 20_000_000
        while True:
            for msg in self.mav.parse_buffer(self.link.read_nowait()) or []:
                if msg.get_type() == "LOCAL_POSITION_NED":
                    self.z, self.vz = -msg.z, -msg.vz
            if t == 1_000_000_000:
                self.link.write(
                    self.mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(self.mav)
                )
                self.link.write(
                    self.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(self.mav)
                )
            thrust = self.hover * (1 + (2.0 * (2.0 - self.z) - 2.5 * self.vz) / 9.81) if t > 1e9 else 0.0
            sp = self.mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, min(1.0, thrust))
            self.link.write(sp.pack(self.mav))
            t += step
            await self.clock.sleep(step)


def _physics_steps_per_s(n: int) -> float:
    p = QuadrotorParams()
    quad, rate = Quadrotor(p, (0, 0, 5.0)), RateController(p)
    t0 = time.perf_counter()
    for _ in range(n):
        quad.step(0.001, rate.update(p.mass_kg * 9.81, (0.1, 0.0, 0.0), (quad.wx, quad.wy, quad.wz), 0.001))
    return n / (time.perf_counter() - t0)


def _flight(duration_s: float, index: CollisionIndex | None, start) -> tuple[float, World]:
    clock = SimClock()
    fc_end, comp_end = MemoryLink.pair(clock)
    g = Graph("bench-world")
    world = g.add(World("world", fc_end, config=WorldConfig(start_position_m=start), collision_index=index))
    g.add(_HoverCompanion("companion", comp_end))
    t0 = time.perf_counter()
    asyncio.run(g.run(clock, duration_s=duration_s))
    return time.perf_counter() - t0, world


def run(quick: bool = False) -> BenchResult:

    steps = _physics_steps_per_s(5_000 if quick else 30_000)
    orchard = build_orchard(OrchardLayout(species="walnut", rows=2, trees_per_row=2 if quick else 3), seed=1)
    t0 = time.perf_counter()
    index = CollisionIndex.from_orchard(orchard)
    build_s = time.perf_counter() - t0
    y_mid = float(np.mean([xy[1] for xy in orchard.trunk_positions().values()]))
    # a hovering flight between the rows, every check on
    sim_s = 10.0 if quick else 30.0
    wall_s, world = _flight(sim_s, index, (3.0, y_mid, 0.0))
    # collision checks along the row at 200 Hz (2 m/s), beside brute force over every face
    mon = CollisionMonitor(index, 0.25, 2.0)
    xs = np.arange(-2.0, 14.0, 0.01)
    mon.reset((xs[0], y_mid - 1.5, 2.0))
    t0 = time.perf_counter()
    for x in xs:
        mon.check((x, y_mid - 1.5, 2.0))
    checks_per_s = len(xs) / (time.perf_counter() - t0)
    n_brute = 3 if quick else 10
    t0 = time.perf_counter()
    for x in xs[:n_brute]:
        index.brute_force_segment_distance((x, y_mid - 1.5, 2.0), (x + 0.01, y_mid - 1.5, 2.0))
    brute_per_s = n_brute / (time.perf_counter() - t0)
    figures = {
        "physics_steps_per_s": steps,
        "physics_realtime_factor": steps / 1000.0,
        "world_realtime_factor": sim_s / wall_s,
        "world_hover_altitude_m": world.state_at(world._t_ns).position_m[2].item(),
        "collision_index_build_s": build_s,
        "collision_faces": index.n_faces,
        "collision_checks_per_s": checks_per_s,
        "collision_queries_fraction": mon.queries / mon.checks,
        "brute_force_checks_per_s": brute_per_s,
    }
    rows = [
        ("physics + rate loop steps/s", f"{steps:,.0f}", "real time: 1,000"),
        (
            "world real-time factor (hover, collision on)",
            f"{sim_s / wall_s:.1f}x",
            f"{sim_s:.0f} s simulated",
        ),
        ("collision checks/s (200 Hz sweeps)", f"{checks_per_s:,.0f}", f"brute force: {brute_per_s:,.1f}"),
        ("collision index build", f"{build_s:.2f} s", f"{index.n_faces:,} faces"),
    ]
    return BenchResult(figures, rows)
