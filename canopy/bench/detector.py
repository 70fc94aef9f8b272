"""`canopy bench detector`: the detector at the sizes counting runs it, beside the bare onnxruntime run.

Counting sees each 640 x 480 flight frame at twice its size (a 1280 x 960 input, boxes down to the
tracker's low threshold); `--upscale 1` runs it at 640 x 480, and real photo crops run at the
model's own 640 x 640. For each case the three steps of `YoloDetector.detect` (letterbox and blob,
`session.run`, decode with threshold and NMS) are timed one after the other on each frame, so pre- and
post-processing are quoted as a share of the session's own time on the same input, with the same
threads (best of each step; medians in the JSON); the whole `detect` call is timed too. Frames are
the real apple crops shipped for tests (tests/data/applebbch81, cut to 640 x 480 for the flight
cases), else seeded random images.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from actors.detector.yolo import DetectorConfig, YoloDetector, decode, scaled_size
from actors.reconstruction.count import CountConfig
from canopy.bench import BenchResult

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "models" / "fruit.onnx"
CROPS = REPO / "tests" / "data" / "applebbch81" / "images"
FLIGHT_HW = (480, 640)
BUDGET = 0.10  # pre + post within this share of the session time


@dataclass(frozen=True)
class Case:
    name: str
    frame_hw: tuple[int, int]
    upscale: float
    conf: float
    threads: int  # 0: onnxruntime's default (what counting uses)


def _cases(quick: bool) -> list[Case]:

    low = CountConfig().tracker.low_thresh  # counting passes boxes down to the tracker's low threshold
    cases = [
        Case("count, 640x480 at 2x", FLIGHT_HW, 2.0, low, 0),
        Case("count, 640x480 at 2x", FLIGHT_HW, 2.0, low, 1),
        Case("count, 640x480 at 1x", FLIGHT_HW, 1.0, low, 0),
        Case("photo crop 640x640", (640, 640), 1.0, 0.25, 0),
    ]
    return cases[:1] + cases[2:3] if quick else cases


def _frames(n: int, hw: tuple[int, int]) -> tuple[list[np.ndarray], str]:
    h, w = hw
    paths = sorted(CROPS.glob("*.jpg"))[:n] if CROPS.is_dir() else []
    out = []
    for p in paths:
        rgb = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        y0, x0 = (rgb.shape[0] - h) // 2, (rgb.shape[1] - w) // 2
        if y0 >= 0 and x0 >= 0:
            out.append(np.ascontiguousarray(rgb[y0 : y0 + h, x0 : x0 + w]))
    if out:
        return out, f"{len(out)} real apple crops, centre {w}x{h}"
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)], f"{n} random {w}x{h} images"


def _detector(model: Path, case: Case) -> YoloDetector:
    side = scaled_size(max(case.frame_hw), case.upscale)
    return YoloDetector(
        DetectorConfig(model, conf_threshold=case.conf, imgsz=side, intra_op_threads=case.threads)
    )


def _steps(det: YoloDetector, frames: list[np.ndarray], repeat: int) -> dict[str, np.ndarray]:
    c = det.config
    ms: dict[str, list[float]] = {"pre": [], "session": [], "post": [], "full": [], "boxes": []}
    for _ in range(repeat):
        for f in frames:
            t0 = time.perf_counter()
            blob, lb = det.preprocess(f)
            t1 = time.perf_counter()
            out = det.infer(blob)
            t2 = time.perf_counter()
            boxes, _, _ = decode(out, lb, c.conf_threshold, c.iou_threshold, c.classes, c.max_detections)
            t3 = time.perf_counter()
            det.detect(f)
            t4 = time.perf_counter()
            for k, dt in zip(("pre", "session", "post", "full"), (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                ms[k].append(dt * 1e3)
            ms["boxes"].append(len(boxes))
    return {k: np.array(v) for k, v in ms.items()}


def run(quick: bool = False, model: Path = MODEL) -> BenchResult:
    n, repeat = (3, 1) if quick else (8, 2)
    cases, rows = [], []
    what = ""
    for case in _cases(quick):
        det = _detector(model, case)
        frames, what = _frames(n, case.frame_hw)
        det.detect(frames[0])  # warm up: the first run allocates onnxruntime's buffers
        t = _steps(det, frames, repeat)
        med = {k: float(np.median(v)) for k, v in t.items()}
        # best of each step, as the other suites quote: on a shared machine the least disturbed run
        best = {k: float(v.min()) for k, v in t.items()}
        _, _, ih, iw = det.preprocess(frames[0])[0].shape
        fig = {
            "case": case.name,
            "frame": [case.frame_hw[1], case.frame_hw[0]],
            "input": [int(iw), int(ih)],
            "conf_threshold": case.conf,
            "threads": case.threads or "onnxruntime default",
            **{f"{k}_ms_best": best[k] for k in ("session", "full", "pre", "post")},
            **{f"{k}_ms_median": med[k] for k in ("session", "full", "pre", "post")},
            "full_over_session": best["full"] / best["session"],
            "pre_share_of_session": best["pre"] / best["session"],
            "post_share_of_session": best["post"] / best["session"],
            "pre_share_median": med["pre"] / med["session"],
            "post_share_median": med["post"] / med["session"],
            "boxes_per_frame": float(t["boxes"].mean()),
            "frames": what,
        }
        fig["within_budget"] = fig["pre_share_of_session"] + fig["post_share_of_session"] <= BUDGET
        cases.append(fig)
        w, h = fig["input"]
        threads = "ort default threads" if not case.threads else f"{case.threads} thread"
        rows.append(
            (
                f"{case.name} ({w}x{h}, {threads})",
                f"{best['session']:.1f} ms session, full {fig['full_over_session']:.3f}x",
                f"pre {100 * fig['pre_share_of_session']:.1f}% + post "
                f"{100 * fig['post_share_of_session']:.1f}% of session (budget {100 * BUDGET:.0f}%); "
                f"{fig['boxes_per_frame']:.1f} boxes at {case.conf}",
            )
        )
    rows.append(("frames", what.rsplit(", centre", 1)[0], f"cut to each case's frame; model {model.name}"))
    return BenchResult({"model": model.name, "budget_share": BUDGET, "cases": cases}, rows)
