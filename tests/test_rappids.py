"""The RAPPIDS-style planner on synthetic depth frames: avoids a pole, makes progress, keeps or brakes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from actors.frames import body_from_camera
from actors.planner.naive import select_naive
from actors.planner.pyramids import PyramidSet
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
from actors.trajectory import min_jerk
from sim.depth_scenes import Scene, default_intrinsics, orchard_scene

K = default_intrinsics()
R = 0.25


def _camera(position, yaw=0.0):
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    t[:3, 3] = position
    return t @ body_from_camera()


def _fly(scene, waypoints, start, frames, seed=0, dt=0.1, cfg=None):
    """Plan at 1/dt Hz and follow each trajectory exactly: positions sampled every 10 ms, decisions."""
    planner = Rappids(waypoints, cfg or PlannerConfig())
    rng = np.random.default_rng(seed)
    p, v = np.array(start, float), np.zeros(3)
    traj, trail, decisions = None, [p.copy()], []
    for f in range(frames):
        now = int(round(f * dt * 1e9))
        if traj is not None:
            t = (now - traj.start_ns) * 1e-9
            p, v = traj.evaluate(t, 0), traj.evaluate(t, 1)
        yaw = planner.yaw_rad if planner.yaw_rad is not None else 0.0
        cam = _camera(p, yaw)
        depth = scene.render(cam, K)
        res = planner.plan(depth, K, cam, planner.state_from(now, p, v), now, rng)
        decisions.append(res.stats.decision)
        if res.trajectory is not None:
            traj = res.trajectory
        if traj is not None:
            for s in np.linspace(0, dt, 10, endpoint=False):
                trail.append(traj.evaluate((now - traj.start_ns) * 1e-9 + s, 0))
        if planner.path.done:
            break
    return np.array(trail), decisions, planner


def test_single_plan_avoids_a_pole_and_makes_progress():
    scene = orchard_scene(length_m=12, poles=[(2.5, 0.0)])
    planner = Rappids(np.array([[10.0, 0, 1.5]]))
    cam = _camera([0, 0, 1.5])
    depth = scene.render(cam, K)
    state = PlanState(0, np.array([0, 0, 1.5]), np.array([0.8, 0, 0]), np.zeros(3))
    res = planner.plan(depth, K, cam, state, 0, np.random.default_rng(1))
    assert res.stats.decision == "new"
    traj = res.trajectory
    ts = np.linspace(0, traj.duration_s, 300)
    pts = np.array([traj.evaluate(t) for t in ts])
    assert scene.distance(pts).min() >= R
    assert pts[-1, 0] > 1.2  # forward along the row
    assert abs(pts[-1, 2] - 1.5) < 0.5
    assert 0 < res.stats.pyramids < 60
    # the pole straight ahead is passed on one side, not through
    near_pole = np.abs(pts[:, 0] - 2.5) < 0.2
    if near_pole.any():
        assert np.abs(pts[near_pole, 1]).min() > 0.06 + R


def test_vectorised_selection_matches_the_naive_loop():
    scene = orchard_scene(length_m=12, poles=[(2.0, 0.1), (3.0, -0.5)], seed=2)
    cfg = PlannerConfig()
    for seed in range(4):
        rng = np.random.default_rng(seed)
        p0 = np.array([0.0, rng.uniform(-0.3, 0.3), 1.5])
        cam = _camera(p0)
        depth = scene.render(cam, K)
        path = GlobalPath(np.array([[10.0, 0, 1.5]]))
        path.start(p0)
        state = PlanState(0, p0, np.array([rng.uniform(0, 1), 0, 0]), np.zeros(3))
        goals, durs = sample_goals(rng, 150, K, cam, cfg, path.lookahead(p0, 3.0))
        prims = min_jerk(p0, state.velocity_mps, state.acceleration_mps2, goals, durs)
        beyond = open_beyond(goals, depth, K, cam, cfg.invalid_depth_m)
        costs = candidate_costs(prims, path, cfg, beyond)
        kw = {"invalid_depth_m": cfg.invalid_depth_m, "near_depth_m": cfg.near_depth_m}
        rad = cfg.planning_radius_m
        fast = select(prims, costs, PyramidSet(depth, K, rad, **kw), cam, cfg, PlanStats())
        naive_stats = PlanStats()
        slow = select_naive(
            state, goals, durs, path, PyramidSet(depth, K, rad, **kw), cam, cfg, naive_stats, beyond
        )
        assert fast == slow
        assert fast >= 0
        assert naive_stats.input_checks > 1


def test_selection_walks_candidates_in_stable_argsort_order_with_ties_and_nan():
    """The selection's heap takes candidates as numpy's stable argsort orders their costs (ties by index,
    NaN last): it chooses the candidate, after the same checks, that the loop over that order does."""
    from actors.planner.rappids import first_passing

    scene = orchard_scene(length_m=12, poles=[(2.0, 0.1), (3.0, -0.5)], seed=2)
    cfg = PlannerConfig()
    rng = np.random.default_rng(5)
    p0 = np.array([0.0, 0.0, 1.5])
    cam = _camera(p0)
    depth = scene.render(cam, K)
    path = GlobalPath(np.array([[10.0, 0, 1.5]]))
    path.start(p0)
    goals, durs = sample_goals(rng, 200, K, cam, cfg, path.lookahead(p0, 3.0))
    prims = min_jerk(p0, np.array([0.8, 0, 0]), np.zeros(3), goals, durs)
    kw = {"invalid_depth_m": cfg.invalid_depth_m, "near_depth_m": cfg.near_depth_m}
    chosen = set()
    for _ in range(12):
        costs = rng.integers(0, 4, len(prims)).astype(float)  # many ties
        costs[rng.random(len(prims)) < 0.3] = np.nan
        got, want = PlanStats(), PlanStats()
        i = select(prims, costs, PyramidSet(depth, K, cfg.planning_radius_m, **kw), cam, cfg, got)
        order = np.argsort(costs, kind="stable")
        j = first_passing(prims, order, PyramidSet(depth, K, cfg.planning_radius_m, **kw), cam, cfg, want)
        assert i == j
        assert (got.input_checks, got.collision_checks) == (want.input_checks, want.collision_checks)
        chosen.add(i)
    assert len(chosen) > 3  # the ties really changed what was taken first


@pytest.mark.slow
def test_closed_loop_down_a_row_past_poles():
    scene = orchard_scene(length_m=12, poles=[(3.0, 0.0), (6.5, 0.3)], seed=1)
    trail, decisions, planner = _fly(scene, np.array([[9.5, 0.0, 1.5]]), [0.0, 0.0, 1.5], frames=110)
    clearance = scene.distance(trail).min()
    assert clearance >= R, clearance
    assert planner.path.done, (trail[-1], decisions[-10:])
    assert len(trail) * 0.01 < 1.5 * 9.5 / 1.0  # reaches the end at a useful speed
    assert np.abs(trail[:, 2] - 1.5).max() < 0.8
    assert decisions.count("new") > len(decisions) / 2


def test_wall_ahead_with_nothing_to_keep_brakes_to_rest():
    wall = Scene(ground_z_m=0.0, boxes=[((1.2, -10, 0), (1.4, 10, 6))])
    planner = Rappids(np.array([[10.0, 0, 1.5]]))
    cam = _camera([0, 0, 1.5])
    s0 = PlanState(0, np.array([0, 0, 1.5]), np.array([0.6, 0, 0]), np.zeros(3))
    res = planner.plan(wall.render(cam, K), K, cam, s0, 0, np.random.default_rng(0))
    assert res.stats.decision == "brake"
    assert res.trajectory.kind == "brake"
    end = res.trajectory.duration_s
    np.testing.assert_allclose(res.trajectory.evaluate(end, 1), 0, atol=1e-9)
    assert res.trajectory.evaluate(end)[0] < 1.2 - R  # stops short of the wall


def test_stuck_at_rest_backs_off_along_the_flown_path():
    wall = Scene(ground_z_m=0.0, boxes=[((0.9, -10, 0), (1.1, 10, 6))])
    planner = Rappids(np.array([[10.0, 0, 1.5]]))
    rng = np.random.default_rng(0)
    decisions = []
    # it flew in along x and now sits 0.9 m short of a wall
    for x in np.arange(-1.5, 0.01, 0.1):
        planner._remember(np.array([x, 0.0, 1.5]))
    for f in range(planner.cfg.backoff_after_frames):
        s = PlanState(f * 66_000_000, np.array([0.0, 0, 1.5]), np.zeros(3), np.zeros(3))
        cam = _camera(s.position_m)
        res = planner.plan(wall.render(cam, K), K, cam, s, s.stamp_ns, rng)
        decisions.append(res.stats.decision)
    assert decisions[:-1] == ["brake"] * (len(decisions) - 1)
    assert decisions[-1] == "backoff", decisions
    back = res.trajectory
    end = back.evaluate(back.duration_s)
    np.testing.assert_allclose(end, [-planner.cfg.backoff_m, 0, 1.5], atol=0.11)
    np.testing.assert_allclose(back.evaluate(back.duration_s, 1), 0, atol=1e-9)


def test_no_new_trajectory_within_budget_keeps_the_previous_until_it_runs_out():
    open_scene = Scene(ground_z_m=0.0)
    planner = Rappids(np.array([[10.0, 0, 1.5]]))
    rng = np.random.default_rng(0)
    cam = _camera([0, 0, 1.5])
    depth = open_scene.render(cam, K)
    first = planner.plan(depth, K, cam, PlanState(0, np.array([0, 0, 1.5]), np.zeros(3), np.zeros(3)), 0, rng)
    prev = first.trajectory
    planner.cfg = dataclasses.replace(planner.cfg, max_checks_per_frame=0)  # the budget runs out at once

    def state_at(t_s):
        return planner.state_from(int(t_s * 1e9), prev.evaluate(t_s), prev.evaluate(t_s, 1))

    res = planner.plan(depth, K, _camera(prev.evaluate(0.5)), state_at(0.5), int(0.5e9), rng)
    assert res.stats.decision == "keep" and res.trajectory is None
    t_late = prev.duration_s - 0.2  # less than keep_previous_min_s left
    res = planner.plan(depth, K, _camera(prev.evaluate(t_late)), state_at(t_late), int(t_late * 1e9), rng)
    assert res.stats.decision == "brake" and res.trajectory.kind == "brake"


def test_waypoints_advance_when_reached_or_passed():
    path = GlobalPath(np.array([[5.0, 0, 1.5], [5.0, 4.0, 1.5], [0.0, 4.0, 1.5]]), reach_radius_m=0.5)
    path.start([0.0, 0.0, 1.5])
    assert path.waypoint_index == 0
    path.update([3.0, 0.0, 1.5])
    assert path.waypoint_index == 0
    path.update([5.2, 0.6, 1.5])  # beyond the plane through the first waypoint
    assert path.waypoint_index == 1
    path.update([5.0, 3.7, 1.5])  # within the radius of the second
    assert path.waypoint_index == 2
    path.update([-1.0, 4.0, 1.5])  # passing the last does not count, it must be reached
    assert not path.done
    path.update([0.2, 4.1, 1.5])
    assert path.done
    s, h = GlobalPath(np.array([[10.0, 0, 2.0]])), None
    s.start([0, 0, 2.0])
    arc, h = s.project(np.array([[3.0, 1.0, 2.5], [20.0, 0, 2.0]]))
    np.testing.assert_allclose(arc, [3.0, 10.0])
    np.testing.assert_allclose(h, [2.0, 2.0])


def _clearance_after_start(traj, scene, start_free_m):
    ts = np.linspace(0, traj.duration_s, 400)
    pts = np.array([traj.evaluate(t) for t in ts])
    away = np.linalg.norm(pts - pts[0], axis=1) > start_free_m
    return scene.distance(pts[away]).min() if away.any() else np.inf


def _under_a_branch(memory_frames):
    """Fly at 1.5 m/s towards a thin branch 0.3 m above the path; it leaves the view when close."""
    branch = Scene(ground_z_m=0.0, boxes=[((2.0, -3.0, 1.78), (2.04, 3.0, 1.82))])
    cfg = PlannerConfig(memory_frames=memory_frames)
    planner = Rappids(np.array([[8.0, 0, 1.5]]), cfg)
    rng = np.random.default_rng(2)
    worst = np.inf
    for i, x in enumerate(np.arange(0.6, 1.95, 0.15)):
        s = planner.state_from(int(i * 100e6), np.array([x, 0.0, 1.5]), np.array([1.5, 0.0, 0.0]))
        cam = _camera(s.position_m)
        res = planner.plan(branch.render(cam, K), K, cam, s, s.stamp_ns, rng)
        if res.stats.decision == "new":
            worst = min(worst, _clearance_after_start(res.trajectory, branch, cfg.start_free_radius_m))
    return worst, cfg.planning_radius_m


def test_obstacles_that_left_the_view_are_remembered():
    worst, radius = _under_a_branch(memory_frames=20)
    assert worst >= radius - 1e-6
    # without the memory, a trajectory just under the branch (out of view by then) gets through
    worst_blind, _ = _under_a_branch(memory_frames=0)
    assert worst_blind < radius
