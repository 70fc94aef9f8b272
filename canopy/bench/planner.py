"""`canopy bench planner`: the planner's selection beside its reference loop, on analytic depth frames.

On each frame the selection (`rappids.select`: candidates in order of cost, walked in one compiled call)
and the reference loop (`actors/planner/naive.py`: one candidate at a time in sampled order) choose from
the same candidates, and must choose the same; batched collision checks are timed against one at a
time, and must agree too; last, the whole planner from depth frame to trajectory.

A collision check is one candidate trajectory tested against the frame's pyramids (RAPPIDS' unit; one
refused because no pyramid could hold its ball, `pyramids.blocked_at`, counts as one too); the rate is
per second of selection wall time, which includes building the frame's pyramid set and growing
its pyramids. The same span's process CPU time is reported beside it: on a shared machine the wall
clock also counts other processes' turns. The kernels are built (loaded from numba's disk cache, or
compiled) before anything is timed, and that time is reported too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from actors.frames import body_from_camera
from actors.messages import CameraIntrinsics
from actors.planner.naive import select_naive
from actors.planner.pyramids import PyramidSet, start_exit_time, world_to_camera
from actors.planner.rappids import (
    GlobalPath,
    PlannerConfig,
    PlanState,
    PlanStats,
    Rappids,
    candidate_costs,
    open_beyond,
    sample_goals,
    select,
)
from actors.planner.warmup import warm_up
from actors.trajectory import Primitives, min_jerk
from canopy.bench import BenchResult
from sim.depth_scenes import default_intrinsics, orchard_scene

WAYPOINTS = np.array([[30.0, 0.0, 1.5]])


def _frames(quick: bool):
    """Depth frames along an orchard row with unknown poles, from poses at least 1.5 m short of a pole
    (closer, a vehicle that is not already braking has no way round): (depth, camera pose, p, v)."""
    poles = [(3.0, 0.0), (6.5, 0.35), (9.0, -0.3), (12.5, 0.1)]
    scene = orchard_scene(length_m=30.0, poles=poles, seed=3)
    k = default_intrinsics()
    rng = np.random.default_rng(0)
    n = 5 if quick else 20
    out = []
    while len(out) < n:
        p = np.array([rng.uniform(0.0, 12.0), rng.uniform(-0.3, 0.3), 1.5 + rng.uniform(-0.1, 0.1)])
        if any(0.0 < px - p[0] < 1.5 or abs(px - p[0]) < 0.6 for px, _ in poles):
            continue
        v = np.array([rng.uniform(0.5, 1.8), rng.uniform(-0.3, 0.3), 0.0])
        t = np.eye(4)
        t[:3, 3] = p
        cam = t @ body_from_camera()
        out.append((scene.render(cam, k), cam, p, v))
    return k, out


@dataclass
class _Tally:
    """Seconds and counts summed over the frames."""

    candidates: int = 0
    fast_s: float = 0.0
    select_s: float = 0.0  # pyramid set and selection: what the collision checks are counted over
    select_cpu_s: float = 0.0
    pyramid_tests: int = 0
    select_checks: int = 0
    naive_s: float = 0.0
    pyramids_fast: list[int] = field(default_factory=list)
    pyramids_naive: list[int] = field(default_factory=list)
    chosen_found: int = 0
    checks: int = 0
    check_fast_s: float = 0.0
    check_naive_s: float = 0.0


def _pyramids(depth, k: CameraIntrinsics, cfg: PlannerConfig) -> PyramidSet:
    return PyramidSet(
        depth, k, cfg.planning_radius_m, invalid_depth_m=cfg.invalid_depth_m, near_depth_m=cfg.near_depth_m
    )


def _compare_selection(fi: int, frame, k: CameraIntrinsics, cfg: PlannerConfig, tally: _Tally) -> Primitives:
    """Time the vectorised selection and the reference loop on one frame; they must choose the same.
    Returns the frame's candidate primitives."""
    depth, cam, p, v = frame
    n_cand = cfg.candidates_per_frame
    rng = np.random.default_rng(100 + fi)
    path = GlobalPath(WAYPOINTS)
    path.start(p)
    state = PlanState(0, p, v, np.zeros(3))
    goals, durs = sample_goals(rng, n_cand, k, cam, cfg, path.lookahead(p, cfg.lookahead_m))
    # vectorised: all primitives and costs at once, checks on chunks in order of cost
    t0 = time.perf_counter()
    prims = min_jerk(p, v, np.zeros(3), goals, durs)
    beyond = open_beyond(goals, depth, k, cam, cfg.invalid_depth_m)
    costs = candidate_costs(prims, path, cfg, beyond)
    t1, c1 = time.perf_counter(), time.process_time()
    pyr = _pyramids(depth, k, cfg)
    stats = PlanStats()
    i_fast = select(prims, costs, pyr, cam, cfg, stats)
    t2, c2 = time.perf_counter(), time.process_time()
    tally.fast_s += t2 - t0
    tally.select_s += t2 - t1
    tally.select_cpu_s += c2 - c1
    tally.pyramid_tests += pyr.pyramid_tests
    tally.select_checks += stats.collision_checks
    tally.pyramids_fast.append(len(pyr))
    # naive: the same work one candidate at a time
    t0 = time.perf_counter()
    pyr_n = _pyramids(depth, k, cfg)
    i_naive = select_naive(state, goals, durs, path, pyr_n, cam, cfg, PlanStats(), beyond)
    tally.naive_s += time.perf_counter() - t0
    tally.pyramids_naive.append(len(pyr_n))
    tally.candidates += n_cand
    if i_fast != i_naive:
        raise AssertionError(f"frame {fi}: vectorised chose {i_fast}, the naive loop {i_naive}")
    tally.chosen_found += i_fast >= 0
    return prims


def _compare_collision_checks(
    fi: int, frame, k: CameraIntrinsics, cfg: PlannerConfig, prims: Primitives, tally: _Tally
) -> None:
    """Collision checks alone on every candidate (no early exit), batched and one at a time: same verdicts."""
    depth, cam, _, _ = frame
    m = min(200, len(prims))
    sub = prims.take(np.arange(m))
    cc = world_to_camera(sub.coeffs, cam)
    te = start_exit_time(sub.coeffs, sub.duration_s, cfg.start_free_radius_m)
    t0 = time.perf_counter()
    got = _pyramids(depth, k, cfg).trajectories_free(cc, te, sub.duration_s)
    tally.check_fast_s += time.perf_counter() - t0
    t0 = time.perf_counter()
    one = _pyramids(depth, k, cfg)
    got_n = np.array(
        [one.trajectories_free(cc[i : i + 1], te[i : i + 1], sub.duration_s[i : i + 1])[0] for i in range(m)]
    )
    tally.check_naive_s += time.perf_counter() - t0
    if not np.array_equal(got, got_n):
        raise AssertionError(f"frame {fi}: batched and one-at-a-time collision verdicts differ")
    tally.checks += m


def _latencies_ms(frames, k: CameraIntrinsics, cfg: PlannerConfig) -> np.ndarray:
    """Depth frame to chosen trajectory, end to end (pyramids, sampling, selection, message)."""
    planner = Rappids(WAYPOINTS, cfg)
    latencies = []
    for fi, (depth, cam, p, v) in enumerate(frames):
        rng = np.random.default_rng(200 + fi)
        planner.previous = None
        t0 = time.perf_counter()
        planner.plan(depth, k, cam, planner.state_from(0, p, v), 0, rng)
        latencies.append((time.perf_counter() - t0) * 1e3)
    return np.array(latencies)


def _rows(figures: dict, k: CameraIntrinsics) -> list[tuple[str, str, str]]:
    return [
        (
            "candidates evaluated / s",
            f"{figures['candidates_per_s']:,.0f}",
            f"naive loop {figures['candidates_per_s_naive']:,.0f} ({figures['speedup']:.1f}x), same choices",
        ),
        (
            "collision checks / s",
            f"{figures['collision_checks_per_s']:,.0f}",
            f"{figures['collision_checks']:,} candidates checked against the pyramids in "
            f"{figures['selection_s'] * 1e3:.1f} ms of selection wall time, pyramid growth included; "
            f"per s of its CPU time "
            f"{figures['collision_checks_per_cpu_s']:,.0f}; "
            f"{figures['pyramid_tests_per_s']:,.0f} piece-pyramid tests / s",
        ),
        (
            "candidates collision-checked / s",
            f"{figures['candidates_checked_per_s']:,.0f}",
            f"one at a time {figures['candidates_checked_per_s_one_at_a_time']:,.0f}, same verdicts",
        ),
        (
            "pyramids / frame",
            f"{figures['pyramids_per_frame']:.1f} (median {figures['pyramids_per_frame_median']:.0f})",
            f"naive {figures['pyramids_per_frame_naive']:.1f}",
        ),
        (
            "depth frame -> trajectory (ms)",
            f"p50 {figures['frame_to_trajectory_ms_median']:.1f}",
            f"p95 {figures['frame_to_trajectory_ms_p95']:.1f}, "
            f"p99 {figures['frame_to_trajectory_ms_p99']:.1f}, "
            f"max {figures['frame_to_trajectory_ms_max']:.1f}; "
            f"{k.width}x{k.height}, {figures['candidates_per_frame']} candidates, {figures['frames']} frames",
        ),
        ("frames with a trajectory", f"{figures['frames_with_a_trajectory']}/{figures['frames']}", ""),
        (
            "kernels built (s)",
            f"{figures['kernel_warm_up_s']:.2f}",
            f"before timing: {figures['kernels_compiled']} compiled, {figures['kernels_loaded']} loaded "
            "from numba's disk cache",
        ),
    ]


def run(quick: bool = False) -> BenchResult:
    k, frames = _frames(quick)
    n_cand = 300 if quick else 1000
    cfg = PlannerConfig(candidates_per_frame=n_cand)

    # the compiled kernels are built (cache load or compile) outside the timings, and reported
    warm = warm_up()
    depth, cam, p, v = frames[0]
    Rappids(WAYPOINTS, cfg).plan(depth, k, cam, PlanState(0, p, v, np.zeros(3)), 0, np.random.default_rng(0))

    tally = _Tally()
    for fi, frame in enumerate(frames):
        prims = _compare_selection(fi, frame, k, cfg, tally)
        _compare_collision_checks(fi, frame, k, cfg, prims, tally)
    lat = _latencies_ms(frames, k, cfg)
    figures = {
        "frames": len(frames),
        "image": [k.width, k.height],
        "candidates_per_frame": n_cand,
        "candidates_per_s": tally.candidates / tally.fast_s,
        "candidates_per_s_naive": tally.candidates / tally.naive_s,
        "speedup": (tally.candidates / tally.fast_s) / (tally.candidates / tally.naive_s),
        "collision_checks_per_s": tally.select_checks / tally.select_s,
        "collision_checks_per_cpu_s": tally.select_checks / max(tally.select_cpu_s, 1e-9),
        "collision_checks": tally.select_checks,
        "pyramid_tests": tally.pyramid_tests,
        "pyramid_tests_per_s": tally.pyramid_tests / tally.select_s,
        "selection_s": tally.select_s,
        "selection_cpu_s": tally.select_cpu_s,
        "candidates_checked_per_s": tally.checks / tally.check_fast_s,
        "candidates_checked_per_s_one_at_a_time": tally.checks / tally.check_naive_s,
        "pyramids_per_frame": float(np.mean(tally.pyramids_fast)),
        "pyramids_per_frame_median": float(np.median(tally.pyramids_fast)),
        "pyramids_per_frame_naive": float(np.mean(tally.pyramids_naive)),
        "frames_with_a_trajectory": int(tally.chosen_found),
        "frame_to_trajectory_ms_median": float(np.median(lat)),
        "frame_to_trajectory_ms_p50": float(np.median(lat)),
        "frame_to_trajectory_ms_p95": float(np.percentile(lat, 95)),
        "frame_to_trajectory_ms_p99": float(np.percentile(lat, 99)),
        "frame_to_trajectory_ms_max": float(lat.max()),
        "frame_to_trajectory_ms": [round(float(x), 3) for x in lat],
        "kernel_warm_up_s": warm.seconds,
        "kernels_compiled": warm.compiled,
        "kernels_loaded": warm.loaded,
        "same_choices": True,
    }
    return BenchResult(figures, _rows(figures, k))
