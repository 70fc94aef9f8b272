"""The mission file: the path a planning study chose, in the form the onboard planner follows.

A JSON document, versioned by its `schema` field ("canopy.mission/1"), validated on load so that a
bad file is refused with the JSON path of the bad field and what was expected, e.g.
``waypoints_m[3]: expected [x, y, z] numbers``. It lives in `actors/` because the planner reads it
on the vehicle, where there is no orchard mesh: the trees (id, row, index, trunk position) travel
with the mission so that counting can say which tree a fruit hangs on.

Layout (all lengths in metres, world frame: x along the rows, y across, z up; angles in radians)::

    {"schema": "canopy.mission/1", "frame": "world",
     "origin": {"position_m": [x, y, z], "yaw_rad": 0.0},      # the takeoff pose
     "vehicle": "multirotor" | "ground", "height_m": 2.5, "sample_step_m": 0.5,
     "rig": "side_pair",
     "cameras": [{"name": "left", "hfov_deg": 90, "vfov_deg": 65, "width": 1280, "height": 800,
                  "max_depth_m": 5.0, "body_from_camera": [[...4], [...4], [...4], [...4]],
                  "rate_hz": 15.0, "exposure_time_s": 0.005}, ...],      # these two optional
     "speed_mps": 1.0,                                          # optional: the cruise speed planned
     "fruit_radius_m": 0.035,                                   # optional: the crop's typical fruit
     "waypoints_m": [[x, y, z], ...], "yaw_rad": [...],        # yaw_rad optional, one per waypoint
     "trees": [{"id": 0, "row": 0, "index": 0, "trunk_m": [x, y]}, ...],
     "orchard": {"generator": "weberpenn", "seed": 7, "species": ["walnut"], "rows": 2, ...},
     "meta": {...}}                                             # optional, free-form

`orchard` (optional) is the simulated orchard the mission was planned on, as the simulator records it
(`sim.studies.OrchardConfig.record`): enough to grow the same trees again, so that `canopy fly` flies
the mission through its own orchard. Only its shape is checked here; the simulator reads its fields.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA = "canopy.mission/1"
FRAME = "world"
VEHICLES = ("multirotor", "ground")
_KEYS = {
    "schema",
    "frame",
    "origin",
    "vehicle",
    "height_m",
    "sample_step_m",
    "rig",
    "cameras",
    "waypoints_m",
    "yaw_rad",
    "trees",
    "speed_mps",
    "fruit_radius_m",
    "orchard",
    "meta",
}
_REQUIRED = ("schema", "frame", "origin", "height_m", "rig", "cameras", "waypoints_m", "trees")


class MissionError(ValueError):
    """A mission file that does not follow the schema; the message starts with the bad field's path."""


@dataclass(frozen=True)
class CameraSettings:
    """One camera of the rig: field of view, resolution, depth of view, and its mount on the body (FLU)."""

    name: str
    hfov_deg: float
    vfov_deg: float
    width: int
    height: int
    max_depth_m: float
    body_from_camera: tuple[tuple[float, ...], ...]  # 4x4, camera axes OpenCV (x right, y down, z fwd)
    rate_hz: float | None = None  # frames per second the plan assumed (None: the flight's own)
    exposure_time_s: float | None = None  # shutter time the plan assumed (None: the flight's own)


@dataclass(frozen=True)
class MissionTree:
    tree_id: int
    row: int
    index: int
    trunk_m: tuple[float, float]


@dataclass(eq=False)  # arrays inside: compare missions with to_dict()
class Mission:
    waypoints_m: np.ndarray  # (N, 3) world frame
    height_m: float
    rig: str
    cameras: list[CameraSettings]
    trees: list[MissionTree]
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # takeoff position
    origin_yaw_rad: float = 0.0
    yaw_rad: np.ndarray | None = None  # (N,) heading at each waypoint, or None: along the path
    vehicle: str = "multirotor"
    sample_step_m: float | None = None
    speed_mps: float | None = None  # the cruise speed the plan chose; the planner flies no faster
    fruit_radius_m: float | None = None  # the crop's typical fruit radius: the count's scale
    frame: str = FRAME
    orchard: dict[str, Any] | None = None  # the simulated orchard it was planned on (module docstring)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # validating our own output the same way as a file keeps one definition of "valid"
        Mission.from_dict(self.to_dict())
        self.waypoints_m = np.asarray(self.waypoints_m, dtype=float).reshape(-1, 3)
        if self.yaw_rad is not None:
            self.yaw_rad = np.asarray(self.yaw_rad, dtype=float)

    def cruise_speed_mps(self, limit_mps: float) -> float:
        """The speed to fly it at: the planned speed, never above the vehicle's `limit_mps`."""
        return float(limit_mps) if self.speed_mps is None else min(float(limit_mps), self.speed_mps)

    # -- conversion --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "schema": SCHEMA,
            "frame": self.frame,
            "origin": {
                "position_m": [float(v) for v in self.origin_m],
                "yaw_rad": float(self.origin_yaw_rad),
            },
            "vehicle": self.vehicle,
            "height_m": float(self.height_m),
            "rig": self.rig,
            "cameras": [
                {
                    "name": c.name,
                    "hfov_deg": c.hfov_deg,
                    "vfov_deg": c.vfov_deg,
                    "width": c.width,
                    "height": c.height,
                    "max_depth_m": c.max_depth_m,
                    "body_from_camera": [list(r) for r in c.body_from_camera],
                    **{k: getattr(c, k) for k in _CAMERA_OPTIONAL if getattr(c, k) is not None},
                }
                for c in self.cameras
            ],
            "waypoints_m": np.asarray(self.waypoints_m, dtype=float).reshape(-1, 3).tolist(),
            "trees": [
                {"id": t.tree_id, "row": t.row, "index": t.index, "trunk_m": [float(v) for v in t.trunk_m]}
                for t in self.trees
            ],
        }
        if self.sample_step_m is not None:
            d["sample_step_m"] = float(self.sample_step_m)
        if self.yaw_rad is not None:
            d["yaw_rad"] = np.asarray(self.yaw_rad, dtype=float).tolist()
        if self.speed_mps is not None:
            d["speed_mps"] = float(self.speed_mps)
        if self.fruit_radius_m is not None:
            d["fruit_radius_m"] = float(self.fruit_radius_m)
        if self.orchard is not None:
            d["orchard"] = self.orchard
        if self.meta:
            d["meta"] = self.meta
        return d

    @classmethod
    def from_dict(cls, d: Any) -> Mission:
        _obj(d, "$")
        unknown = sorted(set(d) - _KEYS)
        if unknown:
            raise MissionError(f"{unknown[0]}: unknown field; expected one of {', '.join(sorted(_KEYS))}")
        if d.get("schema") != SCHEMA:  # the version first: another version's fields mean other things
            raise MissionError(f"schema: expected {SCHEMA!r}, got {d.get('schema')!r}")
        for key in _REQUIRED:
            if key not in d:
                raise MissionError(f"{key}: missing (required)")
        if d["frame"] != FRAME:
            raise MissionError(
                f"frame: expected {FRAME!r} (x along rows, y across, z up, metres), got {d['frame']!r}"
            )
        origin = _obj(d["origin"], "origin")
        pos = _vec(origin.get("position_m"), "origin.position_m", 3)
        oyaw = _num(origin.get("yaw_rad", 0.0), "origin.yaw_rad")
        vehicle = d.get("vehicle", "multirotor")
        if vehicle not in VEHICLES:
            raise MissionError(f"vehicle: expected one of {', '.join(VEHICLES)}, got {vehicle!r}")
        height = _num(d["height_m"], "height_m")
        step = None
        if "sample_step_m" in d:
            step = _num(d["sample_step_m"], "sample_step_m")
            if step <= 0:
                raise MissionError(f"sample_step_m: expected a number > 0, got {step}")
        rig = d["rig"]
        if not isinstance(rig, str) or not rig:
            raise MissionError(f"rig: expected a non-empty string, got {rig!r}")
        cams = _list(d["cameras"], "cameras")
        if not cams:
            raise MissionError("cameras: expected at least one camera")
        cameras = [_camera(c, f"cameras[{i}]") for i, c in enumerate(cams)]
        wps = _list(d["waypoints_m"], "waypoints_m")
        if not wps:
            raise MissionError("waypoints_m: expected at least one waypoint")
        waypoints = [_vec(w, f"waypoints_m[{i}]", 3) for i, w in enumerate(wps)]
        yaw = None
        if "yaw_rad" in d:
            yl = _list(d["yaw_rad"], "yaw_rad")
            if len(yl) != len(waypoints):
                raise MissionError(
                    f"yaw_rad: expected {len(waypoints)} numbers (one per waypoint), got {len(yl)}"
                )
            yaw = np.array([_num(v, f"yaw_rad[{i}]") for i, v in enumerate(yl)])
        trees, seen = [], set()
        for i, t in enumerate(_list(d["trees"], "trees")):
            p = f"trees[{i}]"
            _obj(t, p)
            for k in ("id", "row", "index", "trunk_m"):
                if k not in t:
                    raise MissionError(f"{p}.{k}: missing (required)")
            tid = _int(t["id"], f"{p}.id")
            if tid in seen:
                raise MissionError(f"{p}.id: tree id {tid} appears twice")
            seen.add(tid)
            trunk = _vec(t["trunk_m"], f"{p}.trunk_m", 2)
            trees.append(MissionTree(tid, _int(t["row"], f"{p}.row"), _int(t["index"], f"{p}.index"), trunk))
        speed = None
        if "speed_mps" in d:
            speed = _num(d["speed_mps"], "speed_mps")
            if speed <= 0:
                raise MissionError(f"speed_mps: expected a number > 0, got {speed}")
        radius = None
        if "fruit_radius_m" in d:
            radius = _num(d["fruit_radius_m"], "fruit_radius_m")
            if not 0 < radius <= 0.5:
                raise MissionError(f"fruit_radius_m: expected a radius in (0, 0.5] m, got {radius}")
        orchard = d.get("orchard")
        if orchard is not None:
            _obj(orchard, "orchard")
        meta = d.get("meta", {})
        _obj(meta, "meta")
        m = cls.__new__(cls)
        m.waypoints_m = np.array(waypoints, dtype=float).reshape(-1, 3)
        m.height_m, m.rig, m.cameras, m.trees = height, rig, cameras, trees
        m.origin_m, m.origin_yaw_rad, m.yaw_rad = tuple(pos), oyaw, yaw
        m.vehicle, m.sample_step_m, m.frame, m.meta = vehicle, step, FRAME, dict(meta)
        m.speed_mps = speed
        m.fruit_radius_m = radius
        m.orchard = None if orchard is None else dict(orchard)
        return m

    # -- files -------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> Mission:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise MissionError(f"mission file {path}: cannot read ({exc.strerror})") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MissionError(
                f"mission file {path}: not JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
            ) from None
        try:
            return cls.from_dict(d)
        except MissionError as exc:
            raise MissionError(f"mission file {path}: {exc}") from None


# -- field checks: each names the JSON path and what it expected ------------------------------
def _obj(v: Any, path: str) -> dict:
    if not isinstance(v, dict):
        raise MissionError(f"{path}: expected an object, got {type(v).__name__}")
    return v


def _list(v: Any, path: str) -> list:
    if not isinstance(v, list):
        raise MissionError(f"{path}: expected a list, got {type(v).__name__}")
    return v


def _num(v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MissionError(f"{path}: expected a finite number, got {v!r}")
    return float(v)


def _int(v: Any, path: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise MissionError(f"{path}: expected an integer, got {v!r}")
    return v


def _vec(v: Any, path: str, n: int) -> tuple[float, ...]:
    names = {2: "[x, y]", 3: "[x, y, z]"}[n]
    ok = isinstance(v, list) and len(v) == n
    ok = ok and all(not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x) for x in v)
    if not ok:
        raise MissionError(f"{path}: expected {names} numbers, got {v!r}")
    return tuple(float(x) for x in v)


_CAMERA_OPTIONAL = ("rate_hz", "exposure_time_s")


def _camera(c: Any, path: str) -> CameraSettings:
    _obj(c, path)
    keys = ("name", "hfov_deg", "vfov_deg", "width", "height", "max_depth_m", "body_from_camera")
    for k in keys:
        if k not in c:
            raise MissionError(f"{path}.{k}: missing (required)")
    extra = sorted(set(c) - set(keys) - set(_CAMERA_OPTIONAL))
    if extra:
        raise MissionError(
            f"{path}.{extra[0]}: unknown field; expected one of {', '.join(keys + _CAMERA_OPTIONAL)}"
        )
    if not isinstance(c["name"], str):
        raise MissionError(f"{path}.name: expected a string, got {c['name']!r}")
    fov = {}
    for k in ("hfov_deg", "vfov_deg"):
        fov[k] = _num(c[k], f"{path}.{k}")
        if not 0.0 < fov[k] < 180.0:
            raise MissionError(f"{path}.{k}: expected degrees in (0, 180), got {fov[k]}")
    size = {}
    for k in ("width", "height"):
        size[k] = _int(c[k], f"{path}.{k}")
        if size[k] <= 0:
            raise MissionError(f"{path}.{k}: expected pixels > 0, got {size[k]}")
    depth = _num(c["max_depth_m"], f"{path}.max_depth_m")
    if depth <= 0:
        raise MissionError(f"{path}.max_depth_m: expected a number > 0, got {depth}")
    m = c["body_from_camera"]
    if not isinstance(m, list) or len(m) != 4:
        raise MissionError(f"{path}.body_from_camera: expected a 4x4 matrix (4 rows of 4 numbers)")
    rows = []
    for i, r in enumerate(m):
        if not isinstance(r, list) or len(r) != 4:
            raise MissionError(f"{path}.body_from_camera[{i}]: expected 4 numbers, got {r!r}")
        rows.append(tuple(_num(x, f"{path}.body_from_camera[{i}][{j}]") for j, x in enumerate(r)))
    rot = np.array([r[:3] for r in rows[:3]])
    if (
        not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6)
        or np.linalg.det(rot) < 0
        or rows[3] != (0, 0, 0, 1)
    ):
        raise MissionError(f"{path}.body_from_camera: expected a rigid transform (rotation + translation)")
    rate = _num(c["rate_hz"], f"{path}.rate_hz") if "rate_hz" in c else None
    if rate is not None and rate <= 0:
        raise MissionError(f"{path}.rate_hz: expected frames per second > 0, got {rate}")
    exposure = _num(c["exposure_time_s"], f"{path}.exposure_time_s") if "exposure_time_s" in c else None
    if exposure is not None and not (exposure >= 0 and (rate is None or exposure < 1.0 / rate)):
        raise MissionError(
            f"{path}.exposure_time_s: expected seconds >= 0 and shorter than a frame, got {exposure}"
        )
    return CameraSettings(
        c["name"], fov["hfov_deg"], fov["vfov_deg"], size["width"], size["height"], depth, tuple(rows),
        rate, exposure,
    )  # fmt: skip
