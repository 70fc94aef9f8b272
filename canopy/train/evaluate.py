"""Evaluate an ONNX detector on a YOLO split through the deployed path (actors.detector.yolo), no torch.

The detector runs exactly as on the vehicle (letterbox, onnxruntime, decode, NMS); a low confidence
threshold (0.001) keeps the whole precision-recall curve for mAP, and precision / recall are
quoted at the operating threshold (0.25 by default, the detector's default). Images of a data.yaml
entry with a `scale` are seen at that multiple of the model's size (the model must be dynamic).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
from tqdm import tqdm

from actors.detector.yolo import DetectorConfig, YoloDetector, scaled_size
from canopy.train.data import read_image, read_labels, to_xyxy
from canopy.train.metrics import ImageResult, evaluate


def predict_onnx(
    model: str | Path,
    images: list[Path],
    nc: int,
    iou: float = 0.6,
    progress: bool = True,
    scales: list[float] | None = None,
):
    """Detections for every image, each seen at the model's imgsz times its scale (see data.py)."""
    det = YoloDetector(DetectorConfig(model, conf_threshold=0.001, iou_threshold=iou, max_detections=300))
    by_size: dict[int, YoloDetector] = {}
    results = []
    for p, scale in tqdm(list(zip(images, scales or [1.0] * len(images))), desc="eval", disable=not progress):
        size = scaled_size(max(det.model_hw), scale, det.stride)
        if size not in by_size:
            by_size[size] = (
                det if size == max(det.input_hw) else YoloDetector(replace(det.config, imgsz=size))
            )
        rgb = cv2.cvtColor(read_image(p), cv2.COLOR_BGR2RGB)
        boxes, scores, cids = by_size[size].detect(rgb)
        h, w = rgb.shape[:2]
        cls, xyxy = to_xyxy(read_labels(p, nc), w, h)
        results.append(ImageResult(w, h, xyxy, cls, boxes, scores, cids))
    return det, results


def evaluate_onnx(
    model, images, names, conf_threshold: float = 0.25, progress: bool = True, scales=None
) -> dict:
    det, results = predict_onnx(model, images, len(names), progress=progress, scales=scales)
    if len(det.names) != len(names):
        raise ValueError(
            f"model {model} has {len(det.names)} classes {det.names}; the data has {len(names)}: {names}"
        )
    return evaluate(results, names, conf_threshold)
