"""Training path of the fruit detector: model layout, assignment and losses, augmentation, resume, export."""

from __future__ import annotations

import ast
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import torch
from apple_subset import copy_crops, crops

from canopy.cli import main as cli
from canopy.train.data import Augment, DataError, YoloDataset, load_spec, photo_id
from canopy.train.loss import LossWeights, assign, box_iou_pairwise, ciou
from canopy.train.model import Detector, ModelConfig, anchor_points, build

REPO = Path(__file__).resolve().parents[1]
TINY = ModelConfig(width=0.125, depth=0.34, max_channels=256)


def test_export_layout_matches_yolov8():
    torch.manual_seed(0)
    m = Detector(TINY).eval()
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        dist, logit, sizes = m(x)
        m.export_mode = True
        out = m(x)
    n = (96 // 8) * (128 // 8) + (96 // 16) * (128 // 16) + (96 // 32) * (128 // 32)
    assert out.shape == (1, 5, n)
    xyxy = Detector.boxes_xyxy(dist, [tuple(s) for s in sizes])[0]
    # rows: cx, cy, w, h in input pixels, then the sigmoided class score
    assert torch.allclose(out[0, 0], (xyxy[:, 0] + xyxy[:, 2]) / 2, atol=1e-4)
    assert torch.allclose(out[0, 3], xyxy[:, 3] - xyxy[:, 1], atol=1e-4)
    assert torch.allclose(out[0, 4], torch.sigmoid(logit[0, :, 0]))
    pts, strides = anchor_points([tuple(s) for s in sizes])
    # the first anchor is the top-left cell of stride 8, the last the bottom-right cell of stride 32
    assert pts[0].tolist() == [4.0, 4.0] and strides[0].item() == 8
    assert pts[-1].tolist() == [128 - 16.0, 96 - 16.0] and strides[-1].item() == 32


def test_nano_size():
    assert 1.0e6 < sum(p.numel() for p in build("nano").parameters()) < 3.0e6


def test_iou_and_ciou_against_hand_values():
    a = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    b = torch.tensor([[5.0, 0.0, 15.0, 10.0]])
    assert box_iou_pairwise(a, b).item() == pytest.approx(50 / 150)
    assert ciou(a, a).item() == pytest.approx(1.0, abs=1e-6)
    # same shape, centres 5 px apart, enclosing box 15 x 10: CIoU = IoU - 25 / (225 + 100)
    assert ciou(a, b).item() == pytest.approx(50 / 150 - 25 / 325, abs=1e-5)


def test_assignment_picks_anchors_inside_each_box():
    sizes = [(8, 8), (4, 4), (2, 2)]  # a 64 x 64 input
    anchors, _ = anchor_points(sizes)
    n = len(anchors)
    gt = torch.tensor([[[8.0, 8.0, 30.0, 30.0], [40.0, 36.0, 60.0, 60.0], [0, 0, 0, 0]]])
    gcls = torch.zeros(1, 3, dtype=torch.long)
    mask = torch.tensor([[True, True, False]])
    pred = gt[0, :1].expand(n, 4).unsqueeze(0).clone()  # every prediction equals box 0
    scores = torch.full((1, n, 1), 0.5)
    t_box, t_score, pos = assign(scores, pred, anchors, gcls, gt, mask, LossWeights())
    assert pos.any()
    for j in torch.nonzero(pos[0]).flatten().tolist():
        x, y = anchors[j].tolist()
        box = t_box[0, j].tolist()
        assert box in (gt[0, 0].tolist(), gt[0, 1].tolist())
        assert box[0] < x < box[2] and box[1] < y < box[3]
    # both real boxes get positives; the padded one none; box 0 (IoU 1 with the predictions) gets target 1
    assigned = {tuple(t_box[0, j].tolist()) for j in torch.nonzero(pos[0]).flatten().tolist()}
    assert assigned == {tuple(gt[0, 0].tolist()), tuple(gt[0, 1].tolist())}
    assert t_score.max().item() == pytest.approx(1.0, abs=1e-5)


def _square_dataset(root: Path, n: int = 4) -> Path:
    """Grey images with red squares exactly where the labels say."""
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    rng = np.random.default_rng(1)
    for i in range(n):
        img = np.full((200, 300, 3), 90, np.uint8)
        rows = []
        for _ in range(3):
            w, h = rng.integers(20, 50, 2)
            x0, y0 = rng.integers(0, 300 - w), rng.integers(0, 200 - h)
            img[y0 : y0 + h, x0 : x0 + w] = (0, 0, 255)
            rows.append(f"0 {(x0 + w / 2) / 300} {(y0 + h / 2) / 200} {w / 300} {h / 200}")
        cv2.imwrite(str(root / "images" / f"img_{i}.png"), img)
        (root / "labels" / f"img_{i}.txt").write_text("\n".join(rows))
    (root / "data.yaml").write_text("path: .\ntrain: images\nval: images\nnames: [fruit]\n")
    return root / "data.yaml"


def test_augmented_boxes_follow_the_pixels(tmp_path):
    spec = load_spec(_square_dataset(tmp_path))
    aug = Augment(hue=0.0, sat=0.0, val=0.0, contrast=0.0, blur=0.0, mosaic=0.5, flipud=0.5)
    ds = YoloDataset(spec.images("train"), 1, 160, aug, seed=3, crop=128)
    n_boxes = 0
    for k in range(24):
        img, _, boxes = ds.sample(k % len(ds), epoch=k)
        assert img.shape == (128, 128, 3)
        red = (img[..., 2] > 200) & (img[..., 1] < 60)
        for x1, y1, x2, y2 in boxes:
            inner = red[int(np.ceil(y1)) + 1 : int(y2) - 1, int(np.ceil(x1)) + 1 : int(x2) - 1]
            assert inner.size and inner.mean() > 0.95
            n_boxes += 1
    assert n_boxes > 20
    # same seed, same sample; another seed, another sample
    a = ds.sample(1, epoch=5)[0]
    assert np.array_equal(
        a, YoloDataset(spec.images("train"), 1, 160, aug, seed=3, crop=128).sample(1, epoch=5)[0]
    )
    assert not np.array_equal(
        a, YoloDataset(spec.images("train"), 1, 160, aug, seed=4, crop=128).sample(1, epoch=5)[0]
    )


def test_a_scaled_entry_is_seen_at_its_scale(tmp_path):
    data = _square_dataset(tmp_path / "d")
    data.write_text("path: .\ntrain: [images, {path: images, scale: 2}]\nnames: [fruit]\n")
    spec = load_spec(data)
    n = len(spec.images("train")) // 2
    assert spec.image_scales("train") == [1.0] * n + [2.0] * n
    ds = YoloDataset(spec.images("train"), 1, 160, seed=0, scales=spec.image_scales("train"))
    img1, _, b1 = ds.sample(0)
    img2, _, b2 = ds.sample(n)  # the same image at twice the size: every box twice as large
    assert img1.shape == (160, 160, 3) and img2.shape == (320, 320, 3)
    np.testing.assert_allclose(b2[:, 2:] - b2[:, :2], 2 * (b1[:, 2:] - b1[:, :2]), atol=1.0)
    for bad in ("{path: images, scale: zero}", "{path: images, scale: 20}", "{scale: 2}"):
        data.write_text(f"path: .\ntrain: [{bad}]\nnames: [fruit]\n")
        with pytest.raises(DataError, match="train"):
            load_spec(data)


def test_photo_id_groups_crops_of_one_photo():
    assert photo_id(Path("/d/applebbch81/images/DSC_1048_17kv1r22k_10.jpg")) == "applebbch81/DSC_1048"
    assert photo_id(Path("/d/synth/images/train/row2_s1_000003.png")) == "synth/row2_s1"


def _apple_subset(root: Path, n: int) -> Path:
    """n of the real crops shipped for tests (tests/data/applebbch81)."""
    copy_crops(root, crops()[:n])
    (root / "data.yaml").write_text(f"path: {root}\ntrain: images\nval: images\nnames:\n  0: fruit\n")
    return root / "data.yaml"


def test_resume_continues_exactly(tmp_path):
    from canopy.train.train import TrainConfig, train

    data = _square_dataset(tmp_path / "sq")
    common = dict(
        data=str(data),
        imgsz=64,
        crop=64,
        batch=2,
        size="nano",
        max_iters_per_epoch=2,
        workers=0,
        export=False,
        cache=False,
        close_mosaic=0,
        warmup_epochs=0.5,
    )
    straight = train(TrainConfig(out=str(tmp_path / "a"), epochs=2, **common), log=lambda *_: None)
    train(
        TrainConfig(out=str(tmp_path / "b"), epochs=2, **common, max_epochs_this_run=1), log=lambda *_: None
    )
    resumed = train(
        TrainConfig(out=str(tmp_path / "b"), epochs=2, **common), resume=True, log=lambda *_: None
    )
    assert [r["epoch"] for r in resumed["history"]] == [1, 2]
    assert resumed["history"][-1]["loss"] == pytest.approx(straight["history"][-1]["loss"], rel=1e-5)
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["raw_model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["raw_model"]
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-6) for k in a)


def test_fine_tune_from_the_shipped_model_and_export(tmp_path):
    """The fine-tuning story end to end through the CLI: --init models/fruit.pt, train, export, load."""
    data = _apple_subset(tmp_path / "apples", 6)
    out = tmp_path / "run"
    rc = cli(
        [
            "train-detector",
            "--data",
            str(data),
            "--out",
            str(out),
            "--init",
            str(REPO / "models" / "fruit.pt"),
            "--epochs",
            "1",
            "--imgsz",
            "160",
            "--crop",
            "128",
            "--batch",
            "3",
            "--workers",
            "0",
        ]
    )
    assert rc == 0
    for name in ("best.pt", "last.pt", "curve.csv", "curve.png", "best.onnx"):
        assert (out / name).is_file(), name
    sess = ort.InferenceSession(str(out / "best.onnx"), providers=["CPUExecutionProvider"])
    (inp,), (outp,) = sess.get_inputs(), sess.get_outputs()
    assert (inp.name, inp.shape, outp.name) == ("images", [1, 3, 160, 160], "output0")
    y = sess.run(None, {"images": np.zeros((1, 3, 160, 160), np.float32)})[0]
    assert y.shape == (1, 5, 20 * 20 + 10 * 10 + 5 * 5)
    assert ((y[0, 4] >= 0) & (y[0, 4] <= 1)).all()
    meta = sess.get_modelmeta().custom_metadata_map
    assert ast.literal_eval(meta["names"]) == {0: "fruit"}
    assert (
        ast.literal_eval(meta["imgsz"]) == [160, 160] and meta["stride"] == "32" and meta["task"] == "detect"
    )
    trained_on = ast.literal_eval(meta["trained_on"])
    assert f"apples/{crops()[0].name[:8]}" in trained_on  # this run's photos, named by their folder
    shipped = ast.literal_eval(
        ort.InferenceSession(str(REPO / "models" / "fruit.onnx"))
        .get_modelmeta()
        .custom_metadata_map["trained_on"]
    )
    assert set(shipped) <= set(trained_on)  # fine-tuned weights carry what the initial ones saw
    # the exported file runs in the detector the vehicle uses
    from actors.detector.yolo import DetectorConfig, YoloDetector

    det = YoloDetector(DetectorConfig(out / "best.onnx"))
    assert det.input_hw == (160, 160) and det.names == {0: "fruit"}


def test_dynamic_export_runs_at_other_sizes_like_torch(tmp_path):
    """A dynamic export keeps its trained size as the default and runs upsampled frames as torch does."""
    from actors.detector.yolo import DetectorConfig, YoloDetector
    from canopy.train.export import export_onnx, load_checkpoint, model_from_checkpoint

    ckpt = load_checkpoint(REPO / "models" / "fruit.pt")
    path = export_onnx(ckpt, tmp_path / "dyn.onnx", imgsz=160, dynamic=True)
    assert YoloDetector(DetectorConfig(path)).input_hw == (160, 160)
    det = YoloDetector(DetectorConfig(path, imgsz=320))
    blob, lb = det.preprocess(np.zeros((120, 160, 3), np.uint8))
    assert blob.shape == (1, 3, 256, 320) and lb.scale_x == pytest.approx(
        2.0
    )  # stride-aligned, no square pad
    model = model_from_checkpoint(ckpt)
    model.export_mode = True
    x = torch.rand(1, 3, 256, 320, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = model(x).numpy()
    np.testing.assert_allclose(det.infer(x.numpy()), ref, atol=1e-2 * max(1.0, float(np.abs(ref).max())))
