"""Export a detector checkpoint to ONNX in the ultralytics YOLOv8 layout, with its metadata, and verify it.

Input `images` [1, 3, S, S] float32, output `output0` [1, 4 + nc, N]; metadata_props `names`,
`imgsz`, `stride`, `task` as ultralytics writes them (Python literals in strings), plus `trained_on`
(the photo ids the weights saw). The legacy TorchScript exporter is used: the dynamo exporter needs
onnxscript, which the train extra does not carry.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from canopy.train.model import STRIDES, from_config


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or "model_config" not in ckpt or "model" not in ckpt:
        raise ValueError(f"{path}: not a canopy detector checkpoint (expected keys model_config, model)")
    return ckpt


def model_from_checkpoint(ckpt: dict) -> torch.nn.Module:
    model = from_config(ckpt["model_config"])
    state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
    model.load_state_dict(state)
    return model.eval()


def export_onnx(
    ckpt: dict,
    out: str | Path,
    imgsz: int | None = None,
    opset: int = 17,
    verify: bool = True,
    dynamic: bool = False,
) -> Path:
    """Write the ONNX file; with `verify`, compare onnxruntime's output with torch's on a random image.

    `dynamic` leaves height and width free (the metadata keeps the trained imgsz as the default), so
    the detector can run small-fruit frames upsampled; verified then also on a non-square input."""
    import onnx

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = model_from_checkpoint(ckpt)
    model.export_mode = True
    s = int(imgsz or ckpt["imgsz"])
    if s % max(STRIDES):
        raise ValueError(f"imgsz {s} must be a multiple of {max(STRIDES)}")
    x = torch.rand(1, 3, s, s, generator=torch.Generator().manual_seed(0))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the legacy exporter, chosen on purpose
        torch.onnx.export(
            model,
            (x,),
            str(out),
            input_names=["images"],
            output_names=["output0"],
            opset_version=opset,
            dynamo=False,
            do_constant_folding=True,
            dynamic_axes={"images": {2: "height", 3: "width"}, "output0": {2: "anchors"}}
            if dynamic
            else None,
        )
    m = onnx.load(str(out))
    names = {int(k): str(v) for k, v in ckpt["names"].items()}
    if dynamic:  # the exporter leaves batch and channel symbolic too; they are fixed by the layout
        dims = m.graph.output[0].type.tensor_type.shape.dim
        dims[0].dim_value, dims[1].dim_value = 1, 4 + len(names)
    meta = {
        "description": "canopy fruit detector (YOLOv8 output layout)",
        "author": "canopy",
        "task": "detect",
        "stride": str(max(STRIDES)),
        "imgsz": str([s, s]),
        "names": str(names),
        "trained_on": str(list(ckpt.get("trained_on", []))),
        "model_config": json.dumps(ckpt["model_config"]),
    }
    del m.metadata_props[:]
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, str(out))
    if verify:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        probes = [x]
        if dynamic:
            h, w = 32 * (s // 64 + 1), s + 64  # non-square, multiples of the largest stride
            probes.append(torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(1)))
        for probe in probes:
            with torch.no_grad():
                ref = model(probe).numpy()
            got = sess.run(["output0"], {"images": probe.numpy()})[0]
            h, w = probe.shape[2:]
            n = sum((h // st) * (w // st) for st in STRIDES)
            if got.shape != (1, 4 + len(names), n):
                raise RuntimeError(f"{out}: output shape {got.shape}, expected {(1, 4 + len(names), n)}")
            err = float(np.abs(got - ref).max())
            if err > 1e-3 * max(1.0, float(np.abs(ref).max())):
                raise RuntimeError(f"{out}: onnxruntime differs from torch by {err} on a {h}x{w} input")
    return out
