"""Which pixels of a flight's images are fruit: histogram backprojection (Swain & Ballard, 1991).

A detector's box says where a fruit is, not how much of it shows: a fruit seen through a lattice of
leaves gets a box as large as an unhidden one. Counting needs the share of the fruit that showed (the
simulator's truth calls a fruit seen when a quarter of it does), so each box's fruit pixels are counted.
The colour model is learnt per flight, from the flight's own confident boxes against the pixels outside
every box, so it follows the species, the light and the camera without a fixed colour threshold.
OpenCV gives the colour space and the histograms; what is fruit is their ratio.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from actors.messages import Detections, Tracks
from actors.reconstruction.flight import FrameRef

_BINS = (30, 16, 16)  # hue, saturation, value
_TOPS = (180, 256, 256)  # OpenCV's 8-bit hue runs to 180
_RANGES = [v for top in _TOPS for v in (0, top)]  # cv2.calcHist's bin edges


def _hsv(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2HSV)


def _clip_boxes(boxes: np.ndarray, shape: tuple[int, ...], grow: float = 0.0) -> np.ndarray:
    """Integer pixel ranges [x1, x2) x [y1, y2) of xyxy boxes grown by `grow` of their size per side."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    pad = grow * np.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], axis=1)
    b = b + np.concatenate([-pad, pad], axis=1)
    h, w = shape[:2]
    lo = np.floor(b[:, :2]).astype(int)
    hi = np.ceil(b[:, 2:]).astype(int)
    return np.stack(
        [np.clip(lo[:, 0], 0, w), np.clip(lo[:, 1], 0, h), np.clip(hi[:, 0], 0, w), np.clip(hi[:, 1], 0, h)],
        axis=1,
    )


class FruitColour:
    """P(fruit | colour) as a lookup table on HSV; `fruit_pixels` counts the pixels above one half."""

    def __init__(self, fruit_hist: np.ndarray, background_hist: np.ndarray) -> None:
        f = fruit_hist / max(float(fruit_hist.sum()), 1.0)
        b = background_hist / max(float(background_hist.sum()), 1.0)
        # equal priors: a colour is fruit when fruit boxes show it more often than the background does
        self.table = (f / np.maximum(f + b, 1e-12) * 255.0).astype(np.float32)
        self.fruit_samples = int(fruit_hist.sum())
        self.background_samples = int(background_hist.sum())

    @classmethod
    def fit(
        cls,
        samples: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
        min_score: float = 0.5,
        core: float = 0.25,
        exclude_grow: float = 0.5,
    ) -> FruitColour:
        """From (rgb, boxes xyxy, scores) per frame: fruit colours from the middle of boxes scoring
        `min_score` or more (shrunk by `core` of their size per side, away from leaves at the rim),
        background from every pixel outside all boxes grown by `exclude_grow`."""
        fruit = np.zeros(_BINS, np.float32)
        back = np.zeros(_BINS, np.float32)
        for rgb, boxes, scores in samples:
            hsv = _hsv(rgb)
            fmask = np.zeros(hsv.shape[:2], np.uint8)
            bmask = np.full(hsv.shape[:2], 255, np.uint8)
            strong = np.asarray(boxes).reshape(-1, 4)[np.asarray(scores) >= min_score]
            for x1, y1, x2, y2 in _clip_boxes(strong, hsv.shape, -core):
                fmask[y1:y2, x1:x2] = 255
            for x1, y1, x2, y2 in _clip_boxes(boxes, hsv.shape, exclude_grow):
                bmask[y1:y2, x1:x2] = 0
            fruit += cv2.calcHist([hsv], [0, 1, 2], fmask, list(_BINS), _RANGES)
            back += cv2.calcHist([hsv], [0, 1, 2], bmask, list(_BINS), _RANGES)
        if fruit.sum() == 0:
            raise ValueError(f"fruit colour: no box scored >= {min_score}, so no fruit colour to learn")
        return cls(fruit, back)

    def probability(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) P(fruit | colour) in 0..255: the table looked up at each pixel's HSV bin."""
        hsv = _hsv(rgb).astype(np.int32)
        return self.table[tuple((hsv[..., c] * n) // top for c, (n, top) in enumerate(zip(_BINS, _TOPS)))]

    def fruit_pixels(self, rgb: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Per xyxy box, how many of its pixels are fruit."""
        boxes = np.asarray(boxes).reshape(-1, 4)
        if not len(boxes):
            return np.zeros(0, np.int64)
        mask = (self.probability(rgb) > 127).astype(np.uint8)
        integral = cv2.integral(mask)  # (H+1, W+1): any box's sum in four lookups
        x1, y1, x2, y2 = _clip_boxes(boxes, mask.shape).T
        return (integral[y2, x2] - integral[y1, x2] - integral[y2, x1] + integral[y1, x1]).astype(np.int64)


def flight_fruit_pixels(
    frames: list[FrameRef],
    detections: dict[tuple[str, int], Detections],
    tracks: dict[tuple[str, int], Tracks],
    sample_frames: int = 40,
) -> dict[tuple[str, int], np.ndarray] | None:
    """Per frame with tracks, the fruit pixels in each tracked box (aligned with `Tracks.boxes_xyxy`).

    The colour model learns from the detections of `sample_frames` frames spread over the flight.
    None when no detection is confident enough to learn fruit colour from.
    """
    step = max(1, len(frames) // sample_frames)
    sample = {
        (f.camera, f.stamp_ns): f.image() for f in frames[::step] if (f.camera, f.stamp_ns) in detections
    }
    try:
        colour = FruitColour.fit(
            (rgb, detections[k].boxes_xyxy, detections[k].scores) for k, rgb in sample.items()
        )
    except ValueError:
        return None
    out = {}
    for f in frames:
        k = (f.camera, f.stamp_ns)
        t = tracks.get(k)
        if t is not None and len(t.track_ids):
            out[k] = colour.fruit_pixels(sample[k] if k in sample else f.image(), t.boxes_xyxy)
    return out
