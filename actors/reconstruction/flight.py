"""What counting gets from a flight, and nothing more: frames, poses, camera config, the mission's trees.

`FlightData` is the in-memory form that every source fills: the reconstruction actor (from its input
streams), a flight directory (`flight_dir.py`) and the MCAP flight log reader. It never holds the
orchard's fruit table; simulation truth for scoring travels separately (`score.py`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from actors.messages import CameraIntrinsics, Detections, Odometry
from actors.mission import Mission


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

    @property
    def has_poses(self) -> bool:
        return len(self.odometry) >= 1

    def poses(self) -> PoseTrack:
        return PoseTrack(self.odometry)


class PoseTrack:
    """world_from_body at any stamp: linear in position, slerp in orientation, held at the ends."""

    def __init__(self, odometry: list[Odometry]) -> None:
        if not odometry:
            raise ValueError("pose track: no odometry samples")
        odometry = sorted(odometry, key=lambda o: o.stamp_ns)
        self.t = np.array([o.stamp_ns for o in odometry], dtype=np.int64)
        self.p = np.array([o.position_m for o in odometry], dtype=np.float64).reshape(-1, 3)
        q = np.array([o.orientation_wxyz for o in odometry], dtype=np.float64).reshape(-1, 4)
        self.rot = Rotation.from_quat(q[:, [1, 2, 3, 0]])  # scipy wants x, y, z, w
        keep = np.concatenate([[True], np.diff(self.t) > 0])
        self.t, self.p, self.rot = self.t[keep], self.p[keep], self.rot[np.flatnonzero(keep)]
        self._slerp = Slerp(self.t.astype(np.float64), self.rot) if len(self.t) > 1 else None

    def covers(self, stamp_ns: int, slack_ns: int = 0) -> bool:
        return self.t[0] - slack_ns <= stamp_ns <= self.t[-1] + slack_ns

    def world_from_body(self, stamp_ns: int) -> np.ndarray:
        s = float(np.clip(stamp_ns, self.t[0], self.t[-1]))
        m = np.eye(4)
        if self._slerp is None:
            m[:3, :3], m[:3, 3] = self.rot[0].as_matrix(), self.p[0]
            return m
        m[:3, :3] = self._slerp([s]).as_matrix()[0]
        m[:3, 3] = [np.interp(s, self.t.astype(np.float64), self.p[:, i]) for i in range(3)]
        return m
