"""The RAPPIDS-style local planner: sample primitives in view, keep the cheapest that is safe.

Per depth frame (Bucki, Lee, Mueller 2020): candidates start at the current estimated state and end at
rest at goal points sampled in the camera's view (depth 1.5 to 3 m, duration 2 to 3 s), part of them
drawn around the pixel of a look-ahead point on the global path. Cost is minus the progress along the
global path per second plus a penalty for leaving the planned height (and two small terms of ours: mean
squared jerk, and a penalty for goals with little free view behind them, so that the planner steers
round a pole early instead of stopping in front of it). A candidate is input- and speed-checked only if
it beats the best cost so far, and collision-checked against the frame's pyramids only if that passes.
Here every candidate's primitive and cost are computed at once, and one compiled walk visits the
candidates in order of cost until one passes: the same rule with the fewest checks.
`actors/planner/naive.py` is the one-candidate-at-a-time loop that must choose the same.

With nothing new, the previous trajectory (checked when chosen; the world is taken as static) is
followed while it lasts, then the vehicle brakes to a hover; at rest and still stuck for a few frames it
backs off along the path it has just flown (known free) to get room to plan round the obstacle.

A depth image with almost no valid pixel is a broken camera, not an empty world (invalid pixels
otherwise count as free up to `invalid_depth_m`): such a frame is "blind", nothing is planned from
it, and the actor passes on no trajectory, so the flight manager's planner timeout ends the mission.

Budgets are counts by default (deterministic under the sim clock); a wall-clock budget needs a budget
clock passed in by the wiring on the vehicle.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from actors.messages import CameraIntrinsics, Trajectory
from actors.planner.feasibility import InputLimits, input_feasible, input_ok, speed_ok
from actors.planner.jit import kernel
from actors.planner.polyroots import WORKSPACE
from actors.planner.pyramids import (
    NEED_ROOM,
    PRECHECK_SAMPLES,
    PyramidSet,
    blocked_at,
    exit_time,
    has_room,
    surface_points,
    to_camera,
    trajectory_free,
)
from actors.trajectory import END_BRAKE, END_REST, Primitives, min_jerk, trajectory_message
from runtime.config_schema import setting


@dataclass(frozen=True)
class PlannerConfig:
    """The planner's parameters; those declared with `setting` are the vehicle file's `[planner]` keys."""

    vehicle_radius_m: float = setting(0.25, "radius of a sphere around the vehicle", unit="m", gt=0)
    safety_margin_m: float = setting(
        0.1, "added to the radius when planning: room for tracking and estimate errors", unit="m", ge=0
    )
    candidates_per_frame: int = setting(300, "candidate primitives per depth frame", ge=1)
    goal_depth_min_m: float = 1.5
    stuck_goal_depth_min_m: float = 0.6  # after a frame without a new trajectory: short side steps too
    goal_depth_max_m: float = 3.0
    duration_min_s: float = 2.0
    duration_max_s: float = 3.0
    bias_fraction: float = 0.6  # share of goals drawn around the look-ahead point's pixel
    bias_sigma_px: float = 14.0
    lookahead_m: float = 3.0
    max_speed_mps: float = setting(2.0, "speed limit of planned trajectories", unit="m/s", gt=0, le=15)
    limits: InputLimits = field(default_factory=InputLimits)
    height_weight_per_s_m2: float = 1.5  # cost per m^2 of height error (progress is in m/s)
    jerk_weight_s5_per_m2: float = 0.002  # cost per (m/s^3)^2 of mean squared jerk
    waypoint_radius_m: float = 0.75
    start_free_radius_m: float = 0.3  # around the current position, taken as free (the vehicle is there)
    near_depth_m: float = 1.0  # nearer than this (camera depth) trajectories are checked by samples
    memory_frames: int = 20  # near surface points of this many past frames count too (left the view)
    pyramid_block_px: int = 8
    pyramid_depth_bin_m: float = 0.25
    # What an invalid pixel (no return) counts as: an obstacle at this camera depth. 0 would be fully
    # conservative (unknown = occupied at the camera) but blinds the planner wherever the view runs out
    # of range, e.g. down a row; 4 m trusts the camera to see anything within 4 m, beyond the deepest
    # goal (3 m) plus the radius, so no trajectory relies on free space past it.
    invalid_depth_m: float = 4.0
    min_valid_depth_fraction: float = 0.02  # below this share of valid pixels a depth frame is blind
    check_chunk: int = 16
    max_checks_per_frame: int | None = None  # candidates input-checked per frame (deterministic budget)
    time_budget_s: float | None = None  # wall budget per frame, needs a budget clock
    keep_previous_min_s: float = 0.4  # follow the previous trajectory while it has this much left
    open_space_m: float = 3.0  # goals with less free view behind them than this are penalised
    open_space_weight_per_s: float = 0.8
    backoff_after_frames: int = 8  # frames without a new trajectory, at rest, before backing off
    backoff_max_speed_mps: float = 0.2
    backoff_m: float = 0.8
    backoff_speed_mps: float = 0.6
    brake_durations_s: tuple[float, ...] = (0.8, 1.1, 1.5, 2.0)  # the shortest feasible is used
    max_yaw_error_rad: float = math.radians(50.0)  # beyond this, stop and turn to the path first

    @property
    def planning_radius_m(self) -> float:
        return self.vehicle_radius_m + self.safety_margin_m

    def __post_init__(self) -> None:
        checks = [
            ("vehicle_radius_m", self.vehicle_radius_m > 0),
            ("candidates_per_frame", self.candidates_per_frame >= 1),
            ("goal_depth_min_m", 0 < self.goal_depth_min_m <= self.goal_depth_max_m),
            ("duration_min_s", 0 < self.duration_min_s <= self.duration_max_s),
            ("bias_fraction", 0.0 <= self.bias_fraction <= 1.0),
            ("max_speed_mps", self.max_speed_mps > 0),
            ("check_chunk", self.check_chunk >= 1),
            ("min_valid_depth_fraction", 0.0 <= self.min_valid_depth_fraction < 1.0),
        ]
        for name, ok in checks:
            if not ok:
                raise ValueError(f"PlannerConfig.{name}: invalid value {getattr(self, name)!r}")


@dataclass(frozen=True)
class PlanState:
    stamp_ns: int
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray


@dataclass
class PlanStats:
    candidates: int = 0
    input_checks: int = 0
    collision_checks: int = 0
    pyramids: int = 0
    pyramid_grow_attempts: int = 0
    chosen: int = -1
    decision: str = ""  # "new", "keep", "brake", "turn", "done", "backoff", "blind"
    cost: float = float("nan")


@dataclass
class PlanResult:
    trajectory: Trajectory | None  # None: keep following the previous one
    stats: PlanStats


# --------------------------------------------------------------------------- the global path


class GlobalPath:
    """A polyline of waypoints with the index of the one being flown to."""

    def __init__(self, waypoints_m, reach_radius_m: float = 0.75) -> None:
        w = np.asarray(waypoints_m, float)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) < 1:
            raise ValueError(f"waypoints_m: expected an (N, 3) array with N >= 1, got shape {w.shape}")
        if not np.isfinite(w).all():
            raise ValueError("waypoints_m: expected finite coordinates")
        self.waypoints = w
        self.reach_radius_m = float(reach_radius_m)
        self.points: np.ndarray | None = None  # the start position, then the waypoints
        self.index = 1  # into points: the waypoint being flown to
        self.done = False

    def start(self, position_m: np.ndarray) -> None:
        self.points = np.vstack([np.asarray(position_m, float)[None], self.waypoints])
        seg = np.diff(self.points, axis=0)
        self.cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])

    @property
    def started(self) -> bool:
        return self.points is not None

    @property
    def target(self) -> np.ndarray:
        return self.points[self.index]

    @property
    def waypoint_index(self) -> int:
        """Index into the mission's waypoints of the one being flown to."""
        return self.index - 1

    def update(self, position_m: np.ndarray) -> None:
        """Advance past waypoints reached (within the radius) or passed (beyond the plane through them)."""
        p = np.asarray(position_m, float)
        while not self.done:
            a, b = self.points[self.index - 1], self.points[self.index]
            last = self.index == len(self.points) - 1
            seg = b - a
            L2 = float(seg @ seg)
            passed = L2 > 1e-12 and float((p - a) @ seg) / L2 >= 1.0
            if np.linalg.norm(p - b) <= self.reach_radius_m or (passed and not last):
                if last:
                    self.done = True
                else:
                    self.index += 1
            else:
                break

    def _window(self) -> range:
        return range(max(1, self.index - 1), min(len(self.points), self.index + 2))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and planned height of the nearest point on the segments near the target, (M,) each."""
        pts = np.atleast_2d(points)
        best_d = np.full(len(pts), np.inf)
        s = np.zeros(len(pts))
        h = np.zeros(len(pts))
        for i in self._window():
            a, b = self.points[i - 1], self.points[i]
            seg = b - a
            L2 = float(seg @ seg)
            lam = np.zeros(len(pts)) if L2 < 1e-12 else np.clip((pts - a) @ seg / L2, 0.0, 1.0)
            q = a + lam[:, None] * seg
            d = np.linalg.norm(pts - q, axis=1)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            s = np.where(better, self.cum[i - 1] + lam * math.sqrt(L2), s)
            h = np.where(better, q[:, 2], h)
        return s, h

    def lookahead(self, position_m: np.ndarray, distance_m: float) -> np.ndarray:
        s0, _ = self.project(position_m)
        s_target = min(float(s0[0]) + distance_m, float(self.cum[-1]))
        i = int(np.searchsorted(self.cum, s_target, side="right"))
        i = min(max(i, 1), len(self.points) - 1)
        a, b = self.points[i - 1], self.points[i]
        L = self.cum[i] - self.cum[i - 1]
        lam = 0.0 if L < 1e-9 else (s_target - self.cum[i - 1]) / L
        return a + np.clip(lam, 0.0, 1.0) * (b - a)

    def heading_rad(self) -> float:
        seg = self.points[self.index] - self.points[self.index - 1]
        if np.hypot(seg[0], seg[1]) < 1e-6:
            return float("nan")
        return math.atan2(seg[1], seg[0])


# --------------------------------------------------------------------------- candidates


def sample_goals(
    rng: np.random.Generator,
    n: int,
    k: CameraIntrinsics,
    world_from_camera: np.ndarray,
    cfg: PlannerConfig,
    bias_point_w: np.ndarray | None = None,
    depth_min_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Goal points in the world (n, 3) at camera depths in range, and durations (n,)."""
    u = rng.uniform(-0.5, k.width - 0.5, n)
    v = rng.uniform(-0.5, k.height - 0.5, n)
    if bias_point_w is not None:
        pc = world_from_camera[:3, :3].T @ (np.asarray(bias_point_w) - world_from_camera[:3, 3])
        if pc[2] > 0.1:
            bu = k.fx * pc[0] / pc[2] + k.cx
            bv = k.fy * pc[1] / pc[2] + k.cy
            nb = int(round(cfg.bias_fraction * n))
            u[:nb] = np.clip(bu + cfg.bias_sigma_px * rng.standard_normal(nb), -0.5, k.width - 0.5)
            v[:nb] = np.clip(bv + cfg.bias_sigma_px * rng.standard_normal(nb), -0.5, k.height - 0.5)
    lo = cfg.goal_depth_min_m if depth_min_m is None else depth_min_m
    depth = rng.uniform(lo, cfg.goal_depth_max_m, n)
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(n)], axis=1)
    goals_c = rays * depth[:, None]
    goals_w = goals_c @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    durations = rng.uniform(cfg.duration_min_s, cfg.duration_max_s, n)
    return goals_w, durations


def candidate_costs(
    prims: Primitives, path: GlobalPath, cfg: PlannerConfig, open_beyond_m: np.ndarray | None = None
) -> np.ndarray:
    """Minus progress per second along the path, plus height and jerk penalties: (M,).

    `open_beyond_m` (M,), if given, is how far the depth image sees past each goal; goals with less than
    `open_space_m` behind them are penalised, so the planner steers around an obstacle early instead of
    stopping in front of it (RAPPIDS' cost alone is greedy there).
    """
    T = prims.duration_s
    ends = prims.position(np.stack([np.zeros_like(T), 0.5 * T, T], axis=1))  # (M, 3, 3)
    m = len(prims)
    s, h = path.project(np.moveaxis(ends, 1, 2).reshape(-1, 3))
    s, h = s.reshape(m, 3), h.reshape(m, 3)
    progress = (s[:, 2] - s[:, 0]) / T
    dz = ends[:, 2, 1:] - h[:, 1:]
    height = 0.5 * (dz**2).sum(axis=1)
    cost = -progress + cfg.height_weight_per_s_m2 * height + cfg.jerk_weight_s5_per_m2 * prims.cost()
    if open_beyond_m is not None and cfg.open_space_weight_per_s > 0:
        shortfall = np.clip(cfg.open_space_m - open_beyond_m, 0.0, cfg.open_space_m) / cfg.open_space_m
        cost = cost + cfg.open_space_weight_per_s * shortfall
    return cost


def open_beyond(
    goals_w: np.ndarray, depth_m: np.ndarray, k: CameraIntrinsics, world_from_camera, invalid_m: float
):
    """How far the depth image sees beyond each goal point along its pixel's ray: (M,)."""
    c = (goals_w - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]
    z = c[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(k.fx * c[:, 0] / z + k.cx + 0.5)
        v = np.floor(k.fy * c[:, 1] / z + k.cy + 0.5)
    ok = (z > 0) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    d = np.zeros(len(goals_w))
    ui, vi = u[ok].astype(int), v[ok].astype(int)
    seen = np.asarray(depth_m, float)[vi, ui]
    d[ok] = np.where(seen > 0, seen, invalid_m) - z[ok]
    return d


def _kernel_args(prims: Primitives, world_from_camera: np.ndarray, cfg: PlannerConfig):
    """The arrays and numbers the candidate kernels take after the frame (see `_passes`)."""
    return (
        np.ascontiguousarray(prims.coeffs, dtype=float),
        np.ascontiguousarray(prims.duration_s, dtype=float),
        np.ascontiguousarray(world_from_camera[:3, :3], dtype=float),
        np.ascontiguousarray(world_from_camera[:3, 3], dtype=float),
        cfg.limits.as_array(),
        float(cfg.max_speed_mps),
        float(cfg.start_free_radius_m),
    )


def first_passing(
    prims: Primitives,
    order,
    pyramids: PyramidSet,
    world_from_camera: np.ndarray,
    cfg: PlannerConfig,
    stats: PlanStats,
) -> int:
    """Index (into prims) of the first candidate in `order` that passes the input, the speed and then the
    collision check (each only if the one before passed), or -1."""
    args = _kernel_args(prims, world_from_camera, cfg)
    order = np.ascontiguousarray(order, dtype=np.int64)
    counts = np.zeros(2, np.int64)
    cc, ws = np.empty((3, prims.coeffs.shape[2])), np.empty(WORKSPACE)
    frame, start = pyramids.frame(), 0
    while True:
        chosen, start = _first_passing(frame, order, start, *args, counts, cc, ws)
        if chosen != NEED_ROOM:
            break
        frame = pyramids.make_room()
    stats.input_checks += int(counts[0])
    stats.collision_checks += int(counts[1])
    return int(chosen)


@kernel
def _passes(frame, i, coeffs, durations, rot, origin, limits, max_speed, free_m, counts, cc, ws):
    """Whether candidate i passes the input, the speed and then the collision check (each only if the
    one before passed). counts: input checks, collision checks; cc (3, D) and ws (polyroots.WORKSPACE)
    scratch."""
    c, t = coeffs[i], durations[i]
    counts[0] += 1
    if not input_ok(c, t, limits, ws, 0) or not speed_ok(c, t, max_speed, ws, 0):
        return False
    counts[1] += 1
    to_camera(c, rot, origin, cc)
    if blocked_at(frame, cc, 0.0, t, PRECHECK_SAMPLES, free_m):
        return False
    return trajectory_free(frame, cc, exit_time(c, t, free_m, ws, 0), t, ws, 0)


@kernel
def _first_passing(
    frame, order, start, coeffs, durations, rot, origin, limits, max_speed, free_m, counts, cc, ws
):
    """The candidate loop of `first_passing` from order[start]: (chosen or -1, where it stopped), or
    (NEED_ROOM, where to go on) when the pyramid set must grow first."""
    for n in range(start, len(order)):
        if not has_room(frame):
            return NEED_ROOM, n
        if _passes(
            frame, order[n], coeffs, durations, rot, origin, limits, max_speed, free_m, counts, cc, ws
        ):
            return order[n], n + 1
    return -1, len(order)


def select(
    prims: Primitives,
    costs: np.ndarray,
    pyramids: PyramidSet,
    world_from_camera: np.ndarray,
    cfg: PlannerConfig,
    stats: PlanStats,
    budget_left: Callable[[], bool] | None = None,
) -> int:
    """Index of the cheapest candidate that passes every check, or -1 (ties in cost: the lower index).

    The candidates are taken in order of cost from a heap, inside one kernel call per frame (and one
    more each time the pyramid set must make room). With a budget clock the walk comes back between
    growing chunks (`check_chunk`, doubling: the cheap ones failed, look further in bigger batches) for
    the budget to be asked; `max_checks_per_frame` caps the candidates taken."""
    n = len(costs)
    args = _kernel_args(prims, world_from_camera, cfg)
    heap = np.arange(n, dtype=np.int64)
    walk = np.array([-1, 0], np.int64)  # candidates left in the heap (-1: to be built), candidates taken
    counts = np.zeros(2, np.int64)
    cc, ws = np.empty((3, prims.coeffs.shape[2])), np.empty(WORKSPACE)
    limit = n if cfg.max_checks_per_frame is None else min(n, cfg.max_checks_per_frame)
    costs = np.ascontiguousarray(costs, dtype=float)
    frame, chunk_n, chosen = pyramids.frame(), cfg.check_chunk, -1
    while walk[1] < limit:
        if budget_left is not None and not budget_left():
            break
        stop = limit if budget_left is None else min(limit, int(walk[1]) + chunk_n)
        chunk_n *= 2
        while True:
            chosen = _cheapest_passing(frame, costs, heap, walk, stop, *args, counts, cc, ws)
            if chosen != NEED_ROOM:
                break
            frame = pyramids.make_room()
        if chosen >= 0:
            break
    stats.input_checks += int(counts[0])
    stats.collision_checks += int(counts[1])
    return int(chosen)


@kernel
def _before(costs, a, b):
    """Whether candidate a comes before b: cheaper, or as cheap and a lower index (NaN last), as a
    stable argsort orders them."""
    ca, cb = costs[a], costs[b]
    if ca < cb:
        return True
    if ca > cb:
        return False
    if ca == cb or (ca != ca and cb != cb):
        return a < b
    return cb != cb  # one of them is NaN: the other comes first


@kernel
def _sift_down(costs, heap, k, size):
    while True:
        first, left = k, 2 * k + 1
        if left < size and _before(costs, heap[left], heap[first]):
            first = left
        if left + 1 < size and _before(costs, heap[left + 1], heap[first]):
            first = left + 1
        if first == k:
            return
        heap[k], heap[first] = heap[first], heap[k]
        k = first


@kernel
def _heapify(costs, heap, walk):
    """heap (candidate indices) into a binary min-heap by `_before`; walk[0] its size."""
    size = len(heap)
    for k in range(size // 2 - 1, -1, -1):
        _sift_down(costs, heap, k, size)
    walk[0] = size


@kernel
def _cheapest_passing(
    frame, costs, heap, walk, stop, coeffs, durations, rot, origin, limits, max_speed, free_m, counts, cc, ws
):
    """`select`'s walk: candidates off the heap, cheapest first, until one passes (returned) or `stop`
    have been taken (-1); NEED_ROOM (before taking one) when the pyramid set must grow first."""
    if walk[0] < 0:
        _heapify(costs, heap, walk)
    while walk[1] < stop and walk[0] > 0:
        if not has_room(frame):
            return NEED_ROOM
        i = heap[0]
        walk[0] -= 1
        heap[0], heap[walk[0]] = heap[walk[0]], i  # the taken ones collect at the end, in reverse order
        _sift_down(costs, heap, 0, walk[0])
        walk[1] += 1
        if _passes(frame, i, coeffs, durations, rot, origin, limits, max_speed, free_m, counts, cc, ws):
            return i
    return -1


# --------------------------------------------------------------------------- the planner


class Rappids:
    """The planner's state across frames: the global path, the yaw held, the last trajectory."""

    def __init__(
        self,
        waypoints_m,
        config: PlannerConfig | None = None,
        budget_clock_ns: Callable[[], int] | None = None,
    ) -> None:
        self.cfg = config or PlannerConfig()
        self.path = GlobalPath(waypoints_m, self.cfg.waypoint_radius_m)
        self.budget_clock_ns = budget_clock_ns
        self.previous: Trajectory | None = None
        self.yaw_rad: float | None = None
        self.frames = 0
        self.last_stats = PlanStats()
        self.stuck_frames = 0
        self.flown: deque[np.ndarray] = deque(maxlen=100)  # flown positions, 0.1 m apart
        self.memory: deque[np.ndarray] = deque(maxlen=max(self.cfg.memory_frames, 1))  # near points, world

    @classmethod
    def from_mission(cls, mission, config: PlannerConfig | None = None, **kw) -> Rappids:
        """From anything with `waypoints_m` (N, 3) (the mission file's object)."""
        return cls(np.asarray(mission.waypoints_m, float), config, **kw)

    def state_from(self, stamp_ns: int, position_m, velocity_mps) -> PlanState:
        """The planning state: the estimate, with acceleration continued from the trajectory flown."""
        acc = np.zeros(3)
        if self.previous is not None:
            t = (stamp_ns - self.previous.start_ns) * 1e-9
            if t < self.previous.duration_s:
                acc = self.previous.evaluate(t, 2)
        return PlanState(int(stamp_ns), np.asarray(position_m, float), np.asarray(velocity_mps, float), acc)

    def _brake(self, state: PlanState, now_ns: int, yaw: float, kind: str = "brake") -> Trajectory:
        """Stop as quickly as the input limits allow (the shortest feasible of the brake durations)."""
        durations = np.asarray(self.cfg.brake_durations_s, float)
        prims = min_jerk(
            state.position_m,
            state.velocity_mps,
            state.acceleration_mps2,
            state.position_m,
            durations,
            END_BRAKE,
        )
        ok = input_feasible(prims, self.cfg.limits)
        i = int(np.argmax(ok)) if ok.any() else len(durations) - 1
        return trajectory_message(prims, i, now_ns, state.stamp_ns, yaw, kind)

    def _remaining_s(self, now_ns: int) -> float:
        if self.previous is None:
            return 0.0
        return self.previous.duration_s - (now_ns - self.previous.start_ns) * 1e-9

    def plan(
        self,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        world_from_camera: np.ndarray,
        state: PlanState,
        now_ns: int,
        rng: np.random.Generator,
    ) -> PlanResult:
        cfg = self.cfg
        stats = PlanStats()
        self.frames += 1
        if np.count_nonzero(depth_m > 0) < cfg.min_valid_depth_fraction * depth_m.size:
            stats.decision = "blind"
            return self._finish(PlanResult(None, stats))
        if not self.path.started:
            self.path.start(state.position_m)
        self.path.update(state.position_m)
        self._remember(state.position_m)
        heading = self.path.heading_rad()
        if self.yaw_rad is None:
            self.yaw_rad = heading if math.isfinite(heading) else 0.0
        if self.path.done:
            return self._finish(self._hover_at_end(state, now_ns, stats))
        if math.isfinite(heading):
            self.yaw_rad = heading
            # the camera must look where the path goes before candidates there can be seen
            body_yaw = _yaw_of(world_from_camera)
            if abs((heading - body_yaw + math.pi) % (2 * math.pi) - math.pi) > cfg.max_yaw_error_rad:
                return self._finish(self._stop_to_turn(state, now_ns, heading, stats))

        pyramids = PyramidSet(
            depth_m,
            intrinsics,
            cfg.planning_radius_m,
            cfg.pyramid_block_px,
            cfg.pyramid_depth_bin_m,
            invalid_depth_m=cfg.invalid_depth_m,
            near_depth_m=cfg.near_depth_m,
            remembered_points_c=self._remembered_in(world_from_camera),
        )
        self._memorise(depth_m, intrinsics, world_from_camera)
        bias = self.path.lookahead(state.position_m, cfg.lookahead_m)
        # stuck (the last frame found nothing new): also try short steps, to the side of what blocks
        stuck = self.last_stats.decision in ("brake", "keep")
        goals, durations = sample_goals(
            rng,
            cfg.candidates_per_frame,
            intrinsics,
            world_from_camera,
            cfg,
            bias,
            cfg.stuck_goal_depth_min_m if stuck else None,
        )
        prims = min_jerk(
            state.position_m, state.velocity_mps, state.acceleration_mps2, goals, durations, END_REST
        )
        beyond = open_beyond(goals, depth_m, intrinsics, world_from_camera, cfg.invalid_depth_m)
        costs = candidate_costs(prims, self.path, cfg, beyond)
        stats.candidates = len(prims)
        budget_left = None
        if cfg.time_budget_s is not None and self.budget_clock_ns is not None:
            t_end = self.budget_clock_ns() + int(cfg.time_budget_s * 1e9)
            budget_left = lambda: self.budget_clock_ns() < t_end  # noqa: E731
        i = select(prims, costs, pyramids, world_from_camera, cfg, stats, budget_left)
        stats.pyramids = len(pyramids)
        stats.pyramid_grow_attempts = pyramids.grow_attempts
        if i >= 0:
            self.stuck_frames = 0
            stats.chosen, stats.cost, stats.decision = i, float(costs[i]), "new"
            traj = trajectory_message(prims, i, now_ns, state.stamp_ns, self.yaw_rad, "track")
            self.previous = traj
            return self._finish(PlanResult(traj, stats))
        return self._finish(self._nothing_new(state, now_ns, stats))

    def _hover_at_end(self, state: PlanState, now_ns: int, stats: PlanStats) -> PlanResult:
        """The path is done: go to its last point and stay (a new trajectory only once)."""
        cfg = self.cfg
        stats.decision = "done"
        final = self.path.points[-1]
        dist = float(np.linalg.norm(final - state.position_m))
        T = max(cfg.duration_min_s, 2.0 * dist / max(cfg.max_speed_mps, 1e-3))
        prim = min_jerk(
            state.position_m, state.velocity_mps, state.acceleration_mps2, final[None], [T], END_REST
        )
        traj = None
        if self.previous is None or self.previous.kind != "hover":
            traj = trajectory_message(prim, 0, now_ns, state.stamp_ns, self.yaw_rad, "hover")
            self.previous = traj
        return PlanResult(traj, stats)

    def _stop_to_turn(self, state: PlanState, now_ns: int, heading: float, stats: PlanStats) -> PlanResult:
        """The camera looks too far off the path's heading: brake (once) and hold the new yaw."""
        stats.decision = "turn"
        if self.previous is not None and self.previous.kind == "brake" and self._remaining_s(now_ns) > 0:
            return PlanResult(None, stats)
        self.previous = self._brake(state, now_ns, heading)
        return PlanResult(self.previous, stats)

    def _nothing_new(self, state: PlanState, now_ns: int, stats: PlanStats) -> PlanResult:
        """No candidate passed. The previous trajectory was checked against the frame it was chosen from
        and the world is taken as static, so it is followed while it lasts; when it runs out, brake.
        Stopped for a while (an obstacle too close to plan round in view): back off along the flown path."""
        cfg = self.cfg
        self.stuck_frames += 1
        speed = float(np.linalg.norm(state.velocity_mps))
        if self.stuck_frames >= cfg.backoff_after_frames and speed < cfg.backoff_max_speed_mps:
            back = self._backoff(state, now_ns)
            if back is not None:
                self.stuck_frames = 0
                stats.decision = "backoff"
                self.previous = back
                return PlanResult(back, stats)
        remaining = self._remaining_s(now_ns)
        if self.previous is not None and (
            remaining >= cfg.keep_previous_min_s or (self.previous.kind == "brake" and remaining > 0)
        ):
            stats.decision = "keep" if self.previous.kind != "brake" else "brake"
            return PlanResult(None, stats)
        stats.decision = "brake"
        self.previous = self._brake(state, now_ns, self.yaw_rad)
        return PlanResult(self.previous, stats)

    def _memorise(self, depth_m, intrinsics: CameraIntrinsics, world_from_camera: np.ndarray) -> None:
        """Keep this frame's near surface points (world frame) for the near-field checks that follow."""
        if self.cfg.memory_frames <= 0:
            return
        reach = self.cfg.near_depth_m + self.cfg.planning_radius_m + 0.5
        pts = surface_points(depth_m, intrinsics, reach)
        self.memory.append(pts @ world_from_camera[:3, :3].T + world_from_camera[:3, 3])

    def _remembered_in(self, world_from_camera: np.ndarray) -> np.ndarray | None:
        if not self.memory:
            return None
        pts = np.vstack(list(self.memory))
        return (pts - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]

    def _remember(self, position_m: np.ndarray) -> None:
        if not self.flown or np.linalg.norm(position_m - self.flown[-1]) >= 0.1:
            self.flown.append(np.array(position_m, float))

    def _backoff(self, state: PlanState, now_ns: int) -> Trajectory | None:
        """Rest to rest back to a flown point `backoff_m` away, if the flown path there is straight (within
        0.1 m of the chord): space the vehicle has just flown through is free."""
        p = state.position_m
        pts = list(self.flown)
        for j in range(len(pts) - 1, -1, -1):
            if np.linalg.norm(pts[j] - p) >= self.cfg.backoff_m:
                chord = pts[j] - p
                L = float(np.linalg.norm(chord))
                between = np.array(pts[j:] + [p])
                lam = np.clip((between - p) @ chord / (L * L), 0.0, 1.0)
                dev = np.linalg.norm(between - (p + lam[:, None] * chord), axis=1).max()
                if dev > 0.1:
                    return None
                T = max(self.cfg.duration_min_s, 2.0 * L / self.cfg.backoff_speed_mps)
                prim = min_jerk(p, state.velocity_mps, state.acceleration_mps2, pts[j][None], [T], END_REST)
                return trajectory_message(prim, 0, now_ns, state.stamp_ns, self.yaw_rad, "track")
        return None

    def _finish(self, res: PlanResult) -> PlanResult:
        self.last_stats = res.stats
        return res


def _yaw_of(world_from_camera: np.ndarray) -> float:
    fwd = world_from_camera[:3, 2]  # the optical axis in the world
    return math.atan2(fwd[1], fwd[0])
