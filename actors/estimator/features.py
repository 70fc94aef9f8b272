"""Stereo feature tracks with OpenCV: KLT from frame to frame on the left image, KLT left to right.

Tracks are checked forward-backward and with a RANSAC fundamental matrix; stereo matches must lie
on the same rectified row. New corners fill the image where tracks are sparse.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TrackerConfig:
    max_features: int = 150
    min_distance_px: int = 15
    quality: float = 0.01
    window_px: int = 21
    # Two levels above a 320 x 240 image follow about 70 px of motion, more than a 15 Hz frame holds; a
    # third (40 x 30) is mostly window, where KLT spends its iterations for nothing.
    pyramid_levels: int = 2
    # Left to right the search is along a row and short (a 95 mm baseline: about 16 px at 1 m at
    # 320 px wide).
    stereo_pyramid_levels: int = 2
    fb_max_px: float = 1.0  # forward-backward disagreement that drops a track
    ransac_px: float = 1.5
    stereo_row_px: float = 1.5  # rectified: a right match must sit on the left point's row
    min_disparity_px: float = 0.25
    # Shi-Tomasi score (cv2.cornerMinEigenVal, 5 px block, 8-bit image) a new corner must reach. `quality`
    # is relative to the best corner where new ones may go, so a textureless view (bare ground, sky) would
    # still yield `max_features` corners of sensor noise, which KLT "tracks" to random places; noise
    # scores below about 3e-4 here, real corners above 5e-3.
    min_eigenvalue: float = 1e-3


@dataclass
class FrameFeatures:
    ids: np.ndarray  # (N,) int64
    left_px: np.ndarray  # (N, 2) float64
    right_px: np.ndarray  # (N, 2), NaN where no stereo match


class StereoTracker:
    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._prev: np.ndarray | None = None
        self._pts = np.zeros((0, 2), np.float32)
        self._ids = np.zeros(0, np.int64)
        self._next_id = 0
        self._lk = dict(
            winSize=(self.config.window_px, self.config.window_px),
            maxLevel=self.config.pyramid_levels,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
        )
        self._lk_stereo = dict(self._lk, maxLevel=self.config.stereo_pyramid_levels)
        # The way back only has to tell a track within `fb_max_px` of its start from one that is not:
        # a tenth of that is precision enough, and it stops KLT well before the forward pass's 0.01 px.
        self._back = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.1 * self.config.fb_max_px)

    def _round_trip(self, a: np.ndarray, b: np.ndarray, pts: np.ndarray, lk: dict):
        """KLT from a to b, then back from b to a for the points that made it there: the points in b
        (N, 2) and which of them came back to within `fb_max_px` of where they started."""
        p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts.reshape(-1, 1, 2), None, **lk)
        p1 = p1.reshape(-1, 2)
        ok = st.ravel() == 1
        idx = np.flatnonzero(ok)
        if len(idx):
            back, st2, _ = cv2.calcOpticalFlowPyrLK(
                b, a, p1[idx].reshape(-1, 1, 2), None, **dict(lk, criteria=self._back)
            )
            fb = np.linalg.norm(back.reshape(-1, 2) - pts[idx], axis=1)
            ok[idx] = (st2.ravel() == 1) & (fb < self.config.fb_max_px)
        return p1, ok

    def _track(self, prev: np.ndarray, cur: np.ndarray) -> None:
        if not len(self._pts):
            return
        p1, ok = self._round_trip(prev, cur, self._pts, self._lk)
        h, w = cur.shape
        ok &= (p1[:, 0] >= 0) & (p1[:, 0] < w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] < h - 1)
        if ok.sum() >= 12:
            _, inl = cv2.findFundamentalMat(
                self._pts[ok], p1[ok], cv2.FM_RANSAC, self.config.ransac_px, 0.999
            )
            if inl is not None:
                idx = np.flatnonzero(ok)
                ok[idx[inl.ravel() == 0]] = False
        self._pts, self._ids = p1[ok].astype(np.float32), self._ids[ok]

    def _detect(self, cur: np.ndarray) -> None:
        need = self.config.max_features - len(self._pts)
        if need <= 0:
            return
        mask = np.full(cur.shape, 255, np.uint8)
        for x, y in self._pts:
            cv2.circle(mask, (int(x), int(y)), self.config.min_distance_px, 0, -1)
        corners, score = cv2.goodFeaturesToTrackWithQuality(
            cur, need, self.config.quality, self.config.min_distance_px, mask, blockSize=5
        )
        if corners is None or not len(corners):
            return
        # Corners come strongest first and each is kept or dropped before weaker ones are looked at,
        # so dropping those under the floor afterwards gives what a detector with that floor would.
        corners = corners.reshape(-1, 2)[score.ravel() >= self.config.min_eigenvalue].astype(np.float32)
        if not len(corners):
            return  # nothing but noise to track
        self._pts = np.concatenate([self._pts, corners])
        self._ids = np.concatenate([self._ids, np.arange(self._next_id, self._next_id + len(corners))])
        self._next_id += len(corners)

    def _stereo(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        out = np.full((len(self._pts), 2), np.nan)
        if not len(self._pts):
            return out
        p1, ok = self._round_trip(left, right, self._pts, self._lk_stereo)
        disparity = self._pts[:, 0] - p1[:, 0]
        ok &= np.abs(p1[:, 1] - self._pts[:, 1]) < self.config.stereo_row_px
        ok &= disparity > self.config.min_disparity_px
        out[ok] = p1[ok]
        return out

    def process(self, left: np.ndarray, right: np.ndarray | None) -> FrameFeatures:
        if self._prev is not None:
            self._track(self._prev, left)
        self._detect(left)
        self._prev = left
        right_px = self._stereo(left, right) if right is not None else np.full((len(self._pts), 2), np.nan)
        return FrameFeatures(self._ids.copy(), self._pts.astype(np.float64), right_px)
