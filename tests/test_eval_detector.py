"""Detector metrics against known answers, and `canopy eval-detector` end to end on real apples."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from apple_subset import copy_crops, crops

from canopy.cli import main as cli
from canopy.train.metrics import ImageResult, evaluate

REPO = Path(__file__).resolve().parents[1]
NAMES = {0: "fruit"}


def _gt(rng, n=6):
    xy = rng.uniform(0, 500, (n, 2))
    wh = rng.uniform(30, 80, (n, 2))
    return np.concatenate([xy, xy + wh], 1)


def test_perfect_predictions_score_one():
    rng = np.random.default_rng(0)
    res = []
    for _ in range(5):
        g = _gt(rng)
        res.append(
            ImageResult(
                640,
                640,
                g,
                np.zeros(len(g), int),
                g.copy(),
                rng.uniform(0.5, 1, len(g)),
                np.zeros(len(g), int),
            )
        )
    m = evaluate(res, NAMES)
    assert m["map50"] == pytest.approx(1.0) and m["map50_95"] == pytest.approx(1.0)
    assert m["precision"] == 1.0 and m["recall"] == 1.0


def test_boxes_at_iou_0_6_count_only_up_to_that_threshold():
    # a box of width w shifted by d along x has IoU (w - d) / (w + d): d = w / 8 gives 7/9 = 0.78
    g = np.array([[100.0, 100.0, 180.0, 180.0]])
    p = g + np.array([10.0, 0, 10.0, 0])  # IoU 70 / 90 = 0.778: counted at 0.5..0.75, missed at 0.8..0.95
    m = evaluate([ImageResult(640, 640, g, np.zeros(1, int), p, np.array([0.9]), np.zeros(1, int))], NAMES)
    assert m["map50"] == pytest.approx(1.0)
    assert m["map50_95"] == pytest.approx(6 / 10)  # thresholds 0.50, 0.55, ..., 0.75 of ten


def test_misses_and_false_positives():
    rng = np.random.default_rng(1)
    g = _gt(rng, 8)
    far = g + 1000.0  # no overlap with anything
    # the 4 first fruit found with high scores, 4 false positives with lower scores, 4 fruit missed
    boxes = np.concatenate([g[:4], far[:4]])
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2])
    r = ImageResult(2000, 2000, g, np.zeros(8, int), boxes, scores, np.zeros(8, int))
    m = evaluate([r], NAMES, conf_threshold=0.0)
    assert m["recall"] == pytest.approx(0.5) and m["precision"] == pytest.approx(0.5)
    # all true positives rank first: precision 1 up to recall 0.5, nothing beyond -> 101-point AP = 51/101
    assert m["map50"] == pytest.approx(51 / 101, abs=1e-6)
    m25 = evaluate([r], NAMES, conf_threshold=0.55)
    assert m25["precision"] == 1.0 and m25["recall"] == pytest.approx(0.5)


def test_eval_detector_cli_on_real_apples(tmp_path):
    """The shipped model on a few test-photo crops (shipped in tests/data) through the CLI; JSON and PR
    plot written, with recall at 0.3 and the size bands."""
    root = copy_crops(tmp_path / "apples", crops()[:4])
    (root / "data.yaml").write_text("path: .\ntest: images\nnames: {0: fruit}\n")
    out = tmp_path / "eval.json"
    data = str(root / "data.yaml")
    assert cli(["eval-detector", "--data", data, "--split", "test", "--json", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["n_images"] == 4 and m["n_gt"] > 0
    assert 0.5 < m["map50"] <= 1.0 and m["map50_95"] < m["map50"]
    assert 0 < m["recall_at_0.3"] <= m["recall"] + 1e-9  # 0.3 is above the default --conf 0.25
    assert sum(m["by_size"][b]["n_gt"] for b in ("<16", "16-32", ">32")) == m["n_gt"]
    assert Path(m["pr_plot"]).is_file() and Path(m["pr_plot"]).stat().st_size > 10_000


def test_eval_detector_bad_input_names_the_file(tmp_path, capsys):
    bad = tmp_path / "data.yaml"
    bad.write_text("train: nowhere\nnames: [fruit]\n")
    assert cli(["eval-detector", "--data", str(bad)]) == 2
    assert "nowhere" in capsys.readouterr().err


def _sq(x: float, y: float, side: float) -> list[float]:
    return [x, y, x + side, y + side]


def test_recall_at_the_track_threshold_and_by_size_against_hand_counts():
    """A hand-built image: 2 small, 2 medium and 4 large apples; figures worked out on paper.

    small (10 px): one found (0.9), one missed, a 12 px false box (0.35)
    medium (24 px): one found (0.8), one found weakly (0.28), a 20 px false box (0.6)
    large: 48 px found (0.95) and (0.5), a 34 px one found by a 30 px box (0.7: IoU 0.78; the box is
    medium-sized but counts with its apple), one missed, a 50 px false box (0.4)
    """
    gt = np.array(
        [
            _sq(10, 10, 10), _sq(60, 10, 10),  # small
            _sq(10, 100, 24), _sq(60, 100, 24),  # medium
            _sq(10, 200, 48), _sq(100, 200, 48), _sq(200, 200, 34), _sq(300, 200, 48),  # large
        ]
    )  # fmt: skip
    det = np.array(
        [
            _sq(10, 10, 10), _sq(500, 10, 12),
            _sq(10, 100, 24), _sq(60, 100, 24), _sq(500, 100, 20),
            _sq(10, 200, 48), _sq(100, 200, 48), _sq(202, 202, 30), _sq(500, 300, 50),
        ]
    )  # fmt: skip
    scores = np.array([0.9, 0.35, 0.8, 0.28, 0.6, 0.95, 0.5, 0.7, 0.4])
    r = ImageResult(640, 640, gt, np.zeros(len(gt), int), det, scores, np.zeros(len(det), int))
    m = evaluate([r], NAMES, conf_threshold=0.25)
    # all sizes: 6 of 8 found above 0.25 among 9 boxes; above 0.3 the weak medium one drops out
    assert m["precision"] == pytest.approx(6 / 9) and m["recall"] == pytest.approx(6 / 8)
    assert m["recall_at_0.3"] == pytest.approx(5 / 8)
    s, md, lg = (m["by_size"][b] for b in ("<16", "16-32", ">32"))
    assert (s["n_gt"], s["n_det"], md["n_gt"], md["n_det"], lg["n_gt"], lg["n_det"]) == (2, 2, 2, 3, 4, 4)
    assert s["precision"] == pytest.approx(1 / 2) and s["recall"] == pytest.approx(1 / 2)
    assert md["precision"] == pytest.approx(2 / 3) and md["recall"] == pytest.approx(1.0)
    assert lg["precision"] == pytest.approx(3 / 4) and lg["recall"] == pytest.approx(3 / 4)
    assert (s["recall_at_0.3"], md["recall_at_0.3"], lg["recall_at_0.3"]) == pytest.approx((0.5, 0.5, 0.75))
    # 101-point AP: the precision envelope at recall 0, 0.01, ..., 1
    assert s["ap50"] == pytest.approx(51 / 101)  # 1 up to recall 0.5, then nothing
    assert md["ap50"] == pytest.approx((51 + 50 * 2 / 3) / 101)  # 1 up to 0.5, 2/3 up to 1
    assert lg["ap50"] == pytest.approx(76 / 101)  # 1 up to 0.75
    assert "sqrt(width * height)" in m["by_size"]["rule"]


def test_size_bands_are_half_open():
    """A 16 px box is medium and a 32 px one large, not both; an empty band reports None, not 0."""
    gt = np.array([_sq(10, 10, 16), _sq(100, 10, 32)])
    r = ImageResult(640, 640, gt, np.zeros(2, int), gt.copy(), np.array([0.9, 0.8]), np.zeros(2, int))
    b = evaluate([r], NAMES)["by_size"]
    assert (b["<16"]["n_gt"], b["16-32"]["n_gt"], b[">32"]["n_gt"]) == (0, 1, 1)
    assert b["<16"]["recall"] is None and b["<16"]["ap50"] is None
    assert b["16-32"]["ap50"] == pytest.approx(1.0) and b[">32"]["recall"] == 1.0
