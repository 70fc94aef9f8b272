"""Load (or, on a first run, compile) every planner kernel before the first depth frame.

numba builds a kernel on its first call: from the disk cache in a few milliseconds each, or compiled in
seconds if there is no cache yet (a fresh install). Either way that would land on the first frame a
planner plans, so the planner actor, and `canopy bench planner` before it times anything, run one
synthetic cluttered frame through every path first: selection, the candidate loop over a given order
(the reference loop's), the batched check, the pyramid set making room for more pyramids, braking.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from actors.frames import body_from_camera
from actors.messages import CameraIntrinsics
from actors.planner.feasibility import input_feasible
from actors.planner.jit import cache_stats
from actors.planner.pyramids import PyramidSet, start_exit_time, world_to_camera
from actors.planner.rappids import PlannerConfig, PlanStats, Rappids, first_passing
from actors.trajectory import min_jerk


@dataclass(frozen=True)
class WarmUp:
    seconds: float
    compiled: int  # kernel versions compiled in this process (0 when the disk cache had them all)
    loaded: int  # ... loaded from the disk cache


_DONE: WarmUp | None = None


def warm_up() -> WarmUp:
    """Build every kernel once per process; later calls return the first call's figures."""
    global _DONE
    if _DONE is not None:
        return _DONE
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    k = CameraIntrinsics(160, 120, 80.0, 80.0, 79.5, 59.5)
    depth = np.full((k.height, k.width), 5.0, np.float32)
    for _ in range(60):  # nearer boxes: many small pyramids, so that the set has to make room
        u, v = int(rng.integers(0, k.width - 4)), int(rng.integers(0, k.height - 4))
        depth[v : v + int(rng.integers(2, 14)), u : u + int(rng.integers(2, 14))] = rng.uniform(1.2, 4.0)
    depth[:3, :3] = 0.0  # an invalid corner
    world_from_camera = body_from_camera()
    world_from_camera[:3, 3] = [0.0, 0.0, 1.5]
    planner = Rappids(np.array([[10.0, 0.0, 1.5]]), PlannerConfig(candidates_per_frame=200))
    state = planner.state_from(0, world_from_camera[:3, 3], np.array([1.0, 0.0, 0.0]))
    planner.plan(depth, k, world_from_camera, state, 0, rng)
    start = world_from_camera[:3, 3]
    goals = start + np.c_[rng.uniform(1, 4, 300), rng.uniform(-2, 2, 300), rng.normal(0, 0.3, 300)]
    prims = min_jerk(start, [1.0, 0.0, 0.0], np.zeros(3), goals, rng.uniform(2, 3, 300))
    input_feasible(prims)
    reference = PyramidSet(depth, k, 0.35)
    first_passing(prims, np.arange(len(prims)), reference, world_from_camera, planner.cfg, PlanStats())
    pyramids = PyramidSet(depth, k, 0.35, invalid_depth_m=4.0)
    t_from = start_exit_time(prims.coeffs, prims.duration_s, 0.3)
    pyramids.trajectories_free(world_to_camera(prims.coeffs, world_from_camera), t_from, prims.duration_s)
    v, u = np.mgrid[0 : k.height : 3, 0 : k.width : 3]
    z = rng.uniform(0.5, 4.5, u.shape)
    points = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=-1).reshape(-1, 3)
    pyramids.lookup_many(points)  # more pyramids than the first storage holds
    compiled, loaded = cache_stats()
    _DONE = WarmUp(time.perf_counter() - t0, compiled, loaded)
    return _DONE
