"""Detection metrics with pycocotools: mAP@0.5, mAP@0.5:0.95, and precision / recall at a threshold.

pycocotools is the reference implementation of the COCO metrics; precision and recall at one
confidence threshold come from its own per-image matching (evalImgs at IoU 0.5), so every figure
here rests on the same matching, the per-size figures too (its area ranges, set to SIZE_BANDS).
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ImageResult:
    """Ground truth and predictions for one image, boxes x1 y1 x2 y2 in its pixels."""

    width: int
    height: int
    gt_boxes: np.ndarray
    gt_classes: np.ndarray
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    classes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _coco(results: list[ImageResult], names: dict[int, str]):
    from pycocotools.coco import COCO

    images, anns, dets = [], [], []
    for i, r in enumerate(results, 1):
        images.append({"id": i, "width": int(r.width), "height": int(r.height)})
        for b, c in zip(np.asarray(r.gt_boxes).reshape(-1, 4), np.asarray(r.gt_classes).reshape(-1)):
            w, h = float(b[2] - b[0]), float(b[3] - b[1])
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": i,
                    "category_id": int(c) + 1,
                    "bbox": [float(b[0]), float(b[1]), w, h],
                    "area": w * h,
                    "iscrowd": 0,
                }
            )
        for b, s, c in zip(
            np.asarray(r.boxes).reshape(-1, 4),
            np.asarray(r.scores).reshape(-1),
            np.asarray(r.classes).reshape(-1),
        ):
            dets.append(
                {
                    "image_id": i,
                    "category_id": int(c) + 1,
                    "score": float(s),
                    "bbox": [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])],
                }
            )
    gt = COCO()
    gt.dataset = {
        "images": images,
        "annotations": anns,
        "categories": [{"id": k + 1, "name": v} for k, v in names.items()],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt = gt.loadRes(dets) if dets else None
    return gt, dt


TRACK_THRESHOLD = 0.3  # ByteTrack's high threshold: boxes above it start and carry tracks
# Box size bands by sqrt(width * height) in the image's own pixels (before any data.yaml `scale`), the
# COCO convention with our edges; each band is half-open [lo, hi).
SIZE_BANDS = {"<16": (0.0, 16.0), "16-32": (16.0, 32.0), ">32": (32.0, float("inf"))}
SIZE_RULE = (
    "box size = sqrt(width * height) in the image's own pixels (before any data.yaml scale); bands [lo, hi); "
    "as in COCO a ground-truth box counts in its band, a detection matched to it with it, an unmatched "
    "detection in its own band"
)


def _area_ranges() -> list[list[float]]:
    """pycocotools keeps areas in [lo, hi] inclusive; nudging hi down makes each band [lo, hi)."""
    rngs = [[0.0, 1e12]]
    for lo, hi in SIZE_BANDS.values():
        rngs.append([lo * lo, float(np.nextafter(hi * hi, 0)) if np.isfinite(hi) else 1e12])
    return rngs


def _counts_at(ev, area: list[float], iou_index: int, conf: float) -> tuple[int, int, int]:
    """True positives, false positives and ground-truth boxes of one area range at a score threshold,
    from COCOeval's own matches (ignored boxes, outside the range, left out as COCO does)."""
    tp = fp = n_gt = 0
    for e in ev.evalImgs:
        if e is None or e["aRng"] != area or e["maxDet"] != ev.params.maxDets[-1]:
            continue
        n_gt += int((~np.asarray(e["gtIgnore"], bool)).sum())
        scores = np.asarray(e["dtScores"])
        if not len(scores):
            continue
        keep = scores >= conf
        dm = np.asarray(e["dtMatches"])[iou_index][keep]
        dign = np.asarray(e["dtIgnore"])[iou_index][keep].astype(bool)
        tp += int(((dm > 0) & ~dign).sum())
        fp += int(((dm == 0) & ~dign).sum())
    return tp, fp, n_gt


def evaluate(results: list[ImageResult], names: dict[int, str], conf_threshold: float = 0.25) -> dict:
    """COCO metrics over all images; precision / recall at IoU 0.5 for detections >= conf_threshold.

    Returns map50, map50_95, precision, recall, f1, n_images, n_gt, n_det, `recall_at_0.3` (recall at
    ByteTrack's high threshold), `by_size` (per SIZE_BANDS band: n_gt, n_det, precision, recall at
    conf_threshold, recall_at_0.3 and ap50) and the PR curve at IoU 0.5 (`pr_recall`, `pr_precision`,
    101 points, averaged over classes).
    """
    from pycocotools.cocoeval import COCOeval

    n_gt = int(sum(len(r.gt_boxes) for r in results))
    n_det = int(sum(int((np.asarray(r.scores) >= conf_threshold).sum()) for r in results))
    gt, dt = _coco(results, names)
    track_key = f"recall_at_{TRACK_THRESHOLD}"
    band_zero = {"n_gt": 0, "n_det": 0, "precision": None, "recall": None, track_key: None, "ap50": None}
    empty = {
        "map50": 0.0,
        "map50_95": 0.0,
        "precision": 0.0,
        "recall": 0.0,
        "f1": 0.0,
        track_key: 0.0,
        "by_size": {"rule": SIZE_RULE, **{b: dict(band_zero) for b in SIZE_BANDS}},
        "pr_recall": np.linspace(0, 1, 101).tolist(),
        "pr_precision": [0.0] * 101,
    }
    if dt is None or n_gt == 0:
        return {**empty, "n_images": len(results), "n_gt": n_gt, "n_det": n_det}
    ev = COCOeval(gt, dt, "bbox")
    ev.params.maxDets = [1, 10, 1000]  # orchard crops hold dozens of fruit; COCO's 100 would cap recall
    ev.params.areaRng = _area_ranges()
    ev.params.areaRngLbl = ["all", *SIZE_BANDS]
    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"]  # [T, R, K, A, M]
    iou50 = int(np.argmin(np.abs(ev.params.iouThrs - 0.5)))

    def ap(p: np.ndarray) -> float:
        v = p[p > -1]
        return float(v.mean()) if v.size else 0.0

    map50 = ap(prec[iou50, :, :, 0, -1])
    map50_95 = ap(prec[:, :, :, 0, -1])
    pr = prec[iou50, :, :, 0, -1]
    pr = np.where(pr > -1, pr, np.nan)
    pr_curve = np.nan_to_num(np.nanmean(pr, axis=1) if np.isfinite(pr).any() else np.zeros(101))
    tp, fp, _ = _counts_at(ev, ev.params.areaRng[0], iou50, conf_threshold)
    precision = tp / max(tp + fp, 1)
    recall = tp / max(n_gt, 1)
    f1 = 2 * precision * recall / max(precision + recall, 1e-9)
    by_size: dict = {"rule": SIZE_RULE}
    for a, band in enumerate(SIZE_BANDS, 1):
        area = ev.params.areaRng[a]
        btp, bfp, bgt = _counts_at(ev, area, iou50, conf_threshold)
        ttp, _, _ = _counts_at(ev, area, iou50, TRACK_THRESHOLD)
        by_size[band] = {  # None where a figure has nothing to count (no box of that size)
            "n_gt": bgt,
            "n_det": btp + bfp,
            "precision": btp / (btp + bfp) if btp + bfp else None,
            "recall": btp / bgt if bgt else None,
            track_key: ttp / bgt if bgt else None,
            "ap50": ap(prec[iou50, :, :, a, -1]) if bgt else None,
        }
    return {
        "map50": map50,
        "map50_95": map50_95,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        track_key: _counts_at(ev, ev.params.areaRng[0], iou50, TRACK_THRESHOLD)[0] / max(n_gt, 1),
        "by_size": by_size,
        "n_images": len(results),
        "n_gt": n_gt,
        "n_det": n_det,
        "pr_recall": ev.params.recThrs.tolist(),
        "pr_precision": pr_curve.tolist(),
    }


def plot_pr(metrics: dict, path, title: str = "precision-recall at IoU 0.5") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=110)
    ax.plot(metrics["pr_recall"], metrics["pr_precision"], lw=2)
    ax.scatter(
        [metrics["recall"]], [metrics["precision"]], color="C3", zorder=3, label="at the confidence threshold"
    )
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(f"{title}\nmAP@0.5 {metrics['map50']:.3f}, mAP@0.5:0.95 {metrics['map50_95']:.3f}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
