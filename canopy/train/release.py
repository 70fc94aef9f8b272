"""Make the shipped default model from a training run: models/fruit.pt, fruit.onnx, fruit.json.

Copies the run's best checkpoint (half-precision EMA weights, for `--init`), exports it to ONNX in
the YOLOv8 layout (height and width dynamic, so small-fruit frames can be run upsampled), evaluates
the ONNX file on held-out data through the deployed detector path, and writes fruit.json with the
metrics (validation and test apart), the photo split, the fixed test split (kept from the
existing fruit.json), the learning curve and the data attribution. Every path it records is relative
to the repository (../shared for the data beside it), so fruit.json says how to remake each file.

    python -m canopy.train.release --run runs/fruit --split runs/apple_split/split.json \
        --eval real_val=runs/apple_split/data.yaml --eval real_test=runs/apple_test/data.yaml:test \
        --out models
"""

from __future__ import annotations

import argparse
import csv
import json
import os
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


REPO = Path(__file__).resolve().parents[2]
PATH_KEYS = ("data", "out", "init")  # the train_config fields that hold paths


def portable(path: str | os.PathLike | None) -> str | None:
    """A path as fruit.json records it: relative to the repository, never the machine's absolute one."""
    if path is None:
        return None
    return os.path.relpath(os.path.abspath(path), REPO)


def _rounded(v):
    if isinstance(v, float):
        return round(v, 4)
    return {k: _rounded(x) for k, x in v.items()} if isinstance(v, dict) else v


def release(
    run: Path,
    out: Path,
    split: dict,
    evals: dict[str, tuple[Path, str]],
    name: str = "fruit",
    test_split: dict | None = None,
) -> dict:
    """`evals` maps a label to (data.yaml, split name): validation and test figures side by side."""
    out.mkdir(parents=True, exist_ok=True)
    ckpt = load_checkpoint(run / "best.pt")
    shutil.copy(run / "best.pt", out / f"{name}.pt")
    onnx_path = export_onnx(ckpt, out / f"{name}.onnx", dynamic=True)
    metrics = {}
    for label, (data, which) in evals.items():
        spec = load_spec(data)
        m = evaluate_onnx(
            onnx_path, spec.images(which), spec.names, progress=False, scales=spec.image_scales(which)
        )
        metrics[label] = {
            "data": portable(data),
            "split": which,
            **{k: _rounded(v) for k, v in m.items() if not k.startswith("pr_")},
            "commands": [
                f"canopy eval-detector --data {portable(data)} --model {portable(out / f'{name}.onnx')} "
                f"--split {which}"
            ],
        }
    curve = []
    if (run / "curve.csv").is_file():  # the learning curve up to now (a run may still be going)
        with open(run / "curve.csv") as f:
            curve = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    train_config = dict(ckpt.get("train_config") or {})
    for k in PATH_KEYS:
        if train_config.get(k):
            train_config[k] = portable(train_config[k])
    split = {**split, "root": portable(split["root"])} if "root" in split else split
    info = {
        "model": f"{name}.onnx",
        "checkpoint": f"{name}.pt",
        "architecture": "canopy.train.model.Detector (YOLOv8-style, anchor-free, strides 8/16/32)",
        "model_config": ckpt["model_config"],
        "imgsz": ckpt["imgsz"],
        "names": {str(k): v for k, v in ckpt["names"].items()},
        "epoch": ckpt.get("epoch"),
        "train_config": train_config,
        "split": split,
        **({"test_split": test_split} if test_split else {}),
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
        "--eval",
        action="append",
        default=[],
        metavar="LABEL=DATA.yaml[:SPLIT]",
        help="held-out data and its split (default val); e.g. real_test=runs/apple_test/data.yaml:test",
    )
    ap.add_argument("--out", type=Path, default=Path("models"))
    a = ap.parse_args(argv)
    evals = {}
    for e in a.eval:
        label, sep, spec = e.partition("=")
        if not sep:
            ap.error(f"--eval {e!r}: expected LABEL=DATA.yaml[:SPLIT]")
        data, _, which = spec.partition(":")
        evals[label] = (Path(data), which or "val")
    previous = a.out / "fruit.json"  # the test split is fixed once and carried from model to model
    test_split = json.loads(previous.read_text()).get("test_split") if previous.is_file() else None
    info = release(a.run, a.out, json.loads(a.split.read_text()), evals, test_split=test_split)
    for label, m in info["metrics"].items():
        print(
            f"{label}: mAP@0.5 {m['map50']:.3f} mAP@0.5:0.95 {m['map50_95']:.3f} P {m['precision']:.3f} "
            f"R {m['recall']:.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
