"""The counting acceptance with the shipped detector in place of the renderer's ideal boxes.

The scenes of tests/test_count_acceptance.py, rendered at 640 x 480 (the size the model learnt rendered
fruit at) and detected at twice that size, as `canopy count` does: the whole chain, pixels to count.
(a): exactly 12. A real detector also boxes things that are not fruit and parts of fruit, which the
fruit-pixel check (a sunlit patch of soil has no fruit colour) and the nested-box filter (one fruit, one
box per frame) keep out of the count. (b): two trees of the row, scored by the fair scorer. Both run in CI.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
from test_count_acceptance import ORANGE_COUNT, STEP_M
from test_count_scenes import fly, row_of_five_flight, side_passes, small_orange_tree

from actors.detector.factory import FLIGHT_UPSCALE, flight_detector
from actors.reconstruction.count import count_flight
from actors.reconstruction.score import PipelineTrace, score_flight

DEPTH_OF_VIEW_M = 5.0  # the side-pair rig's cameras (sim.cameras.Camera's default)
DEMO_STEP_M = 1.0 / 15.0  # the demo's flight: 1 m/s, frames at 15 Hz
# the two trees' pass clearly shows only a handful of fruit: the floors allow one miss or one extra there
PRECISION_FLOOR, RECALL_FLOOR = 0.8, 0.8


def _count_from_pixels(sim):
    detector = flight_detector(None, ORANGE_COUNT.tracker.low_thresh, 640, FLIGHT_UPSCALE)
    flight = replace(sim.flight, detections=None)  # counting must run the detector on the pixels
    result = count_flight(flight, ORANGE_COUNT, detect=detector.detect)
    odom = flight.odometry
    s = score_flight(
        result.fruit_xyz, result.fruit_tree, sim.frame_truth, sim.table, DEPTH_OF_VIEW_M, odom, odom,
        PipelineTrace.from_count(result), [t.tree_id for t in flight.trees],
    )  # fmt: skip
    print(f"count {result.count}, must {s['must']}, either way {s['either_way']}, world {s['world']}")
    print(f"errors {s['errors']['missed_must']} {s['errors']['unmatched_estimates']}")
    print(f"timings {result.timings_s}")
    return result, s


@pytest.mark.slow
def test_small_tree_with_the_shipped_detector():
    orch = small_orange_tree(12)
    pts, yaw = side_passes((-1.1, 1.1), 0.0, 1.8, 1.4, STEP_M)
    result, s = _count_from_pixels(fly(orch, pts, yaw, width=640, height=480, render_images=True))
    assert s["must"] <= 12 <= s["must"] + s["either_way"] and s["fruit_on_trees"] == 12
    assert result.count == 12 and s["world"]["recall"] == 1.0 and s["world"]["precision"] == 1.0
    assert result.stats["fruit_colour"]
    assert s["errors"]["wrong_tree"] == 0


@pytest.mark.slow
def test_row_of_two_trees_with_the_shipped_detector():
    """(b) from pixels, two trees of the row at the demo's frame spacing (1 m/s at 15 Hz), held to the fair
    score: the count within the band in total, and precision and recall after matching to must fruit
    first, then to either-way fruit (true poses, so the world frame is the aligned one)."""
    sim = row_of_five_flight(0, 640, 480, DEMO_STEP_M, render_images=True, trees=2)
    result, s = _count_from_pixels(sim)
    assert s["must"] <= result.count <= s["must"] + s["either_way"], s
    assert s["world"]["precision"] >= PRECISION_FLOOR and s["world"]["recall"] >= RECALL_FLOOR, s["world"]
    assert s["errors"]["wrong_tree"] <= 0.1 * result.count
