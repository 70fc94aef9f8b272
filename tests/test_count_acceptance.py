"""Counting in simulation, end to end: rendered fruit truth as an ideal detector, true odometry.

(a) one small orange tree with 12 fruit, two short passes: exactly 12, precision and recall 1 (CI).
(b) a row of 5 trees (slow, seeds 0, 1 and 2): in the fair scorer's band on every tree, tree right >= 90%.
Counting gets a FlightData only; the fruit table is used for scoring and a test deletes it.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pycolmap
import pytest
from test_count_scenes import fly, row_of_five_flight, side_passes, small_orange_tree

from actors.messages import FruitCount, RgbFrame
from actors.reconstruction.actor import ReconstructionActor
from actors.reconstruction.count import CountConfig, count_flight
from actors.reconstruction.flight_log import save_flight_dir
from actors.reconstruction.score import score, score_flight, visible_truth
from actors.reconstruction.triangulate import TriangulationConfig
from actors.recorder.mcap_writer import McapLogWriter
from canopy.cli import main
from canopy.scoring import DEFAULT_DEPTH_OF_VIEW_M, band_line
from runtime import Actor, Graph, Input, Policy, SimClock
from sim.species import ORANGE

STEP_M = 0.033  # 1 m/s at 30 frames per second
# the species' nominal radius and spread (as a mission would state them), never the orchard's fruit table
ORANGE_COUNT = CountConfig(
    fruit_radius_m=ORANGE.fruit.radius_m,
    triangulation=TriangulationConfig(fruit_radius_cv=ORANGE.fruit.radius_cv),
)


@pytest.fixture(scope="module")
def small_flight():
    orch = small_orange_tree(12)
    pts, yaw = side_passes((-1.1, 1.1), 0.0, 1.8, 1.4, STEP_M)
    return fly(orch, pts, yaw, width=320, height=240)


def _score(sim, result):
    gt = visible_truth([ft.fruit_ids for ft in sim.frame_truth], 3)
    return score(result.fruit_xyz, result.fruit_tree, sim.table, gt)


def test_small_tree_counts_exactly_twelve(small_flight):
    sim = small_flight
    result = count_flight(sim.flight, ORANGE_COUNT)
    s = _score(sim, result)
    assert s["ground_truth"] == 12
    assert result.count == 12 and s["precision"] == 1.0 and s["recall"] == 1.0
    assert s["tree_accuracy"] == 1.0 and result.per_tree == {"0": 12}
    assert s["position_error_m_median"] < 0.02


def test_canopy_count_cli_with_and_without_the_fruit_table(small_flight, tmp_path, capsys):
    sim = small_flight
    flight_dir = save_flight_dir(tmp_path / "flight", sim.flight, truth=(sim.table, sim.frame_truth))
    out = tmp_path / "count"
    assert main(["count", str(flight_dir), "--out", str(out), "--fruit-radius-m", "0.04"]) == 0
    got = json.loads((out / "count.json").read_text())
    assert got["count"] == 12 and got["per_tree"] == {"0": 12}
    sc = got["score"]  # the fair score: no true poses in this truth.json, so aligned is the world frame
    assert sc["must"] <= 12 <= sc["must"] + sc["either_way"] and sc["fruit_on_trees"] == 12
    assert sc["trees"] == 1 and sc["trees_in_band"] == 1 and sc["per_tree"][0]["fruit_on_tree"] == 12
    for frame in ("world", "aligned"):
        assert sc[frame]["precision"] == 1.0 and sc[frame]["recall"] == 1.0
    assert sc["aligned"]["trajectory_pairs"] == 0 and not sc["errors"]["missed"] and not sc["errors"]["extra"]
    assert "ground_truth" not in got and "error_pct" not in got  # one scorer
    line = capsys.readouterr().out
    assert f"must {sc['must']}, either way {sc['either_way']}: 12 is in the band" in line
    assert "aligned precision 1.000, recall 1.000" in line
    model = pycolmap.Reconstruction(str(out / "model"))  # a COLMAP model folder the GUI can open
    assert model.num_points3D() == got["landmarks"] and model.num_reg_images() > 50
    assert (out / "landmarks.ply").read_bytes().startswith(b"ply")
    assert (out / "top_view.png").read_bytes()[:4] == b"\x89PNG"
    assert len((out / "fruit.csv").read_text().splitlines()) == 13

    # a real flight has no fruit table: remove it and count again
    (flight_dir / "truth.json").unlink()
    out2 = tmp_path / "count2"
    assert main(["count", str(flight_dir), "--out", str(out2)]) == 0
    got2 = json.loads((out2 / "count.json").read_text())
    assert got2["count"] == 12 and "score" not in got2


def test_canopy_count_bad_input(tmp_path, capsys):
    assert main(["count", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "flight.json").write_text('{"schema": "canopy.flight/1", "frames": []}')
    assert main(["count", str(tmp_path / "f"), "--out", str(tmp_path / "o")]) == 2
    assert "missing 'cameras'" in capsys.readouterr().err
    # a truth recorded before the renderer kept visible shares cannot be scored fairly: refused first
    (tmp_path / "f" / "flight.json").write_text('{"schema": "canopy.flight/1", "cameras": [], "frames": []}')
    frame = {"stamp_ns": 5, "camera": "left", "fruit_ids": [1], "boxes_xyxy": [[0, 0, 4, 4]]}
    old = {"fruit": [{"id": 1, "center_m": [0, 0, 1], "radius_m": 0.04, "tree": 0}], "frames": [frame]}
    (tmp_path / "old.json").write_text(json.dumps(old))
    argv = ["count", str(tmp_path / "f"), "--out", str(tmp_path / "o"), "--truth", str(tmp_path / "old.json")]
    assert main(argv) == 2
    assert "--truth" in (err := capsys.readouterr().err) and "visible shares" in err
    assert main([*argv[:-1], str(tmp_path / "none.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main([*argv, "--depth-of-view", "0"]) == 2
    assert "--depth-of-view" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


class _Sink(Actor):
    inp = Input(FruitCount)

    def __init__(self, name):
        super().__init__(name)
        self.got = []

    async def on_inp(self, msg):
        self.got.append(msg)


def test_reconstruction_actor_counts_the_flight_from_its_log(small_flight, tmp_path):
    """The post-flight graph: the actor counts the closed MCAP log (in a child process) and sends the
    final count with the log's and count.json's paths; its outputs go beside the log."""
    fl = small_flight.flight
    cam = fl.cameras["left"]
    blank = np.zeros((cam.intrinsics.height, cam.intrinsics.width, 3), np.uint8)
    log = tmp_path / "flight.mcap"
    writer = McapLogWriter(log)
    for f, o in zip(fl.frames, fl.odometry):
        writer.write("/odometry", o, f.stamp_ns)
        writer.write(
            "/rgb", RgbFrame(f.stamp_ns, f.camera, blank, cam.intrinsics, cam.body_from_camera), f.stamp_ns
        )
        writer.write("/detections", fl.detections[(f.camera, f.stamp_ns)], f.stamp_ns)
    writer.close()
    g = Graph("post")
    recon = g.add(ReconstructionActor("recon", log, fl.trees, CountConfig(fruit_colour=False)))
    sink = g.add(_Sink("sink"))
    g.connect("recon.count", "sink.inp", Policy.BLOCK)
    asyncio.run(g.run(SimClock(), duration_s=30.0))
    assert recon.done and not recon.error
    assert len(sink.got) == 1
    c = sink.got[0]
    assert c.final and c.count == 12 and c.per_tree == {"0": 12}
    assert c.log == str(log) and c.count_json == str(tmp_path / "flight.count" / "count.json")
    assert json.loads((tmp_path / "flight.count" / "count.json").read_text())["count"] == 12


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_row_of_five_trees(seed):
    """(b), scored fairly: the count within [must, must + either way] in total and on every tree,
    precision and recall 0.95 (seeds 0-2 read 1.0 and 1.0), the tree right for >= 90% of matched
    fruit. Fruit seen in a few frames at a narrow angle are placed too loosely to count."""
    sim = row_of_five_flight(seed, 256, 192, STEP_M)
    result = count_flight(sim.flight, ORANGE_COUNT)
    trees = [t.tree_id for t in sim.flight.trees]
    depth = DEFAULT_DEPTH_OF_VIEW_M  # the rig's cameras'
    s = score_flight(result.fruit_xyz, result.fruit_tree, sim.frame_truth, sim.table, depth, tree_ids=trees)
    w = s["world"]
    print(f"seed {seed}: {band_line(s)}; world precision {w['precision']:.3f}, recall {w['recall']:.3f}")
    assert s["in_band"] and s["trees_in_band"] == s["trees"] == 5
    assert w["precision"] >= 0.95 and w["recall"] >= 0.95
    assert s["errors"]["wrong_tree"] <= 0.1 * (w["matched_must"] + w["matched_either_way"])


def test_canopy_count_checks_out_and_truth_before_counting(small_flight, tmp_path, capsys):
    flight_dir = save_flight_dir(tmp_path / "flight", small_flight.flight)
    busy = tmp_path / "a_file"
    busy.write_text("x")
    assert main(["count", str(flight_dir), "--out", str(busy)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "Traceback" not in err
    out = tmp_path / "count"
    for text in ("{not json", '{"fruit": [{"id": 1}], "frames": []}', '["a list"]'):
        (tmp_path / "truth.json").write_text(text)
        argv = ["count", str(flight_dir), "--out", str(out), "--truth", str(tmp_path / "truth.json")]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "--truth" in err and "Traceback" not in err, err
        assert not (out / "colmap").exists()  # refused before the count ran
