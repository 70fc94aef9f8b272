"""The fair scorer on a real count: the small orange tree (12 fruit, ideal boxes, true poses)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from test_count_acceptance import ORANGE_COUNT, STEP_M
from test_count_scenes import fly, side_passes, small_orange_tree

from actors.messages import Detections
from actors.reconstruction.count import count_flight
from actors.reconstruction.score import MUST, PipelineTrace, fruit_levels, score_flight

DEPTH_OF_VIEW_M = 5.0  # sim.cameras.Camera's default, which the side-pair rig keeps


@pytest.fixture(scope="module")
def small_flight():
    orch = small_orange_tree(12)
    pts, yaw = side_passes((-1.1, 1.1), 0.0, 1.8, 1.4, STEP_M)
    return fly(orch, pts, yaw, width=320, height=240)


def _score(sim, flight):
    result = count_flight(flight, ORANGE_COUNT)
    odom = flight.odometry
    s = score_flight(
        result.fruit_xyz, result.fruit_tree, sim.frame_truth, sim.table, DEPTH_OF_VIEW_M, odom, odom,
        PipelineTrace.from_count(result), [t.tree_id for t in flight.trees],
    )  # fmt: skip
    return result, s


def test_an_exact_count_scores_clean(small_flight):
    sim = small_flight
    result, s = _score(sim, sim.flight)
    assert result.count == 12
    assert s["must"] <= 12 <= s["must"] + s["either_way"] and s["fruit_on_trees"] == 12
    assert s["world"]["precision"] == 1.0 and s["world"]["recall"] == 1.0
    assert s["aligned"]["precision"] == 1.0 and s["aligned"]["recall"] == 1.0
    assert abs(s["aligned"]["yaw_deg"]) < 1e-9 and s["aligned"]["ate_rmse_m"] < 1e-9  # true poses
    assert s["trees"] == 1 and s["trees_in_band"] == 1
    assert not s["errors"]["missed"] and not s["errors"]["extra"] and s["errors"]["wrong_tree"] == 0
    json.dumps(s)


def test_a_fruit_the_detector_never_boxes_is_missed_as_not_detected(small_flight):
    sim = small_flight
    level = fruit_levels(sim.frame_truth, sim.table, DEPTH_OF_VIEW_M)
    lost = int(sim.table.fruit_id[np.flatnonzero(level == MUST)[0]])
    dets = {}
    for ft in sim.frame_truth:  # the ideal detections are the truth boxes: drop the lost fruit's
        key = (ft.camera, ft.stamp_ns)
        d = sim.flight.detections[key]
        keep = np.asarray(ft.fruit_ids) != lost
        dets[key] = Detections(d.stamp_ns, d.camera, d.boxes_xyxy[keep], d.scores[keep], d.class_ids[keep])
    result, s = _score(sim, replace(sim.flight, detections=dets))
    assert result.count == 11
    assert s["errors"]["missed"] == [
        {**s["errors"]["missed"][0], "fruit": lost, "cause": "not_detected"}
    ]  # fmt: skip
    assert s["aligned"]["recall"] == pytest.approx((s["must"] - 1) / s["must"])
