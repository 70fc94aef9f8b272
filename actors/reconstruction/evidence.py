"""Which landmarks stand for a fruit the flight showed well enough to count, from what it shows of each.

A landmark counts when three things hold, each judged on the flight's own evidence:

- *located*: its views pin its centre down to within a share of the fruit's radius (the largest standard
  deviation of its position, from the geometry of its views and the box centres' scatter measured on
  the flight; `triangulate._position_sigmas`). Few views, rays meeting at a narrow angle, a depth
  left to the box size, or residuals that fit no one point (a track that mixed two fruit) leave it
  loose, and a loose landmark may be any of its neighbours, or none: two touching fruit are only two
  radii apart.
- *fruit-coloured*: most of its views hold fruit colour (the colour model learnt from the flight's own
  confident boxes, `fruit_pixels.py`), so a box on a leaf or on soil that stays put does not count.
- *one fruit's size*: most of its views' boxes are no larger than one fruit at the landmark's depth,
  within the spread of box size against depth that the flight's own well-triangulated tracks show
  (the depth prior's calibration: three of its standard deviations), so a box over a bunch does not
  stand for one fruit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.reconstruction.triangulate import Landmarks

REASONS = ("not_located", "not_fruit_coloured", "not_one_fruit")


@dataclass(frozen=True)
class Evidence:
    counted: np.ndarray  # (L,) bool
    reason: np.ndarray  # (L,) index into REASONS of the first test a landmark failed, -1 if counted

    def summary(self) -> dict[str, int]:
        return {name: int(np.sum(self.reason == k)) for k, name in enumerate(REASONS)}


def fruit_evidence(landmarks: Landmarks, fruit_radius_m: float, max_sigma_radii: float) -> Evidence:
    """Per landmark, whether it counts and, if not, why (the first test it failed, in REASONS' order)."""
    n = len(landmarks)
    sigma = np.asarray(landmarks.position_sigma_m, np.float64)
    if len(sigma) != n:
        raise ValueError(f"evidence: {len(sigma)} position sigmas for {n} landmarks (poses needed)")
    located = sigma <= max_sigma_radii * fruit_radius_m
    st = landmarks.stats
    scale, spread = float(st.get("depth_prior_scale", 1.0)), float(st.get("depth_prior_sigma_log", 0.0))
    largest = (scale * np.exp(3.0 * spread)) ** 2  # box area over the whole fruit's box
    coloured = np.ones(n, bool)
    one_fruit = np.ones(n, bool)
    for k in range(n):
        box = np.asarray(landmarks.seen_share[k], np.float64) if landmarks.seen_share else np.zeros(0)
        if len(box):
            one_fruit[k] = np.mean(box <= largest) > 0.5
        fruit = np.asarray(landmarks.fruit_share[k], np.float64) if landmarks.fruit_share else np.zeros(0)
        measured = fruit[~np.isnan(fruit)]
        if len(measured):  # frames whose pixels were not read say nothing of colour
            coloured[k] = np.mean(measured > 0) > 0.5
    reason = np.full(n, -1, np.int64)
    for k, ok in reversed(list(enumerate((located, coloured, one_fruit)))):
        reason[~ok] = k
    return Evidence(reason < 0, reason)
