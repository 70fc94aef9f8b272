"""`canopy detect` end to end: image files in, JSON boxes out, with a real ONNX model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_detector_yolo import anchor_block, make_yolo_onnx

import actors.detector.factory as detector_factory
from canopy.cli import main


def test_detect_writes_boxes_json(tmp_path):
    model = make_yolo_onnx(tmp_path / "m.onnx", imgsz=96, anchors=anchor_block([(0, 0, 10, 10, 1, 0.1)]))
    paths = []
    for k, rect in enumerate([(30, 40, 90, 100), (200, 10, 260, 50)]):
        rgb = np.zeros((240, 320, 3), np.uint8)
        x1, y1, x2, y2 = rect
        rgb[y1:y2, x1:x2] = (255, 0, 0)
        path = tmp_path / f"img{k}.png"
        cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        paths.append((path, rect))
    out = tmp_path / "out" / "boxes.json"
    assert main(["detect", *[str(p) for p, _ in paths], "--model", str(model), "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert [g["image"] for g in got] == [str(p) for p, _ in paths]
    for g, (_, rect) in zip(got, paths):
        assert len(g["boxes"]) == 1  # the constant anchor scores 0.1 < 0.25
        x1, y1, x2, y2, score, cls = g["boxes"][0]
        np.testing.assert_allclose([x1, y1, x2, y2], rect, atol=4)
        assert score == pytest.approx(0.9) and cls == 0
    # a lower threshold lets the constant anchor (class 1, top-left corner) through
    assert (
        main(["detect", str(paths[0][0]), "--model", str(model), "--json", str(out), "--conf", "0.05"]) == 0
    )
    assert sorted(b[5] for b in json.loads(out.read_text())[0]["boxes"]) == [0, 1]


def test_detect_errors_name_what_is_wrong(tmp_path, capsys, monkeypatch):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    assert main(["detect", str(img), "--model", str(tmp_path / "none.onnx")]) == 2
    assert "none.onnx does not exist" in capsys.readouterr().err
    model = make_yolo_onnx(tmp_path / "m.onnx")
    assert main(["detect", str(tmp_path / "missing.png"), "--model", str(model)]) == 2
    assert "missing.png does not exist" in capsys.readouterr().err
    monkeypatch.setattr(detector_factory, "DEFAULT_MODEL", tmp_path / "models" / "fruit.onnx")
    assert main(["detect", str(img)]) == 2
    err = capsys.readouterr().err
    assert "default model" in err and "fruit.onnx is missing" in err
