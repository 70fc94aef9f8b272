"""What counting gets from a flight, and nothing more: frames, poses, camera config, the mission's trees.

`FlightData` is the in-memory form that every source fills: the reconstruction actor (from its input
streams), a flight directory and the MCAP flight log (`flight_log.py`). It never holds the
orchard's fruit table; simulation truth for scoring travels separately (`score.py`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from actors.messages import CameraIntrinsics, Detections, Odometry
from actors.mission import Mission
from actors.poses import PoseTrack


@dataclass(frozen=True)
class CameraInfo:
    name: str
    intrinsics: CameraIntrinsics
    body_from_camera: np.ndarray  # (4, 4), camera axes OpenCV


@dataclass(frozen=True)
class FrameRef:
    """One recorded frame; the image is loaded on demand (only the detector needs pixels)."""

    stamp_ns: int
    camera: str
    load: Callable[[], np.ndarray] | None = None  # -> (H, W, 3) uint8 RGB
    name: str = ""

    def image(self) -> np.ndarray:
        if self.load is None:
            raise ValueError(f"frame {self.name or self.stamp_ns} of camera {self.camera} has no image")
        return self.load()


@dataclass(frozen=True)
class TreeRef:
    """A tree as the mission knows it: id and trunk position (world x, y in metres)."""

    tree_id: int
    trunk_xy_m: tuple[float, float]
    row: int = -1
    index: int = -1

    @classmethod
    def from_mission(cls, mission: Mission) -> list[TreeRef]:
        """The mission's tree table."""
        return [cls(t.tree_id, tuple(t.trunk_m), t.row, t.index) for t in mission.trees]


def tree_tables_differ(a: list[TreeRef], b: list[TreeRef], tol_m: float, names: tuple[str, str]) -> str:
    """Where tree table `a` and `b` (called `names`) disagree: the first tree of `a` that `b` lacks or
    has more than `tol_m` away, or another number of trees; "" when they agree."""
    first, second = names
    theirs = {t.tree_id: t.trunk_xy_m for t in b}
    for t in a:
        xy = theirs.get(t.tree_id)
        if xy is None or np.hypot(xy[0] - t.trunk_xy_m[0], xy[1] - t.trunk_xy_m[1]) > tol_m:
            there = "has no such tree" if xy is None else f"has it at ({xy[0]:.2f}, {xy[1]:.2f})"
            return (
                f"{first} has tree {t.tree_id} at ({t.trunk_xy_m[0]:.2f}, {t.trunk_xy_m[1]:.2f}), {second} "
                f"{there} ({len(a)} trees in {first}, {len(b)} in {second})"
            )
    return "" if len(a) == len(b) else f"{len(a)} trees in {first}, {len(b)} in {second}"


def other_orchard(
    flown: list[TreeRef], trees: list[TreeRef], odometry: list[Odometry], reach_m: float
) -> str:
    """Why `trees` (a mission's table) cannot be the trees of a flight that recorded `flown` and flew
    `odometry`, or "" when they can: a flown table that differs (another tree id, or a trunk more than
    half a metre away), or a path that never came within `reach_m` of any of them (no fruit it saw
    could hang on them; each would go to whichever trunk is least far)."""
    why = tree_tables_differ(flown, trees, 0.5, ("the flight's mission", "this one")) if flown else ""
    if not why and trees and odometry:
        path = np.array([o.position_m[:2] for o in odometry], float)
        nearest = float(cKDTree([t.trunk_xy_m for t in trees]).query(path)[0].min())
        if nearest > reach_m:
            why = f"the flight never came within {reach_m:g} m of its trees (nearest {nearest:.1f} m)"
    return why


def trees_from_mission(path: str | Path) -> list[TreeRef]:
    """The tree table of a mission file; MissionError (a ValueError) naming the file if it is unreadable."""
    return TreeRef.from_mission(Mission.load(path))


@dataclass
class FlightData:
    cameras: dict[str, CameraInfo]
    frames: list[FrameRef]
    odometry: list[Odometry]
    trees: list[TreeRef] = field(default_factory=list)
    detections: dict[tuple[str, int], Detections] | None = None  # (camera, stamp_ns) -> boxes, if recorded
    fruit_radius_m: float | None = None  # the crop's typical fruit, if the mission flown names it
    # frames -> (frame, image) for each, in any order: a source that reads its frames faster together than
    # one by one (a log, in one pass) sets it; None: `FrameRef.image` per frame
    image_stream: Callable[[Sequence[FrameRef]], Iterator[tuple[FrameRef, np.ndarray]]] | None = field(
        default=None, repr=False
    )

    def __post_init__(self) -> None:
        self.frames = sorted(self.frames, key=lambda f: (f.stamp_ns, f.camera))
        self.odometry = sorted(self.odometry, key=lambda o: o.stamp_ns)
        for f in self.frames:
            if f.camera not in self.cameras:
                raise ValueError(
                    f"flight: frame at {f.stamp_ns} ns is from camera {f.camera!r}, which the camera config "
                    f"does not describe (cameras: {', '.join(sorted(self.cameras)) or 'none'})"
                )

    @property
    def has_images(self) -> bool:
        return bool(self.frames) and all(f.load is not None for f in self.frames)

    def images(self, frames: Sequence[FrameRef] | None = None) -> Iterator[tuple[FrameRef, np.ndarray]]:
        """Each of `frames` (default: all) with its image, decoded once, in the order the source reads them
        fastest (not necessarily `frames`' order)."""
        frames = self.frames if frames is None else frames
        if self.image_stream is not None:
            yield from self.image_stream(frames)
        else:
            for f in frames:
                yield f, f.image()

    @property
    def has_poses(self) -> bool:
        return len(self.odometry) >= 1

    def poses(self) -> PoseTrack:
        return PoseTrack(self.odometry)
