"""The YOLOv8-ONNX detector against known answers, with real onnxruntime inference.

The models are built here with onnx.helper in the ultralytics layout: a block of constant anchors
(known boxes and scores, for decoding, thresholds, the class filter and NMS) and one anchor computed
from the image itself (the bounding box of bright red pixels), which checks letterbox and the way
back to original pixels end to end.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper

from actors.detector.actor import DetectorActor
from actors.detector.yolo import DetectorConfig, ModelError, YoloDetector, letterbox, letterbox_geometry, nms
from actors.messages import CameraIntrinsics, Detections, RgbFrame
from runtime import Actor, Graph, Input, Output, Policy, SimClock

NAMES = {0: "apple", 1: "orange"}


def make_yolo_onnx(
    path: Path,
    imgsz: int = 64,
    anchors: np.ndarray | None = None,
    names: dict[int, str] | None = None,
    blob_score: float = 0.9,
    meta: dict[str, str] | None = None,
) -> Path:
    """A YOLOv8-layout model: output [1, 4 + nc, 1 + M] = (red-blob anchor, constant anchors)."""
    names = NAMES if names is None else names
    nc = len(names)
    anchors = np.zeros((4 + nc, 0), np.float32) if anchors is None else np.asarray(anchors, np.float32)
    s = imgsz
    inits = [
        numpy_helper.from_array(np.arange(s, dtype=np.float32).reshape(1, 1, 1, s), "xs"),
        numpy_helper.from_array(np.arange(s, dtype=np.float32).reshape(1, 1, s, 1), "ys"),
        numpy_helper.from_array(np.array(1e9, np.float32), "big"),
        numpy_helper.from_array(np.array(-1e9, np.float32), "small"),
        numpy_helper.from_array(np.array(1.0, np.float32), "one"),
        numpy_helper.from_array(np.array(0.5, np.float32), "half"),
        numpy_helper.from_array(np.array(0.9, np.float32), "thr"),
        numpy_helper.from_array(
            np.array([blob_score] + [0.05] * (nc - 1), np.float32).reshape(1, nc, 1), "cls"
        ),
        numpy_helper.from_array(anchors[None], "const"),
        numpy_helper.from_array(np.array([0], np.int64), "c0"),
        numpy_helper.from_array(np.array([1], np.int64), "c1"),
        numpy_helper.from_array(np.array([1], np.int64), "ax1"),
        numpy_helper.from_array(np.array([1, 1, 1], np.int64), "shape111"),
    ]
    n = helper.make_node
    nodes = [
        n("Slice", ["images", "c0", "c1", "ax1"], ["red"]),
        n("Greater", ["red", "thr"], ["mask"]),
        n("Add", ["xs", "one"], ["xs1"]),
        n("Add", ["ys", "one"], ["ys1"]),
        n("Where", ["mask", "xs", "big"], ["wx1"]),
        n("Where", ["mask", "xs1", "small"], ["wx2"]),
        n("Where", ["mask", "ys", "big"], ["wy1"]),
        n("Where", ["mask", "ys1", "small"], ["wy2"]),
        n("ReduceMin", ["wx1"], ["x1"], keepdims=0),
        n("ReduceMax", ["wx2"], ["x2"], keepdims=0),
        n("ReduceMin", ["wy1"], ["y1"], keepdims=0),
        n("ReduceMax", ["wy2"], ["y2"], keepdims=0),
        n("Cast", ["mask"], ["maskf"], to=TensorProto.FLOAT),
        n("ReduceMax", ["maskf"], ["anyf"], keepdims=0),
        n("Add", ["x1", "x2"], ["sx"]),
        n("Mul", ["sx", "half"], ["cx"]),
        n("Add", ["y1", "y2"], ["sy"]),
        n("Mul", ["sy", "half"], ["cy"]),
        n("Sub", ["x2", "x1"], ["w"]),
        n("Sub", ["y2", "y1"], ["h"]),
        n("Mul", ["anyf", "w"], ["w0"]),
        n("Mul", ["anyf", "h"], ["h0"]),
        n("Mul", ["anyf", "cx"], ["cx0"]),
        n("Mul", ["anyf", "cy"], ["cy0"]),
        *[n("Reshape", [v, "shape111"], [v + "r"]) for v in ("cx0", "cy0", "w0", "h0")],
        n("Mul", ["cls", "anyf"], ["clsb"]),
        n("Concat", ["cx0r", "cy0r", "w0r", "h0r", "clsb"], ["blob"], axis=1),
        n("Concat", ["blob", "const"], ["output0"], axis=2),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, s, s])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 4 + nc, 1 + anchors.shape[1]])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    props = {"names": str(names), "imgsz": str([s, s]), "stride": "32", "task": "detect"}
    props.update(meta or {})
    helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def anchor_block(rows: list[tuple[float, float, float, float, int, float]], nc: int = 2) -> np.ndarray:
    """(x1, y1, x2, y2 in input pixels, class, score) -> [4 + nc, M] anchors (cx, cy, w, h, scores)."""
    a = np.zeros((4 + nc, len(rows)), np.float32)
    for j, (x1, y1, x2, y2, c, sc) in enumerate(rows):
        a[:4, j] = [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]
        a[4 + c, j] = sc
    return a


def iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def greedy_nms(boxes, scores, classes, thr):
    """Reference: visit boxes best first, keep one unless a kept box of its class overlaps it > thr."""
    kept = []
    for i in np.argsort(-scores, kind="stable"):
        if all(classes[k] != classes[i] or iou(boxes[k], boxes[i]) <= thr for k in kept):
            kept.append(i)
    return kept


# ------------------------------------------------------------------------------------------ decoding


def test_decode_known_anchors_threshold_nms_class_and_clip(tmp_path):
    rows = [
        (10, 10, 30, 30, 0, 0.95),  # A: kept
        (12, 12, 32, 32, 0, 0.80),  # B: IoU with A 0.68 > 0.45, same class -> suppressed
        (12, 12, 32, 32, 1, 0.70),  # C: same box as B but another class -> kept (class-aware NMS)
        (40, 20, 50, 30, 0, 0.20),  # D: below the confidence threshold
        (50, 40, 70, 52, 1, 0.60),  # E: runs past the image (the right edge, and below it) -> clipped
    ]
    model = make_yolo_onnx(tmp_path / "m.onnx", imgsz=64, anchors=anchor_block(rows))
    det = YoloDetector(DetectorConfig(model, conf_threshold=0.25, iou_threshold=0.45))
    assert det.names == NAMES and det.input_hw == (64, 64) and det.stride == 32
    image = np.zeros((64, 128, 3), np.uint8)  # W 128, H 64: scale 0.5, 16 px grey above and below
    boxes, scores, cls = det.detect(image)
    np.testing.assert_allclose(scores, [0.95, 0.70, 0.60], rtol=1e-6)
    np.testing.assert_array_equal(cls, [0, 1, 1])

    def orig(x1, y1, x2, y2):
        return [x1 / 0.5, (y1 - 16) / 0.5, x2 / 0.5, (y2 - 16) / 0.5]

    expect = np.array([orig(10, 10, 30, 30), orig(12, 12, 32, 32), orig(50, 40, 70, 52)])
    expect[:, [0, 2]] = expect[:, [0, 2]].clip(0, 128)
    expect[:, [1, 3]] = expect[:, [1, 3]].clip(0, 64)
    np.testing.assert_allclose(boxes, expect, atol=1e-4)
    assert boxes[2, 2] == 128.0 and boxes[2, 3] == 64.0  # E really was clipped
    assert boxes[0, 1] == 0.0  # A's top lies in the grey band: clipped to the image

    # class filter: only oranges; agnostic NMS: C is then suppressed by A
    only_orange = YoloDetector(DetectorConfig(model, classes=(1,)))
    _, s1, c1 = only_orange.detect(image)
    np.testing.assert_array_equal(c1, [1, 1])
    np.testing.assert_allclose(s1, [0.70, 0.60], rtol=1e-6)
    agnostic = YoloDetector(DetectorConfig(model, agnostic_nms=True))
    _, s2, _ = agnostic.detect(image)
    np.testing.assert_allclose(s2, [0.95, 0.60], rtol=1e-6)
    # max_detections keeps the best
    top1 = YoloDetector(DetectorConfig(model, max_detections=1))
    assert len(top1.detect(image)[0]) == 1


def test_nms_matches_greedy_reference():
    rng = np.random.default_rng(3)
    for _ in range(20):
        k = int(rng.integers(1, 40))
        xy = rng.uniform(0, 100, (k, 2))
        wh = rng.uniform(5, 40, (k, 2))
        boxes = np.concatenate([xy, xy + wh], axis=1)
        scores = rng.permutation(np.linspace(0.1, 0.99, k))
        classes = rng.integers(0, 3, k)
        thr = float(rng.uniform(0.2, 0.8))
        got = nms(boxes, scores, classes, thr)
        assert list(got) == greedy_nms(boxes, scores, classes, thr)


@pytest.mark.parametrize(
    "size, rect",
    [((480, 640), (100, 50, 220, 170)), ((300, 200), (20, 120, 90, 280)), ((64, 64), (5, 9, 30, 40))],
)
def test_letterbox_end_to_end_red_blob(tmp_path, size, rect):
    """A red rectangle drawn in the original image comes back as its own box, whatever the aspect."""
    model = make_yolo_onnx(tmp_path / "m.onnx", imgsz=96)
    det = YoloDetector(DetectorConfig(model))
    h, w = size
    image = np.zeros((h, w, 3), np.uint8)
    x1, y1, x2, y2 = rect
    image[y1:y2, x1:x2, 0] = 255
    boxes, scores, cls = det.detect(image)
    assert len(boxes) == 1 and cls[0] == 0 and scores[0] == pytest.approx(0.9)
    scale = min(96 / h, 96 / w)
    np.testing.assert_allclose(boxes[0], rect, atol=1.5 / scale)
    # nothing red: the blob anchor scores 0, so no detection
    assert len(det.detect(np.zeros((h, w, 3), np.uint8))[0]) == 0


def test_letterbox_pixels_grey_and_centred():
    image = np.full((100, 200, 3), 7, np.uint8)
    out, lb = letterbox(image, (64, 64))
    assert out.shape == (64, 64, 3) and lb.pad_y == 16 and lb.pad_x == 0
    assert (out[:16] == 114).all() and (out[48:] == 114).all() and (out[16:48] == 7).all()


@settings(max_examples=200, deadline=None)
@given(
    h=st.integers(1, 2000),
    w=st.integers(1, 2000),
    s=st.sampled_from([32, 64, 320, 640]),
    auto=st.booleans(),
    fx=st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)),
)
def test_letterbox_round_trip(h, w, s, auto, fx):
    lb = letterbox_geometry((h, w), (s, s), stride=32, auto=auto)
    # the resized image fits, the padding is split evenly, and auto keeps to stride multiples
    new_w, new_h = round(w * lb.scale_x), round(h * lb.scale_y)
    assert new_w <= lb.input_w and new_h <= lb.input_h and max(new_w - lb.input_w, new_h - lb.input_h) >= -32
    assert abs(lb.input_w - new_w - 2 * lb.pad_x) <= 1 and abs(lb.input_h - new_h - 2 * lb.pad_y) <= 1
    assert lb.input_w <= s and lb.input_h <= s
    if auto:
        assert lb.input_w % 32 == 0 or lb.input_w == new_w + (s - new_w) % 32
    assert new_w == s or new_h == s  # one side fills the input
    a, b, c, d = fx
    box = np.array([min(a, b) * w, min(c, d) * h, max(a, b) * w, max(c, d) * h])
    back = lb.to_original(lb.to_input(box))
    np.testing.assert_allclose(back[0], box, atol=1e-6 * max(h, w))
    inp = lb.to_input(box)[0]
    assert inp[0] >= lb.pad_x - 1e-9 and inp[2] <= lb.pad_x + new_w + 1e-9


# ------------------------------------------------------------------------------------------ errors


def test_missing_model_names_path_and_layout(tmp_path):
    with pytest.raises(ModelError, match=r"nothere\.onnx does not exist.*\[1, 3, S, S\].*\[1, 4 \+ nc, N\]"):
        YoloDetector(DetectorConfig(tmp_path / "nothere.onnx"))


def test_garbage_model_file(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"this is not onnx")
    with pytest.raises(ModelError, match=r"bad\.onnx could not be loaded.*\[1, 3, S, S\]"):
        YoloDetector(DetectorConfig(bad))


def test_wrong_output_shape_for_names(tmp_path):
    path = make_yolo_onnx(tmp_path / "w.onnx", meta={"names": str({0: "apple", 1: "orange", 2: "pear"})})
    with pytest.raises(
        ModelError, match=r"w\.onnx: output output0 is \[1, 6, 1\] but metadata names 3 classes"
    ):
        YoloDetector(DetectorConfig(path))


def test_wrong_input_shape(tmp_path):
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 1, 64, 64])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, 64, 64])
    model = helper.make_model(
        helper.make_graph([helper.make_node("Identity", ["images"], ["y"])], "g", [x], [y]),
        opset_imports=[helper.make_opsetid("", 17)],
    )
    model.ir_version = 8
    onnx.save(model, tmp_path / "gray.onnx")
    with pytest.raises(ModelError, match=r"gray\.onnx: input images is tensor\(float\) \[1, 1, 64, 64\]"):
        YoloDetector(DetectorConfig(tmp_path / "gray.onnx"))


def test_another_input_size_needs_a_dynamic_model(tmp_path):
    model = make_yolo_onnx(tmp_path / "fixed.onnx", imgsz=96)
    assert YoloDetector(DetectorConfig(model, imgsz=96)).input_hw == (96, 96)
    with pytest.raises(
        ModelError, match=r"fixed\.onnx: input is fixed at \[96, 96\]; imgsz 192 needs a model"
    ):
        YoloDetector(DetectorConfig(model, imgsz=192))
    with pytest.raises(ValueError, match="imgsz must be in"):
        DetectorConfig(model, imgsz=8)


def test_config_rejects_bad_threshold():
    with pytest.raises(ValueError, match="conf_threshold must be in"):
        DetectorConfig("x.onnx", conf_threshold=1.5)


# ------------------------------------------------------------------------------------------ actor


class _Frames(Actor):
    out = Output(RgbFrame)

    def __init__(self, name, frames):
        super().__init__(name)
        self.frames = frames

    async def run(self):
        for f in self.frames:
            await self.clock.sleep_until(f.stamp_ns)
            await self.out.send(f)
        # stay alive a moment: the graph stops when its sources finish
        await self.clock.sleep_until(self.frames[-1].stamp_ns + 100_000_000)


class _Sink(Actor):
    inp = Input(Detections)

    def __init__(self, name):
        super().__init__(name)
        self.got: list[Detections] = []

    async def on_inp(self, msg):
        self.got.append(msg)


def test_detector_actor_stamps_and_boxes(tmp_path):
    model = make_yolo_onnx(tmp_path / "m.onnx", imgsz=64)
    intr = CameraIntrinsics.from_fov(128, 96, 90)
    frames = []
    for k in range(4):
        img = np.zeros((96, 128, 3), np.uint8)
        img[10 + 5 * k : 40 + 5 * k, 20:60, 0] = 255
        frames.append(RgbFrame(1_000_000 * (k + 1), "front", img, intr))
    g = Graph("det")
    g.add(_Frames("cam", frames))
    g.add(DetectorActor("detector", DetectorConfig(model)))
    sink = g.add(_Sink("sink"))
    g.connect("cam.out", "detector.frames", Policy.BLOCK)
    g.connect("detector.detections", "sink.inp", Policy.BLOCK)
    asyncio.run(g.run(SimClock(), duration_s=1.0))
    assert [d.stamp_ns for d in sink.got] == [f.stamp_ns for f in frames]
    for k, d in enumerate(sink.got):
        assert d.camera == "front" and d.boxes_xyxy.dtype == np.float32
        np.testing.assert_allclose(d.boxes_xyxy[0], [20, 10 + 5 * k, 60, 40 + 5 * k], atol=3)


_SHIPPED: dict[int, YoloDetector] = {}


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(1, 300), w=st.integers(1, 300), side=st.sampled_from([64, 320, 640]), seed=st.integers(0, 9)
)
def test_preprocess_blob_is_the_letterboxed_image_over_255(h, w, side, seed):
    """The blob is NCHW float32 RGB / 255 of a grey-padded, ratio-kept resize, built here independently
    (the shipped model is dynamic, so the padding is only up to the stride)."""
    if side not in _SHIPPED:
        model = Path(__file__).resolve().parents[1] / "models" / "fruit.onnx"
        _SHIPPED[side] = YoloDetector(DetectorConfig(model, imgsz=side))
    image = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    blob, lb = _SHIPPED[side].preprocess(image)
    nw, nh = round(w * lb.scale_x), round(h * lb.scale_y)
    ref = np.full((lb.input_h, lb.input_w, 3), 114, np.uint8)
    interp = cv2.INTER_AREA if lb.scale_x < 1 else cv2.INTER_LINEAR
    resized = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh), interpolation=interp)
    ref[int(lb.pad_y) : int(lb.pad_y) + nh, int(lb.pad_x) : int(lb.pad_x) + nw] = resized
    assert blob.dtype == np.float32 and blob.flags.c_contiguous
    np.testing.assert_array_equal(blob, ref.transpose(2, 0, 1)[None].astype(np.float32) / np.float32(255))
