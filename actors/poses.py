"""Poses over time: world_from_body (4, 4) from an estimate's position and orientation, at any stamp.

Two interpolations, each for its user. `pose_at` blends the two estimates either side of one stamp
(linear in position, normalised-linear in orientation): the planner asks it once per depth frame from a
short rolling history whose estimates are milliseconds apart, where that blend and a slerp agree.
`PoseTrack` holds a whole recorded flight and slerps it at many stamps (counting after the flight).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from actors.frames import quat_to_matrix
from actors.messages import Odometry


def pose_matrix(position_m, orientation_wxyz) -> np.ndarray:
    """world_from_body (4, 4) of a position and a (w, x, y, z) orientation."""
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(orientation_wxyz)
    t[:3, 3] = position_m
    return t


def pose_at(history: Sequence[Odometry], stamp_ns: int) -> np.ndarray:
    """world_from_body at `stamp_ns` from estimates in stamp order: linear in position, normalised-linear
    in orientation between the two estimates around it; the nearest end outside them."""
    newer = next((o for o in history if o.stamp_ns >= stamp_ns), None)
    older = next((o for o in reversed(history) if o.stamp_ns <= stamp_ns), None)
    if newer is None or older is None or newer.stamp_ns == older.stamp_ns:
        o = newer or older
        return pose_matrix(o.position_m, o.orientation_wxyz)
    w = (stamp_ns - older.stamp_ns) / (newer.stamp_ns - older.stamp_ns)
    q0, q1 = np.asarray(older.orientation_wxyz, float), np.asarray(newer.orientation_wxyz, float)
    if q0 @ q1 < 0:
        q1 = -q1
    q = (1 - w) * q0 + w * q1
    p = (1 - w) * np.asarray(older.position_m) + w * np.asarray(newer.position_m)
    return pose_matrix(p, q / np.linalg.norm(q))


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

    def shifted(self, offsets_m: np.ndarray) -> PoseTrack:
        """The same track with `offsets_m` (one (3,) per sample, in stamp order) added to its positions."""
        out = object.__new__(PoseTrack)
        out.t, out.rot, out._slerp = self.t, self.rot, self._slerp
        out.p = self.p + np.asarray(offsets_m, np.float64).reshape(self.p.shape)
        return out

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
