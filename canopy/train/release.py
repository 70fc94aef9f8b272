"""Make the shipped default model from a training run: models/fruit.pt, fruit.onnx, fruit.json.

Copies the run's best checkpoint (half-precision EMA weights, for `--init`), exports it to ONNX in
the YOLOv8 layout (height and width dynamic, so small-fruit frames can be run upsampled), evaluates
the ONNX file on held-out data through the deployed detector path, and writes fruit.json with the
metrics, the photo split, the learning curve and the data attribution.

    python -m canopy.train.release --run /work/runs/fruit --split /work/runs/apple_split/split.json \
        --eval real=/work/runs/apple_split/data.yaml --out models
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path

from canopy.train.data import load_spec
from canopy.train.evaluate import evaluate_onnx
from canopy.train.export import export_onnx, load_checkpoint

ATTRIBUTION = (
    "Trained in part on the AppleBBCH81 dataset by its authors (LatHort orchard, Dobele, Latvia; "
    "Kaggle projectlzp201910094/applebbch81; github.com/ai-agriculture-circuits-and-systems/AppleBBCH81), "
    "licensed CC BY 4.0 (https://creativecommons.org/licenses/by/4.0/)."
)


def release(run: Path, out: Path, split: dict, evals: dict[str, Path], name: str = "fruit") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    ckpt = load_checkpoint(run / "best.pt")
    shutil.copy(run / "best.pt", out / f"{name}.pt")
    onnx_path = export_onnx(ckpt, out / f"{name}.onnx", dynamic=True)
    metrics = {}
    for label, data in evals.items():
        spec = load_spec(data)
        m = evaluate_onnx(
            onnx_path, spec.images("val"), spec.names, progress=False, scales=spec.image_scales("val")
        )
        metrics[label] = {
            "data": str(data),
            **{
                k: round(v, 4) if isinstance(v, float) else v for k, v in m.items() if not k.startswith("pr_")
            },
            "command": f"canopy eval-detector --data {data} --model {out / f'{name}.onnx'} --split val",
        }
    curve = []
    if (run / "curve.csv").is_file():  # the learning curve up to now (a run may still be going)
        with open(run / "curve.csv") as f:
            curve = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    info = {
        "model": f"{name}.onnx",
        "checkpoint": f"{name}.pt",
        "architecture": "canopy.train.model.Detector (YOLOv8-style, anchor-free, strides 8/16/32)",
        "model_config": ckpt["model_config"],
        "imgsz": ckpt["imgsz"],
        "names": {str(k): v for k, v in ckpt["names"].items()},
        "epoch": ckpt.get("epoch"),
        "train_config": ckpt.get("train_config"),
        "split": split,
        "trained_on": ckpt.get("trained_on", []),
        "metrics": metrics,
        "learning_curve": [{k: round(v, 4) for k, v in r.items()} for r in curve],
        "attribution": ATTRIBUTION,
    }
    (out / f"{name}.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="training run folder (best.pt, summary.json)")
    ap.add_argument("--split", type=Path, required=True, help="split.json of the real photos")
    ap.add_argument(
        "--eval", action="append", default=[], metavar="LABEL=DATA.yaml", help="held-out data (val split)"
    )
    ap.add_argument("--out", type=Path, default=Path("models"))
    a = ap.parse_args(argv)
    evals = dict(e.split("=", 1) for e in a.eval)
    info = release(a.run, a.out, json.loads(a.split.read_text()), {k: Path(v) for k, v in evals.items()})
    for label, m in info["metrics"].items():
        print(
            f"{label}: mAP@0.5 {m['map50']:.3f} mAP@0.5:0.95 {m['map50_95']:.3f} P {m['precision']:.3f} "
            f"R {m['recall']:.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
