"""Paths through, over and beside an orchard, the camera poses along them, and their mission files.

A path is a polyline sampled every `step_m` metres; the vehicle's heading (yaw) follows the direction
of travel, its body stays level. Rows run along world x; the gaps between rows are found from the
trunk positions, so the same functions work on a generated orchard or one loaded from `orchard.npz`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from actors.mission import Mission, MissionTree
from sim.cameras import Rig, rig_from_settings
from sim.orchard import PART_GROUND, Orchard, TreeInfo
from sim.species import SPECIES

ROW_GAP_MIN_M = 1.5  # trunks further apart than this across the rows belong to different rows
HEADLAND_M = 2.0  # block paths turn this far beyond the canopy's ends: room to turn clear of the crowns


@dataclass
class Path:
    kind: str  # "through_canopy", "over_canopy", "ground", "row_line"
    points_m: np.ndarray  # (N, 3) body positions, world frame
    yaw_rad: np.ndarray  # (N,) heading, along the direction of travel
    height_m: float  # height of the body above the ground (0 for the ground vehicle)
    step_m: float
    vehicle: str = "multirotor"

    def __len__(self) -> int:
        return len(self.points_m)

    def world_from_body(self) -> np.ndarray:
        return body_poses(self.points_m, self.yaw_rad)

    def camera_poses(self, rig: Rig) -> np.ndarray:
        """(P, C, 4, 4) world_from_camera for every sample and camera of the rig."""
        return rig.world_from_cameras(self.world_from_body())

    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.points_m, axis=0), axis=1).sum())


# -- orchard layout ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    trees: list[TreeInfo]
    row_y_m: np.ndarray  # (R,) mean trunk y per row, ascending
    x_range_m: tuple[float, float]  # canopy extent along the rows
    y_range_m: tuple[float, float]
    canopy_top_m: float
    crown_half_width_m: float  # typical half-width of a crown across the rows
    fruit_height_m: float  # median fruit height: a natural flight height through the canopy

    @property
    def row_spacing_m(self) -> float:
        return float(np.median(np.diff(self.row_y_m))) if len(self.row_y_m) > 1 else 0.0

    def gap_y_m(self, outer: bool = True) -> np.ndarray:
        """Centres of the gaps between rows; with `outer`, also one lane outside each edge row."""
        y = self.row_y_m
        inner = 0.5 * (y[1:] + y[:-1])
        if not outer:
            return inner
        off = 0.5 * self.row_spacing_m if len(y) > 1 else self.crown_half_width_m + 1.0
        return np.concatenate([[y[0] - off], inner, [y[-1] + off]])


def layout(orchard: Orchard) -> Layout:
    """Rows and extents of an orchard; rows from its tree table, or clustered from the trunk positions."""
    if orchard.trees:
        trees = list(orchard.trees)
    else:
        trunks = orchard.trunk_positions()
        ids = sorted(trunks, key=lambda t: (trunks[t][1], trunks[t][0]))
        ys = np.array([trunks[t][1] for t in ids])
        row_of = (
            np.concatenate([[0], np.cumsum(np.diff(ys) > ROW_GAP_MIN_M)]) if len(ids) else np.zeros(0, int)
        )
        trees = []
        for r in np.unique(row_of):
            members = sorted((t for t, rr in zip(ids, row_of) if rr == r), key=lambda t: trunks[t][0])
            trees += [
                TreeInfo(int(t), int(r), i, tuple(float(v) for v in trunks[t])) for i, t in enumerate(members)
            ]
    if not trees:
        raise ValueError("orchard has no trees: cannot lay a path through it")
    rows = sorted({t.row for t in trees})
    row_y = np.array([np.mean([t.trunk_xy[1] for t in trees if t.row == r]) for r in rows])
    plant = orchard.face_part != PART_GROUND
    used = np.zeros(len(orchard.vertices), bool)
    used[orchard.faces[plant].ravel()] = True
    pts = orchard.vertices[used]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    # crown half-width: the 95th percentile of |y - trunk y| over leaf and fruit faces of each tree
    ids = np.array([t.tree_id for t in trees])
    trunk_y = np.full(max(ids.max(), int(orchard.face_tree.max(initial=0))) + 2, np.nan)
    trunk_y[ids] = [t.trunk_xy[1] for t in trees]
    crown = plant & (orchard.face_part >= 2) & (orchard.face_tree >= 0)
    dev = np.abs(orchard.vertices[orchard.faces[crown, 0], 1] - trunk_y[orchard.face_tree[crown]])
    half = float(np.nanpercentile(dev, 95)) if np.isfinite(dev).any() else 1.0
    xr, yr = (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))
    return Layout(trees, row_y, xr, yr, float(hi[2]), half, fruit_height_m(orchard))


def _layout(orchard: Orchard | Layout) -> Layout:
    return orchard if isinstance(orchard, Layout) else layout(orchard)


def fruit_height_m(orchard: Orchard) -> float:
    """Median height of the fruit: a natural flight height through the canopy."""
    if orchard.n_fruit:
        return float(np.median(orchard.fruit_center[:, 2]))
    fz = orchard.vertices[orchard.faces[orchard.face_part != PART_GROUND][:, 0], 2]
    return float(np.median(fz))


# -- sampling ----------------------------------------------------------------------------------
def sample_polyline(corners: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step_m` of arc length along a polyline (first and last corner included), and yaw.

    The yaw at a sample is the heading of the segment it lies on (at a corner: the segment leaving it).
    """
    if step_m <= 0:
        raise ValueError(f"step_m must be > 0, got {step_m}")
    c = np.asarray(corners, dtype=float).reshape(-1, 3)
    seg = np.diff(c, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-9
    if not keep.any():
        return c[:1].copy(), np.zeros(1)
    c = np.concatenate([c[:1], c[1:][keep]])
    seg, seg_len = seg[keep], seg_len[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    n = int(np.floor(cum[-1] / step_m + 1e-9))
    s = np.arange(n + 1) * step_m
    if cum[-1] - s[-1] > 1e-6:
        s = np.append(s, cum[-1])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    pts = c[k] + seg[k] * ((s - cum[k]) / seg_len[k])[:, None]
    yaw = np.arctan2(seg[k, 1], seg[k, 0])
    return pts, yaw


def body_poses(points_m: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(N, 4, 4) world_from_body, level, heading `yaw_rad` (0 = along +x, counter-clockwise)."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    y = np.asarray(yaw_rad, dtype=float).reshape(-1)
    out = np.zeros((len(p), 4, 4))
    out[:, 0, 0], out[:, 0, 1] = np.cos(y), -np.sin(y)
    out[:, 1, 0], out[:, 1, 1] = np.sin(y), np.cos(y)
    out[:, 2, 2] = out[:, 3, 3] = 1.0
    out[:, :3, 3] = p
    return out


def yaw_along(points_m: np.ndarray) -> np.ndarray:
    """Heading along a sequence of points (each towards the next; the last keeps the one before)."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros(len(p))
    d = np.diff(p, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.append(yaw, yaw[-1])


# -- patterns ----------------------------------------------------------------------------------
def lawnmower(lanes_y_m: np.ndarray, x_range_m: tuple[float, float], z_m: float, step_m: float):
    """A boustrophedon over lanes at the given y: along +x on the first lane, back along -x, ..."""
    x0, x1 = x_range_m
    corners = []
    for i, y in enumerate(np.asarray(lanes_y_m, dtype=float)):
        a, b = (x0, x1) if i % 2 == 0 else (x1, x0)
        corners += [(a, y, z_m), (b, y, z_m)]
    return sample_polyline(np.array(corners), step_m)


def through_canopy(
    orchard: Orchard | Layout, height_m: float | None = None, step_m: float = 0.5, margin_m: float = 1.0
):
    """Lawn-mower down every row gap and outside the edge rows at `height_m` (default: median fruit z)."""
    path = every_alley(orchard, height_m, step_m, headland_m=margin_m)
    path.kind = "through_canopy"
    return path


# -- block paths: every alley, turns at the headlands -----------------------------------------
@dataclass(frozen=True)
class Alley:
    """A lane along the rows: between two rows, or outside an edge row (index 0 and the last).

    It runs from headland to headland: `x0_m` and `x1_m` lie `headland_m` beyond the canopy's ends.
    """

    index: int
    y_m: float
    x0_m: float
    x1_m: float

    @property
    def length_m(self) -> float:
        return self.x1_m - self.x0_m


def alleys(orchard: Orchard | Layout, headland_m: float = HEADLAND_M) -> list[Alley]:
    """Every alley of a block, in order across the rows: each row has one on either side."""
    if headland_m < 0:
        raise ValueError(f"headland_m must be >= 0, got {headland_m}")
    lay = _layout(orchard)
    x0, x1 = lay.x_range_m[0] - headland_m, lay.x_range_m[1] + headland_m
    return [Alley(i, float(y), x0, x1) for i, y in enumerate(lay.gap_y_m(outer=True))]


def alley_corners(
    lanes: Sequence[Alley], height_m: float, home_xy: tuple[float, float] | None = None
) -> np.ndarray:
    """Corners of a route down `lanes` in turn, alternately from the first headland (x0) and back,
    turning along a headland between lanes.

    With `home_xy` (on the first headland's line) the route starts there, runs along that headland
    to the first lane, and comes back to it at the end: down the last lane again if that one ended at
    the far headland (a lane just flown is known to be free), then along the first headland.
    """
    if not len(lanes):
        raise ValueError("a route needs at least one alley")
    z = float(height_m)
    corners = []
    if home_xy is not None:
        corners.append((float(home_xy[0]), float(home_xy[1]), z))
        corners.append((lanes[0].x0_m, float(home_xy[1]), z))
    for k, lane in enumerate(lanes):
        ends = (lane.x0_m, lane.x1_m) if k % 2 == 0 else (lane.x1_m, lane.x0_m)
        corners += [(ends[0], lane.y_m, z), (ends[1], lane.y_m, z)]
    if home_xy is not None:
        last = lanes[-1]
        if len(lanes) % 2 == 1:
            corners.append((last.x0_m, last.y_m, z))
        corners += [(last.x0_m, float(home_xy[1]), z), (float(home_xy[0]), float(home_xy[1]), z)]
    return np.array(corners)


def alley_route(
    lanes: Sequence[Alley],
    height_m: float,
    step_m: float = 0.5,
    home_xy: tuple[float, float] | None = None,
    kind: str = "alley_route",
) -> Path:
    """The path of `alley_corners`, sampled every `step_m`."""
    pts, yaw = sample_polyline(alley_corners(lanes, height_m, home_xy), step_m)
    return Path(kind, pts, yaw, float(height_m), step_m)


def every_alley(
    orchard: Orchard | Layout,
    height_m: float | None = None,
    step_m: float = 0.5,
    headland_m: float = HEADLAND_M,
) -> Path:
    """The block path: every alley in turn (both sides of every row, the outer sides of the first
    and last rows too), turning at the headlands, at `height_m` (default: the median fruit height)."""
    lay = _layout(orchard)
    h = lay.fruit_height_m if height_m is None else float(height_m)
    return alley_route(alleys(lay, headland_m), h, step_m, kind="every_alley")


def over_canopy(
    orchard: Orchard | Layout,
    height_m: float | None = None,
    clearance_m: float = 1.5,
    step_m: float = 0.5,
    margin_m: float = 1.0,
):
    """Lawn-mower above each row's crowns at `height_m` (default: canopy top + `clearance_m`)."""
    lay = _layout(orchard)
    h = lay.canopy_top_m + clearance_m if height_m is None else float(height_m)
    x = (lay.x_range_m[0] - margin_m, lay.x_range_m[1] + margin_m)
    pts, yaw = lawnmower(lay.row_y_m, x, h, step_m)
    return Path("over_canopy", pts, yaw, h, step_m)


def ground(orchard: Orchard | Layout, step_m: float = 0.5, margin_m: float = 1.0):
    """A ground vehicle down every row gap (and outside the edge rows); its body sits at z = 0."""
    lay = _layout(orchard)
    x = (lay.x_range_m[0] - margin_m, lay.x_range_m[1] + margin_m)
    pts, yaw = lawnmower(lay.gap_y_m(outer=True), x, 0.0, step_m)
    return Path("ground", pts, yaw, 0.0, step_m, vehicle="ground")


def row_line(
    orchard: Orchard | Layout, height_m: float, gap: int = 0, step_m: float = 0.5, margin_m: float = 1.0
):
    """A straight line along +x down the centre of inner row gap `gap` (0 = between rows 0 and 1)."""
    lay = _layout(orchard)
    gaps = lay.gap_y_m(outer=False)
    if not len(gaps):
        raise ValueError("row_line needs an orchard of at least two rows")
    if not 0 <= gap < len(gaps):
        raise ValueError(f"gap must be 0..{len(gaps) - 1}, got {gap}")
    x0, x1 = lay.x_range_m[0] - margin_m, lay.x_range_m[1] + margin_m
    y = float(gaps[gap])
    pts, yaw = sample_polyline(np.array([(x0, y, height_m), (x1, y, height_m)]), step_m)
    return Path("row_line", pts, yaw, float(height_m), step_m)


def route_shape(points_m: np.ndarray) -> tuple[float, float]:
    """Length (m) and total turning (rad, the sum of heading changes) of a polyline of points."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    seg = np.diff(p, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    seg = seg[lengths > 1e-9]
    if len(seg) < 2:
        return float(lengths.sum()), 0.0
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
    return float(lengths.sum()), float(turn.sum())


# -- missions ----------------------------------------------------------------------------------
def mission_from_path(
    path: Path,
    rig: Rig,
    orchard: Orchard | list[TreeInfo],
    meta: dict | None = None,
    orchard_record: dict | None = None,
) -> Mission:
    """The mission file for flying `path` with `rig`: dense waypoints, their yaw, the trees.

    `orchard`: the orchard flown (its trees are found from it), or its tree table. `orchard_record`:
    how to grow that orchard again (`sim.studies.OrchardConfig.record`), for the mission's `orchard`.
    """
    table = orchard if isinstance(orchard, list) else _layout(orchard).trees
    trees = [MissionTree(t.tree_id, t.row, t.index, tuple(t.trunk_xy)) for t in table]
    species = (orchard_record or {}).get("species") or []
    # one crop: its fruit's typical size travels with the mission, as the count's scale
    kinds = {SPECIES[str(s).lower()].fruit.radius_m for s in species if str(s).lower() in SPECIES}
    p0 = path.points_m[0]
    return Mission(
        waypoints_m=path.points_m.copy(),
        height_m=float(path.height_m),
        rig=rig.name,
        cameras=[c.to_settings() for c in rig.cameras],
        trees=trees,
        origin_m=(float(p0[0]), float(p0[1]), 0.0),
        origin_yaw_rad=float(path.yaw_rad[0]),
        yaw_rad=path.yaw_rad.copy(),
        vehicle=path.vehicle,
        sample_step_m=float(path.step_m),
        orchard=orchard_record,
        fruit_radius_m=kinds.pop() if len(kinds) == 1 else None,
        meta={"path": path.kind, **(meta or {})},
    )


def mission_camera_poses(mission: Mission) -> np.ndarray:
    """(P, C, 4, 4) world_from_camera at every waypoint of a mission (yaw along the path if not given)."""
    yaw = mission.yaw_rad if mission.yaw_rad is not None else yaw_along(mission.waypoints_m)
    rig = rig_from_settings(mission.rig, mission.cameras, mission.vehicle)
    return rig.world_from_cameras(body_poses(mission.waypoints_m, yaw))


__all__ = [
    "Alley",
    "Layout",
    "Path",
    "alley_corners",
    "alley_route",
    "alleys",
    "body_poses",
    "every_alley",
    "fruit_height_m",
    "ground",
    "layout",
    "lawnmower",
    "mission_camera_poses",
    "mission_from_path",
    "over_canopy",
    "route_shape",
    "row_line",
    "sample_polyline",
    "through_canopy",
    "yaw_along",
]
