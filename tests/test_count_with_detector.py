"""The counting acceptance with the shipped detector in place of the renderer's ideal boxes.

The scenes of tests/test_count_acceptance.py, rendered at 640 x 480 (the size the model learnt rendered
fruit at) and detected at twice that size, as `canopy count` does: the whole chain, pixels to count.
(a), in CI: exactly 12. A real detector also boxes things that are not fruit and parts of fruit, which
the fruit-pixel check (a sunlit patch of soil has no fruit colour) and the nested-box filter (one fruit,
one box per frame) keep out of the count. (b) renders 3 rows of 400 frames: with
CANOPY_FULL_ACCEPTANCE=1 only, on the seeds in CANOPY_ROW_SEEDS (default 0,1,2).
"""

from __future__ import annotations

import os
from dataclasses import replace

import pytest
from test_count_acceptance import ORANGE_COUNT, STEP_M
from test_count_scenes import fly, row_of_five_flight, side_passes, small_orange_tree

from actors.detector.factory import FLIGHT_UPSCALE, flight_detector
from actors.reconstruction.count import count_flight
from actors.reconstruction.score import score, visible_truth


def _count_from_pixels(sim):
    detector = flight_detector(None, ORANGE_COUNT.tracker.low_thresh, 640, FLIGHT_UPSCALE)
    flight = replace(sim.flight, detections=None)  # counting must run the detector on the pixels
    result = count_flight(flight, ORANGE_COUNT, detect=detector.detect)
    gt = visible_truth([ft.fruit_ids for ft in sim.frame_truth], 3)
    s = score(result.fruit_xyz, result.fruit_tree, sim.table, gt)
    print(f"count {result.count}, {s}, timings {result.timings_s}")
    return result, s


@pytest.mark.slow
def test_small_tree_with_the_shipped_detector():
    orch = small_orange_tree(12)
    pts, yaw = side_passes((-1.1, 1.1), 0.0, 1.8, 1.4, STEP_M)
    result, s = _count_from_pixels(fly(orch, pts, yaw, width=640, height=480, render_images=True))
    assert s["ground_truth"] == 12
    assert result.count == 12 and s["recall"] == 1.0 and s["precision"] == 1.0
    assert result.stats["fruit_colour"]
    assert s["tree_accuracy"] == 1.0


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("CANOPY_FULL_ACCEPTANCE"), reason="renders 3 rows of 400 frames")
@pytest.mark.parametrize("seed", [int(s) for s in os.environ.get("CANOPY_ROW_SEEDS", "0,1,2").split(",")])
def test_row_of_five_trees_with_the_shipped_detector(seed):
    """(b) from pixels, held to the same bounds as with the renderer's boxes."""
    result, s = _count_from_pixels(row_of_five_flight(seed, 640, 480, STEP_M, render_images=True))
    assert abs(s["error_pct"]) <= 5.0 and s["precision"] >= 0.8 and s["recall"] >= 0.8
    assert s["tree_accuracy"] >= 0.9
