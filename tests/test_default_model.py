"""The shipped default model (models/fruit.*): YOLOv8 layout, honest metadata, and it finds real apples.

Recall is checked with a brute-force greedy matching at IoU 0.5 written here, independent of the
pycocotools path the eval command uses, on the crops of test photos shipped in tests/data (photos the
model's metadata says it never saw).
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
from apple_subset import SUBSET, crops

from actors.detector.yolo import DetectorConfig, YoloDetector
from canopy.train.split import draw_test_photos

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "fruit.onnx"
RENDERED_RECALL, RENDERED_PRECISION = 0.7, 0.7  # floors on held-out rendered frames (any retrained model too)


def _meta() -> dict:
    return (
        ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])
        .get_modelmeta()
        .custom_metadata_map
    )


def _info() -> dict:
    return json.loads((REPO / "models" / "fruit.json").read_text())


def _held_out() -> list[str]:
    return [p.split("/")[-1] for p in _info()["split"]["val_photos"]]


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


def test_layout_and_metadata():
    sess = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])
    (inp,), (out,) = sess.get_inputs(), sess.get_outputs()
    meta = _meta()
    s = ast.literal_eval(meta["imgsz"])[0]
    # height and width are free (flight frames run upsampled); the trained size is the default
    assert inp.name == "images" and inp.shape[:2] == [1, 3] and inp.type == "tensor(float)"
    assert all(isinstance(d, str) for d in inp.shape[2:]) and s % 32 == 0
    assert out.name == "output0" and out.shape[:2] == [1, 5]
    y = sess.run(None, {"images": np.zeros((1, 3, s, s + 64), np.float32)})[0]
    assert y.shape == (1, 5, sum((s // st) * ((s + 64) // st) for st in (8, 16, 32)))
    assert ast.literal_eval(meta["names"]) == {0: "fruit"}
    assert meta["stride"] == "32" and meta["task"] == "detect"
    assert MODEL.stat().st_size + (REPO / "models" / "fruit.pt").stat().st_size < 12e6


def test_held_out_photos_are_not_in_training():
    trained_on = ast.literal_eval(_meta()["trained_on"])
    info = json.loads((REPO / "models" / "fruit.json").read_text())
    held = _held_out()
    apple_ids = {t.split("/")[-1] for t in trained_on if t.startswith("applebbch81/")}
    assert len(held) >= 5 and len(apple_ids) >= 20
    # a model fine-tuned from another has seen that one's training photos too: the validation photos it
    # saw are named as such, and no others
    seen_before = {
        p.split("/")[-1] for p in info["split"].get("val_photos_trained_on_by_the_parent_model", [])
    }
    assert set(held) & apple_ids == seen_before and len(seen_before) < len(held) / 2
    assert sorted(trained_on) == sorted(info["trained_on"])
    assert "CC BY 4.0" in info["attribution"] and "AppleBBCH81" in info["attribution"]


def test_the_test_split_is_drawn_as_recorded_and_never_seen():
    """20 prefixes drawn with seed 0 from the recorded pool; none trained on or used for validation,
    and every crop shipped for tests comes from one of them."""
    ts = _info()["test_split"]
    assert len(ts["drawn_from"]) == 70 and ts["seed"] == 0 and ts["n_photos"] == 20
    assert draw_test_photos(ts["drawn_from"], ts["n_photos"], ts["seed"]) == ts["test_photos"]
    test = set(ts["test_photos"])
    assert len(test) == 20 and test <= set(ts["drawn_from"])
    seen = {t.split("/")[-1] for t in ast.literal_eval(_meta()["trained_on"])} | set(_held_out())
    assert not test & seen and ts["in_this_model_training_or_validation"] == []
    assert {p.name[:8] for p in crops()} == test
    assert (SUBSET / "LICENSE").is_file() and "CC BY 4.0" in (SUBSET / "README.md").read_text()


def test_fruit_json_holds_no_absolute_path():
    """It records commands and paths relative to the repository, not the training machine's."""

    def strings(v):
        if isinstance(v, str):
            yield v
        elif isinstance(v, dict):
            for k, x in v.items():
                yield k
                yield from strings(x)
        elif isinstance(v, list):
            for x in v:
                yield from strings(x)

    text = list(strings(_info()))
    absolute = [s for s in text for w in s.split() if w.startswith(("/", "~")) or w[1:3] == ":\\"]
    assert not absolute, absolute
    val, test = _info()["metrics"]["real_val"], _info()["metrics"]["real_test"]
    assert val["data"] != test["data"] and "recall_at_0.3" in test and "by_size" in test


def test_release_records_paths_relative_to_the_repository(monkeypatch):
    from canopy.train.release import portable

    assert portable(REPO / "models" / "fruit.pt") == "models/fruit.pt"
    assert portable(REPO.parent / "shared" / "data") == "../shared/data"
    monkeypatch.chdir(REPO / "models")  # a relative path is taken from where the command ran
    assert portable("fruit.pt") == "models/fruit.pt"


def _greedy_matches(boxes: np.ndarray, scores: np.ndarray, gt: np.ndarray) -> int:
    """Ground-truth boxes found at IoU >= 0.5, best score first, each matched once."""
    if not len(boxes) or not len(gt):
        return 0
    iou = _iou(boxes.astype(np.float64), gt)
    used: set[int] = set()
    for i in np.argsort(-scores):
        j = next((j for j in np.argsort(-iou[i]) if iou[i, j] >= 0.5 and j not in used), None)
        if j is not None:
            used.add(j)
    return len(used)


def _xyxy(rows: np.ndarray, w: int, h: int) -> np.ndarray:
    cx, cy, bw, bh = rows[:, 1] * w, rows[:, 2] * h, rows[:, 3] * w, rows[:, 4] * h
    return np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)


def test_finds_real_apples_on_held_out_photos():
    """One crop of each test photo (tests/data/applebbch81)."""
    det = YoloDetector(DetectorConfig(MODEL, conf_threshold=0.25))
    found = total = n_pred = 0
    for img_path in crops():
        label = SUBSET / "labels" / f"{img_path.stem}.txt"
        rows = np.loadtxt(label, ndmin=2) if label.is_file() else np.zeros((0, 5))
        rgb = cv2.cvtColor(cv2.imread(str(img_path)), cv2.COLOR_BGR2RGB)
        gt = _xyxy(rows, rgb.shape[1], rgb.shape[0])
        boxes, scores, _ = det.detect(rgb)
        n_pred += len(boxes)
        total += len(gt)
        found += _greedy_matches(boxes, scores, gt)
    print(f"real test crops: recall {found / total:.3f} precision {found / max(n_pred, 1):.3f} on {total}")
    assert total > 100
    recall = found / total
    precision = found / max(n_pred, 1)
    assert recall >= 0.7, f"recall {recall:.3f} on {total} held-out apples"
    assert precision >= 0.6, f"precision {precision:.3f}"


def test_finds_rendered_fruit_in_an_orchard_it_never_saw(tmp_path):
    """Flight-sized frames (640 x 480) of a new orchard (dataset seed 5; training used seeds 0, 1 and 2),
    seen at 2x as `canopy count` runs them."""
    from actors.detector.factory import flight_detector
    from sim.dataset import DatasetConfig, build_dataset

    cfg = DatasetConfig(images=8, seed=5, images_per_orchard=8, species=("apple",))
    build_dataset(tmp_path, cfg)
    det = flight_detector(MODEL, 0.25, 640, 2.0)
    found = total = n_pred = 0
    for img_path in sorted((tmp_path / "images" / "train").glob("*.jpg")):
        rows = np.loadtxt(tmp_path / "labels" / "train" / f"{img_path.stem}.txt", ndmin=2)
        rgb = cv2.cvtColor(cv2.imread(str(img_path)), cv2.COLOR_BGR2RGB)
        gt = _xyxy(rows, rgb.shape[1], rgb.shape[0]) if rows.size else np.zeros((0, 4))
        boxes, scores, _ = det.detect(rgb)
        n_pred += len(boxes)
        total += len(gt)
        found += _greedy_matches(boxes, scores, gt)
    assert total > 50
    recall, precision = found / total, found / max(n_pred, 1)
    print(f"rendered: recall {recall:.3f} precision {precision:.3f} on {total} boxes")
    assert recall >= RENDERED_RECALL, f"recall {recall:.3f} on {total} rendered fruit"
    assert precision >= RENDERED_PRECISION, f"precision {precision:.3f}"


def test_checkpoint_matches_the_onnx_export():
    """models/fruit.pt (for --init) holds the same weights as models/fruit.onnx."""
    import torch

    from canopy.train.export import load_checkpoint, model_from_checkpoint

    ckpt = load_checkpoint(REPO / "models" / "fruit.pt")
    model = model_from_checkpoint(ckpt)
    model.export_mode = True
    s = ckpt["imgsz"]
    x = torch.rand(1, 3, s, s, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = model(x).numpy()
    got = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"]).run(
        None, {"images": x.numpy()}
    )[0]
    assert np.abs(got - ref).max() < 1e-2
