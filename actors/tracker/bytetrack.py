"""ByteTrack: multi-object tracking by associating every detection box, the weak ones too.

Zhang et al. (2022): detections are split at `track_thresh`; the confident ones are matched first to
every live track (tracked and lost) on IoU fused with the detection score; the weak ones (score above
`low_thresh`) are then matched to the tracked tracks still unmatched, which is what keeps a track alive
through occlusion and motion blur, while weak clutter never starts a track. Track motion is a
constant-velocity Kalman filter on (cx, cy, aspect, h) with noise proportional to the box height.
Assignment is ByteTrack's: the matching that minimises the sum of (cost - threshold) over its pairs
(scipy's linear_sum_assignment on an augmented matrix).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class ByteTrackConfig:
    """Thresholds are on detection scores (0..1); match thresholds are gates on the cost 1 - similarity."""

    track_thresh: float = 0.5  # high / low split
    low_thresh: float = 0.1  # weaker detections are ignored
    new_track_margin: float = 0.1  # a new track needs score >= track_thresh + margin
    match_thresh: float = 0.8  # first association: cost 1 - IoU * score (fused)
    low_match_thresh: float = 0.5  # second association: cost 1 - IoU
    unconfirmed_match_thresh: float = 0.7  # tracks seen once, matched to what is left
    fuse_score: bool = True
    track_buffer: int = 30  # frames a lost track is kept, at 30 fps
    frame_rate_hz: float = 30.0
    duplicate_iou: float = 0.85  # a tracked and a lost track this alike are one object
    match_buffer: float = 0.0  # boxes grow by this share of their size on each side for matching (C-BIoU)
    motion_prior: bool = True  # new tracks start with the median image velocity of the settled tracks
    std_weight_position: float = 1.0 / 20
    std_weight_velocity: float = 1.0 / 160

    def __post_init__(self) -> None:
        if not 0.0 <= self.low_thresh < self.track_thresh <= 1.0:
            raise ValueError(
                f"bytetrack config: need 0 <= low_thresh < track_thresh <= 1, got {self.low_thresh}, "
                f"{self.track_thresh}"
            )
        if self.track_buffer < 0:
            raise ValueError(f"bytetrack config: track_buffer must be >= 0 frames, got {self.track_buffer}")
        if self.match_buffer < 0:
            raise ValueError(f"bytetrack config: match_buffer must be >= 0, got {self.match_buffer}")

    @property
    def max_time_lost(self) -> int:
        return int(round(self.frame_rate_hz / 30.0 * self.track_buffer))


# ----------------------------------------------------------------------------------- box helpers


def xyxy_to_xyah(b: np.ndarray) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    return np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2, w / np.maximum(h, 1e-9), h], axis=1)


def xyah_to_xyxy(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64).reshape(-1, 4)
    h = m[:, 3]
    w = m[:, 2] * h
    return np.stack([m[:, 0] - w / 2, m[:, 1] - h / 2, m[:, 0] + w / 2, m[:, 1] + h / 2], axis=1)


def buffered(b: np.ndarray, share: float) -> np.ndarray:
    """Boxes grown by `share` of their width and height on each side (the buffered IoU of C-BIoU,
    Yang et al. 2023): small, fast boxes that moved past each other between frames overlap again."""
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    pad = share * np.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], axis=1)
    return b + np.concatenate([-pad, pad], axis=1)


def _overlaps(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairwise intersection areas of xyxy boxes, and the areas of `a` and of `b`."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    tl = np.maximum(a[:, None, :2], b[None, :, :2])
    br = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(br - tl, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    return inter, area_a, area_b


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) intersection over union of xyxy boxes."""
    inter, area_a, area_b = _overlaps(a, b)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def nested_duplicates(boxes: np.ndarray, scores: np.ndarray, share: float) -> np.ndarray:
    """Mask of boxes to keep: a box sharing `share` or more of the smaller one's area with a better-scoring
    kept box goes.

    A detector can put a second box on part of one fruit (its visible half, beside a leaf) that IoU-based
    NMS keeps, since a small box inside a large one has a low IoU; one fruit has one box per frame.
    """
    inter, area, _ = _overlaps(boxes, boxes)
    nested = inter >= share * np.maximum(np.minimum(area[:, None], area[None, :]), 1e-12)
    order = np.argsort(-np.asarray(scores), kind="stable")
    keep = np.ones(len(area), bool)
    for k, i in enumerate(order):  # greedy, best first, as in NMS
        if keep[i]:
            later = order[k + 1 :]
            keep[later[nested[i, later]]] = False
    return keep


def assign(cost: np.ndarray, thresh: float) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """One-to-one matching minimising the sum of (cost - thresh) over the chosen pairs, ByteTrack's
    objective (lapjv with `cost_limit`): a pair costing `thresh` or more is never taken, and one
    confident pair beats two marginal ones, where a plain Hungarian would take as many pairs as it can.

    Solved exactly on the square matrix [[C, R], [K, 0]]: R (rows x rows) and K (cols x cols) are
    thresh / 2 on the diagonal and forbidden elsewhere, so leaving a row and a column unmatched costs
    thresh and matching them costs their c.
    """
    cost = np.asarray(cost, dtype=np.float64)
    n, m = cost.shape
    if n == 0 or m == 0:
        return [], list(range(n)), list(range(m))
    big = np.full((n + m, n + m), np.inf)
    big[:n, :m] = np.where(cost < thresh, cost, np.inf)  # NaN compares False: forbidden too
    big[n:, m:] = 0.0
    big[np.arange(n), m + np.arange(n)] = thresh / 2.0
    big[n + np.arange(m), np.arange(m)] = thresh / 2.0
    rows, cols = linear_sum_assignment(big)
    pairs = [(int(r), int(c)) for r, c in zip(rows, cols) if r < n and c < m]
    used_r = {r for r, _ in pairs}
    used_c = {c for _, c in pairs}
    return pairs, [r for r in range(n) if r not in used_r], [c for c in range(m) if c not in used_c]


# ----------------------------------------------------------------------------------- Kalman filter


class BoxKalman:
    """Constant velocity on (cx, cy, aspect, h); one step per frame; noise scales with box height."""

    def __init__(self, std_weight_position: float, std_weight_velocity: float) -> None:
        self.wp, self.wv = std_weight_position, std_weight_velocity
        self.F = np.eye(8)
        self.F[:4, 4:] = np.eye(4)
        self.H = np.eye(4, 8)

    def initiate(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean = np.concatenate([z, np.zeros(4)])
        h = z[3]
        std = np.array(
            [2 * self.wp * h, 2 * self.wp * h, 1e-2, 2 * self.wp * h]
            + [10 * self.wv * h, 10 * self.wv * h, 1e-5, 10 * self.wv * h]
        )
        return mean, np.diag(std**2)

    def predict(self, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All tracks at once: means (K, 8), covariances (K, 8, 8)."""
        h = means[:, 3]
        std = np.stack(
            [self.wp * h, self.wp * h, np.full_like(h, 1e-2), self.wp * h]
            + [self.wv * h, self.wv * h, np.full_like(h, 1e-5), self.wv * h],
            axis=1,
        )
        q = np.zeros_like(covs)
        idx = np.arange(8)
        q[:, idx, idx] = std**2
        return means @ self.F.T, self.F @ covs @ self.F.T + q

    def update(self, mean: np.ndarray, cov: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = mean[3]
        r = np.diag(np.array([self.wp * h, self.wp * h, 1e-1, self.wp * h]) ** 2)
        s = self.H @ cov @ self.H.T + r
        gain = np.linalg.solve(s, self.H @ cov).T  # (8, 4) = P H^T S^-1 (S symmetric)
        mean = mean + gain @ (z - self.H @ mean)
        cov = cov - gain @ s @ gain.T
        return mean, 0.5 * (cov + cov.T)


# ----------------------------------------------------------------------------------- tracks


class TrackState(Enum):
    TRACKED = 1
    LOST = 2
    REMOVED = 3


@dataclass
class Track:
    track_id: int
    mean: np.ndarray
    cov: np.ndarray
    score: float
    box_xyxy: np.ndarray  # the detection matched in the last frame it was seen
    start_frame: int
    end_frame: int  # the last frame it was matched
    hits: int = 1
    state: TrackState = TrackState.TRACKED
    activated: bool = False
    history: list[tuple[int, np.ndarray, float]] = field(default_factory=list)  # (frame, box, score) matched

    def __post_init__(self) -> None:
        if not self.history:
            self.history.append(
                (self.start_frame, np.asarray(self.box_xyxy, dtype=np.float64), float(self.score))
            )

    def predicted_xyxy(self) -> np.ndarray:
        return xyah_to_xyxy(self.mean[:4])[0]


class ByteTracker:
    """Feed `update(boxes_xyxy, scores)` once per frame; it returns the tracks matched in that frame."""

    def __init__(self, config: ByteTrackConfig | None = None) -> None:
        self.config = config or ByteTrackConfig()
        self.kf = BoxKalman(self.config.std_weight_position, self.config.std_weight_velocity)
        self.frame_id = 0
        self.tracked: list[Track] = []
        self.lost: list[Track] = []
        self._next_id = 1
        self.confirmed: list[Track] = []  # every track ever confirmed, with its history (for counting)

    def _predict(self, tracks: list[Track]) -> None:
        if not tracks:
            return
        means = np.stack([t.mean for t in tracks])
        covs = np.stack([t.cov for t in tracks])
        lost = np.array([t.state is not TrackState.TRACKED for t in tracks])
        means[lost, 7] = 0.0  # a lost box stops growing
        means, covs = self.kf.predict(means, covs)
        for t, m, c in zip(tracks, means, covs):
            t.mean, t.cov = m, c

    def _match_update(self, t: Track, box: np.ndarray, score: float) -> None:
        if not t.activated:
            self.confirmed.append(t)
        t.mean, t.cov = self.kf.update(t.mean, t.cov, xyxy_to_xyah(box)[0])
        t.box_xyxy = np.asarray(box, dtype=np.float64)
        t.score = float(score)
        t.end_frame = self.frame_id
        t.hits += 1
        t.state = TrackState.TRACKED
        t.activated = True
        t.history.append((self.frame_id, t.box_xyxy, t.score))

    def _cost(self, tracks: list[Track], boxes: np.ndarray, scores: np.ndarray, fuse: bool) -> np.ndarray:
        pred = np.array([t.predicted_xyxy() for t in tracks]).reshape(-1, 4)
        b = self.config.match_buffer
        sim = iou_matrix(buffered(pred, b), buffered(boxes, b)) if b > 0 else iou_matrix(pred, boxes)
        if fuse and self.config.fuse_score:
            sim = sim * scores[None, :]
        return 1.0 - sim

    def update(self, boxes_xyxy: np.ndarray, scores: np.ndarray) -> list[Track]:
        cfg = self.config
        self.frame_id += 1
        boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if len(boxes) != len(scores):
            raise ValueError(f"bytetrack: {len(boxes)} boxes but {len(scores)} scores")
        valid = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        hi = valid & (scores >= cfg.track_thresh)
        lo = valid & (scores > cfg.low_thresh) & (scores < cfg.track_thresh)
        hb, hs = boxes[hi], scores[hi]
        lb, ls = boxes[lo], scores[lo]

        unconfirmed = [t for t in self.tracked if not t.activated]
        confirmed = [t for t in self.tracked if t.activated]
        pool = confirmed + self.lost
        self._predict(pool + unconfirmed)

        # 1. confident detections against every confirmed track, lost ones included
        pairs, un_tracks, un_hi = assign(self._cost(pool, hb, hs, fuse=True), cfg.match_thresh)
        for r, c in pairs:
            self._match_update(pool[r], hb[c], hs[c])
        # 2. weak detections against the tracked tracks still unmatched
        remaining = [pool[r] for r in un_tracks if pool[r].state is TrackState.TRACKED]
        pairs2, un_rem, _ = assign(self._cost(remaining, lb, ls, fuse=False), cfg.low_match_thresh)
        for r, c in pairs2:
            self._match_update(remaining[r], lb[c], ls[c])
        for r in un_rem:
            remaining[r].state = TrackState.LOST
        # 3. tracks seen once, against the confident detections left over
        hb2, hs2 = hb[un_hi], hs[un_hi]
        pairs3, un_unconf, un_hi2 = assign(
            self._cost(unconfirmed, hb2, hs2, fuse=True), cfg.unconfirmed_match_thresh
        )
        for r, c in pairs3:
            self._match_update(unconfirmed[r], hb2[c], hs2[c])
        for r in un_unconf:
            unconfirmed[r].state = TrackState.REMOVED
        # 4. new tracks from confident detections nobody claimed
        prior = self._velocity_prior() if cfg.motion_prior else None
        for c in un_hi2:
            if hs2[c] >= cfg.track_thresh + cfg.new_track_margin:
                mean, cov = self.kf.initiate(xyxy_to_xyah(hb2[c])[0])
                if prior is not None:
                    mean[4:6] = prior * mean[3]
                t = Track(
                    self._next_id, mean, cov, float(hs2[c]), hb2[c].copy(), self.frame_id, self.frame_id
                )
                t.activated = self.frame_id == 1
                if t.activated:
                    self.confirmed.append(t)
                self._next_id += 1
                self.tracked.append(t)
        # 5. book-keeping: forget tracks lost too long, and lost twins of tracked ones
        everyone = self.tracked + self.lost
        for t in everyone:
            if t.state is TrackState.LOST and self.frame_id - t.end_frame > cfg.max_time_lost:
                t.state = TrackState.REMOVED
        tracked = [t for t in everyone if t.state is TrackState.TRACKED]
        lost = [t for t in everyone if t.state is TrackState.LOST]
        tracked, lost = self._drop_duplicates(tracked, lost)
        self.tracked, self.lost = tracked, lost
        return [t for t in self.tracked if t.activated and t.end_frame == self.frame_id]

    def _velocity_prior(self) -> np.ndarray | None:
        """Median image velocity (per pixel of box height) of tracks matched 3+ times and seen now.

        Not in the ByteTrack paper: when the camera moves, every fruit at a similar depth moves alike
        in the image, so a new track starts with that motion and is found again in the next frame even
        when the box moves by more than half its size per frame.
        """
        v = [t.mean[4:6] / max(t.mean[3], 1e-6) for t in self.tracked
             if t.activated and t.hits >= 3 and t.end_frame == self.frame_id]  # fmt: skip
        return np.median(np.array(v), axis=0) if v else None

    def _drop_duplicates(self, tracked: list[Track], lost: list[Track]) -> tuple[list[Track], list[Track]]:
        if not tracked or not lost:
            return tracked, lost
        a = np.array([t.predicted_xyxy() for t in tracked])
        b = np.array([t.predicted_xyxy() for t in lost])
        drop_t, drop_l = set(), set()
        for i, j in zip(*np.nonzero(iou_matrix(a, b) > self.config.duplicate_iou)):
            age_t = tracked[i].end_frame - tracked[i].start_frame
            age_l = lost[j].end_frame - lost[j].start_frame
            if age_t > age_l:
                drop_l.add(j)
            else:
                drop_t.add(i)
        return [t for i, t in enumerate(tracked) if i not in drop_t], [
            t for j, t in enumerate(lost) if j not in drop_l
        ]
