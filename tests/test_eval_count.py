"""`canopy eval count`: orchard, heights study, flight, count and fair score in one command, and --recount
of the kept log; bad options exit 2 before any work."""

from __future__ import annotations

import json

import pytest

from canopy.cli import main

TINY = ["--seed", "0", "--rows", "2", "--trees-per-row", "1", "--estimator", "truth", "--detector", "ideal"]
KEYS = {
    "count", "must", "either_way", "fruit_on_trees", "world", "aligned", "trees", "trees_in_band", "errors",
    "per_tree",
}  # fmt: skip


def test_bad_options_exit_2_before_any_work(tmp_path, capsys):
    out = tmp_path / "eval"
    for argv, named in (
        (["--rows", "1"], "--rows"),
        (["--trees-per-row", "0"], "--trees-per-row"),
        (["--species", "pear"], "--species"),
        (["--model", str(tmp_path / "none.onnx")], "--model"),
        (["--recount"], "--recount"),
    ):
        assert main(["eval", "count", "--out", str(out), *argv]) == 2, argv
        assert named in capsys.readouterr().err, argv
    assert main(["eval", "count", "--out", str(out), "--estimator", "gps"]) == 2  # argparse's own check
    assert "--estimator" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_eval_count_on_a_tiny_orchard_and_its_recount(tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval", "count", "--out", str(out), *TINY]) == 0
    ev = json.loads((out / "eval.json").read_text())
    assert set(ev) >= KEYS
    for frame in ("world", "aligned"):
        assert set(ev[frame]) == {"precision", "recall"}
    assert {"missed_must", "unmatched_estimates", "wrong_tree"} <= set(ev["errors"])
    for p in ev["per_tree"]:
        assert set(p) == {"tree", "count", "must", "either_way", "fruit_on_tree"}
    # independent of the scorer: the fruit table in truth.json and the count in count.json
    truth = json.loads((out / "truth.json").read_text())
    assert ev["fruit_on_trees"] == sum(1 for f in truth["fruit"] if f["tree"] >= 0) > 0
    counted = json.loads((out / "count" / "count.json").read_text())
    assert ev["count"] == counted["count"]
    for p in ev["per_tree"]:
        assert p["count"] == counted["per_tree"].get(str(p["tree"]), 0), p
    assert ev["trees"] == len(ev["per_tree"]) == 2 and 0 < ev["must"] <= ev["fruit_on_trees"]
    # true poses and the renderer's boxes: the count lies in its band
    assert ev["must"] <= ev["count"] <= ev["must"] + ev["either_way"], ev
    assert ev["flight"]["collided"] is False and ev["flight"]["mission_complete"] is True
    assert "in the band" in capsys.readouterr().out

    # the kept log counted again, without flying: the same figures
    (out / "eval.json").unlink()
    assert main(["eval", "count", "--out", str(out), "--recount", "--detector", "ideal"]) == 0
    again = json.loads((out / "eval.json").read_text())
    assert {k: again[k] for k in KEYS} == {k: ev[k] for k in KEYS}
