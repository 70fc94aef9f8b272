"""Train or fine-tune the detector on YOLO-format data, on CPU, resumable, with validation every epoch.

AdamW with a linear warm-up then a cosine decay, an exponential moving average of the weights (the
EMA is what gets validated, kept and exported), validation mAP from pycocotools after each epoch on
the decoded output the ONNX model would give, the best checkpoint kept, the learning curve as CSV
and PNG. `last.pt` holds everything needed to resume; data order and augmentation depend only on
(seed, epoch, index), so a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from actors.detector.yolo import decode as yolo_decode
from actors.detector.yolo import letterbox as yolo_letterbox
from actors.detector.yolo import scaled_size
from canopy.train.data import (
    Augment,
    EpochSampler,
    YoloDataset,
    collate,
    load_spec,
    photo_id,
    read_image,
    read_labels,
    to_xyxy,
)
from canopy.train.export import export_onnx, load_checkpoint
from canopy.train.loss import DetectionLoss
from canopy.train.metrics import ImageResult, evaluate
from canopy.train.model import Detector, build, from_config, n_params

CURVE_FIELDS = ["epoch", "lr", "loss", "box", "cls", "map50", "map50_95", "precision", "recall", "seconds"]


@dataclass
class TrainConfig:
    data: str
    out: str
    epochs: int = 100
    imgsz: int = 320
    crop: int | None = 256  # training samples are crops of this side at the imgsz scale (None: imgsz)
    batch: int = 16
    seed: int = 0
    init: str | None = None
    size: str = "nano"
    lr: float = 0.002
    final_lr_ratio: float = 0.01
    weight_decay: float = 0.05
    warmup_epochs: float = 2.0
    close_mosaic: int = 5  # last epochs without mosaic, so the model ends on whole images
    ema_decay: float = 0.998
    ema_tau: float = 300.0
    workers: int = 1
    threads: int = 1
    cache: bool = True
    max_iters_per_epoch: int | None = None  # cap, for smoke tests
    augment: dict = field(default_factory=dict)  # overrides of Augment fields
    export: bool = True
    max_epochs_this_run: int | None = None  # stop after this many epochs (resume later with --resume)


class ModelEMA:
    """Exponential moving average of weights and BN statistics, with a ramp for early updates."""

    def __init__(self, model: torch.nn.Module, decay: float, tau: float, updates: int = 0):
        self.ema = copy.deepcopy(model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, updates

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        msd = model.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])


def _param_groups(model: torch.nn.Module, weight_decay: float):
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        (decay if p.ndim > 1 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_at(it: int, total: int, warmup: int, base: float, final_ratio: float) -> float:
    if it < warmup:
        return base * (it + 1) / warmup
    t = (it - warmup) / max(1, total - warmup)
    return base * (final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


@torch.no_grad()
def predict_torch(
    model: Detector,
    images: list[Path],
    imgsz: int,
    batch: int = 8,
    conf: float = 0.001,
    iou: float = 0.6,
    nc: int = 1,
    progress: bool = False,
    scales: list[float] | None = None,
) -> list[ImageResult]:
    """Run the torch model as the ONNX file would run: letterbox, export-layout output, yolo decode.

    Each image is letterboxed to imgsz times its scale; a batch holds images of one size."""
    was = model.export_mode, model.training
    model.eval()
    model.export_mode = True
    groups: dict[int, list[Path]] = {}
    for p, s in zip(images, scales or [1.0] * len(images)):
        groups.setdefault(scaled_size(imgsz, s), []).append(p)
    chunks = [
        (size, ps[i : i + batch]) for size, ps in sorted(groups.items()) for i in range(0, len(ps), batch)
    ]
    results = []
    try:
        for size, chunk in tqdm(chunks, desc="val", leave=False, disable=not progress):
            blobs, geoms, metas = [], [], []
            for p in chunk:
                rgb = cv2.cvtColor(read_image(p), cv2.COLOR_BGR2RGB)
                padded, lb = yolo_letterbox(rgb, (size, size))
                blobs.append(padded.transpose(2, 0, 1))
                geoms.append(lb)
                h, w = rgb.shape[:2]
                cls, xyxy = to_xyxy(read_labels(p, nc), w, h)
                metas.append((w, h, cls, xyxy))
            x = torch.from_numpy(np.ascontiguousarray(np.stack(blobs))).float() / 255.0
            out = model(x).numpy()
            for k, lb in enumerate(geoms):
                boxes, scores, cids = yolo_decode(out[k : k + 1], lb, conf, iou, None, 300)
                w, h, cls, xyxy = metas[k]
                results.append(ImageResult(w, h, xyxy, cls, boxes, scores, cids))
    finally:
        model.export_mode = was[0]
        model.train(was[1])
    return results


def _plot_curve(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    a.plot(ep, [r["loss"] for r in rows], label="total")
    a.plot(ep, [r["box"] for r in rows], label="box (CIoU)")
    a.plot(ep, [r["cls"] for r in rows], label="class (BCE)")
    a.set_xlabel("epoch")
    a.set_ylabel("training loss")
    a.legend()
    a.grid(alpha=0.3)
    b.plot(ep, [r["map50"] for r in rows], label="mAP@0.5")
    b.plot(ep, [r["map50_95"] for r in rows], label="mAP@0.5:0.95")
    b.plot(ep, [r["recall"] for r in rows], label="recall@0.25", ls="--")
    b.set_xlabel("epoch")
    b.set_ylabel("validation")
    b.set_ylim(0, 1)
    b.legend()
    b.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _compact(state: dict) -> dict:
    """Half-precision float weights: a checkpoint to ship and to `--init` from, not to resume."""
    return {k: (v.half() if v.is_floating_point() else v).clone() for k, v in state.items()}


def train(cfg: TrainConfig, resume: bool = False, log=print) -> dict:
    """Run (or resume) training; returns the summary written to OUT/summary.json."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    last_path = out / "last.pt"
    state = None
    if resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"{last_path}: nothing to resume (no last.pt in {out})")
        state = torch.load(last_path, map_location="cpu", weights_only=False)
        saved = TrainConfig(**state["train_config"])
        # keep the data and model of the run; allow more epochs, threads, workers
        cfg = replace(
            saved,
            epochs=cfg.epochs or saved.epochs,
            threads=cfg.threads,
            workers=cfg.workers,
            out=cfg.out,
            max_epochs_this_run=cfg.max_epochs_this_run,
        )
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    spec = load_spec(cfg.data)
    names = spec.names
    nc = len(names)
    train_images = spec.images("train")
    val_images = spec.splits.get("val", [])
    val_scales = spec.scales.get("val", [])
    trained_on = sorted({photo_id(p) for p in train_images})
    aug = Augment(**cfg.augment)
    crop = min(cfg.crop or cfg.imgsz, cfg.imgsz)
    ds = YoloDataset(
        train_images,
        nc,
        cfg.imgsz,
        aug,
        cfg.seed,
        crop=crop,
        cache=cfg.cache,
        no_mosaic_from=cfg.epochs - cfg.close_mosaic,
        scales=spec.image_scales("train"),
    )

    if state is not None:
        model = from_config(state["model_config"])
        model.load_state_dict(state["raw_model"])
    elif cfg.init:
        init = load_checkpoint(cfg.init)
        model = from_config({**init["model_config"], "nc": nc})
        src = {k: v.float() if v.is_floating_point() else v for k, v in init["model"].items()}
        own = model.state_dict()
        kept = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
        model.load_state_dict(kept, strict=False)
        if len(kept) < len(own):
            model.head.reset_bias()
            log(f"init from {cfg.init}: {len(own) - len(kept)} tensors re-initialised (class count {nc})")
        trained_on = sorted(set(trained_on) | set(init.get("trained_on", [])))
    else:
        model = build(cfg.size, nc)
    model.train()
    log(
        f"model: {n_params(model) / 1e6:.2f} M parameters; {len(train_images)} train images "
        f"({len(trained_on)} photos), {len(val_images)} val images"
    )

    opt = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.999))
    ema = ModelEMA(model, cfg.ema_decay, cfg.ema_tau)
    loss_fn = DetectionLoss()
    ipe = len(ds) // cfg.batch if len(ds) >= cfg.batch else 1
    if cfg.max_iters_per_epoch:
        ipe = min(ipe, cfg.max_iters_per_epoch)
    total = cfg.epochs * ipe
    warmup = (
        min(int(cfg.warmup_epochs * ipe), max(total // 3, 1))
        if not cfg.init
        else max(1, min(ipe, total // 5))
    )
    history: list[dict] = []
    best = -1.0
    start = 0
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        ema.ema.load_state_dict(state["ema"])
        ema.updates = state["ema_updates"]
        history = state["history"]
        best = state["best_map50"]
        start = state["epoch"] + 1
        trained_on = state["trained_on"]
        log(f"resumed from {last_path} after epoch {state['epoch'] + 1}/{cfg.epochs}")

    def ckpt(weights: dict, epoch: int, compact: bool) -> dict:
        return {
            "model_config": asdict(model.cfg),
            "model": _compact(weights) if compact else weights,
            "names": names,
            "imgsz": cfg.imgsz,
            "trained_on": trained_on,
            "epoch": epoch,
            "metrics": history[-1] if history else {},
            "train_config": asdict(cfg),
        }

    sampler = EpochSampler(len(ds), cfg.seed, start)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=min(cfg.batch, len(ds)),
        sampler=sampler,
        collate_fn=collate,
        num_workers=cfg.workers,
        drop_last=len(ds) >= cfg.batch,
        persistent_workers=cfg.workers > 0,
    )
    stop = cfg.epochs if not cfg.max_epochs_this_run else min(cfg.epochs, start + cfg.max_epochs_this_run)
    for epoch in range(start, stop):
        t0 = time.perf_counter()
        sampler.set_epoch(epoch)
        sums = {"loss": 0.0, "box": 0.0, "cls": 0.0}
        n = 0
        bar = tqdm(loader, total=ipe, desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False)
        for i, (imgs, gcls, gbox, gmask) in enumerate(bar):
            if i >= ipe:
                break
            it = epoch * ipe + i
            lr = lr_at(it, total, warmup, cfg.lr, cfg.final_lr_ratio)
            for g in opt.param_groups:
                g["lr"] = lr
            loss, parts = loss_fn(model(imgs), gcls, gbox, gmask)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            ema.update(model)
            n += 1
            sums["loss"] += float(loss.detach()) / imgs.shape[0]
            sums["box"] += parts["box"]
            sums["cls"] += parts["cls"]
            bar.set_postfix(loss=f"{sums['loss'] / n:.3f}", lr=f"{lr:.2e}")
        bar.close()
        row = {"epoch": epoch + 1, "lr": lr, **{k: v / max(n, 1) for k, v in sums.items()}}
        if val_images:
            m = evaluate(predict_torch(ema.ema, val_images, cfg.imgsz, nc=nc, scales=val_scales), names)
            row.update({k: m[k] for k in ("map50", "map50_95", "precision", "recall")})
        else:
            row.update({"map50": 0.0, "map50_95": 0.0, "precision": 0.0, "recall": 0.0})
        row["seconds"] = time.perf_counter() - t0
        history.append(row)
        log(
            f"epoch {epoch + 1}/{cfg.epochs}: loss {row['loss']:.3f} "
            f"(box {row['box']:.3f}, cls {row['cls']:.3f}) "
            f"val mAP@0.5 {row['map50']:.3f} mAP@0.5:0.95 {row['map50_95']:.3f} P {row['precision']:.3f} "
            f"R {row['recall']:.3f} [{row['seconds']:.0f} s]"
        )
        ema_state = {k: v.clone() for k, v in ema.ema.state_dict().items()}
        if row["map50"] > best or not val_images:
            best = row["map50"]
            torch.save(ckpt(ema_state, epoch, compact=True), out / "best.pt")
        full = ckpt(ema_state, epoch, compact=False)
        full.update(
            raw_model=model.state_dict(),
            ema=ema_state,
            optimizer=opt.state_dict(),
            ema_updates=ema.updates,
            history=history,
            best_map50=best,
        )
        torch.save(full, out / "last.tmp")
        (out / "last.tmp").replace(last_path)
        with open(out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
            w.writeheader()
            w.writerows([{k: r.get(k) for k in CURVE_FIELDS} for r in history])
        _plot_curve(history, out / "curve.png")

    summary = {
        "best_map50": best,
        "epochs": cfg.epochs,
        "history": history,
        "trained_on": trained_on,
        "names": names,
        "imgsz": cfg.imgsz,
    }
    summary["finished"] = stop >= cfg.epochs
    if cfg.export and summary["finished"] and (out / "best.pt").is_file():
        onnx_path = export_onnx(load_checkpoint(out / "best.pt"), out / "best.onnx")
        summary["onnx"] = str(onnx_path)
        log(f"exported {onnx_path}")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
