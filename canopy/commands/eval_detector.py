"""`canopy eval-detector --data DATA.yaml --model FILE`: precision, recall, mAP@0.5, mAP@0.5:0.95 (COCO).

Runs the ONNX model through the same code as `canopy detect` (onnxruntime, no torch) on a split of a
YOLO dataset; COCO metrics from pycocotools, recall at ByteTrack's high threshold (0.3) and figures
by box size; writes a precision-recall plot PNG.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from canopy.errors import UsageError
from canopy.options import check_output_file_or_new_folder, finite_float


def register(sub: argparse._SubParsersAction) -> None:
    from canopy.train.metrics import SIZE_BANDS, SIZE_RULE

    p = sub.add_parser(
        "eval-detector",
        help="precision, recall and COCO mAP of an ONNX detector on a YOLO dataset",
        description="Evaluate a YOLOv8-layout ONNX model on one split of a YOLO dataset (data.yaml); "
        "COCO metrics by pycocotools; recall at score 0.3 (ByteTrack's high threshold); precision, "
        f"recall (at --conf) and AP50 by box size ({', '.join(SIZE_BANDS)} px; {SIZE_RULE}); "
        "a precision-recall plot PNG beside the JSON.",
    )
    p.add_argument("--data", type=Path, required=True, metavar="DATA.yaml")
    p.add_argument(
        "--model", type=Path, default=None, metavar="FILE", help="ONNX model (default models/fruit.onnx)"
    )
    p.add_argument("--split", default="val", help="train, val or test (default val)")
    p.add_argument(
        "--conf", type=finite_float, default=0.25, help="confidence threshold for precision/recall (0.25)"
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the figures as JSON")
    p.add_argument(
        "--plot",
        type=Path,
        metavar="PNG",
        help="precision-recall plot (default beside --json, else pr_curve.png)",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    if args.json is not None:
        check_output_file_or_new_folder(args.json, "--json")
    if args.plot is not None:
        check_output_file_or_new_folder(args.plot, "--plot")
    from actors.detector.yolo import ModelError
    from canopy.train.data import DataError, load_spec
    from canopy.train.evaluate import evaluate_onnx
    from canopy.train.metrics import plot_pr

    model = args.model or Path(__file__).resolve().parents[2] / "models" / "fruit.onnx"
    if not 0 <= args.conf <= 1:
        raise UsageError(f"--conf {args.conf}: expected a value in [0, 1]")
    try:
        spec = load_spec(args.data)
        images = spec.images(args.split)
        m = evaluate_onnx(model, images, spec.names, args.conf, scales=spec.image_scales(args.split))
    except (DataError, ModelError, ValueError) as exc:
        raise UsageError(str(exc)) from exc
    plot = args.plot or (args.json.with_suffix(".png") if args.json else Path("pr_curve.png"))
    plot.parent.mkdir(parents=True, exist_ok=True)
    plot_pr(m, plot, title=f"{Path(model).name} on {args.data.name}:{args.split}")
    print(
        f"{Path(model).name} on {args.split} ({m['n_images']} images, {m['n_gt']} boxes): "
        f"precision {m['precision']:.3f} recall {m['recall']:.3f} (conf >= {args.conf}), "
        f"recall {m['recall_at_0.3']:.3f} at 0.3, "
        f"mAP@0.5 {m['map50']:.3f}, mAP@0.5:0.95 {m['map50_95']:.3f}; PR plot {plot}"
    )
    for band, b in m["by_size"].items():
        if band != "rule" and b["n_gt"]:
            print(
                f"  boxes {band} px: {b['n_gt']} true, {b['n_det']} found; precision "
                f"{_fmt(b['precision'])} recall {_fmt(b['recall'])} (recall {_fmt(b['recall_at_0.3'])} "
                f"at 0.3), AP50 {_fmt(b['ap50'])}"
            )
    if args.json:
        out = {
            "model": str(model),
            "data": str(args.data),
            "split": args.split,
            "conf_threshold": args.conf,
            **{k: v for k, v in m.items() if not k.startswith("pr_")},
            "pr_plot": str(plot),
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"
