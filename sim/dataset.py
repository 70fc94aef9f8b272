"""A synthetic YOLO dataset: images rendered along flights through random orchards, boxes from fruit truth.

Layout is the one ultralytics reads: `images/{train,val}/*.jpg`, `labels/{train,val}/*.txt` with one
`class cx cy w h` line per fruit (normalised to 0..1), and `data.yaml` naming the classes. Every
orchard goes wholly to train or wholly to val, so validation never sees a tree it trained on.
Each orchard varies species, size, leaf and fruit density; each image varies the sun, exposure, the
camera's height, distance and angle to the row. `meta.jsonl` keeps, per image, what was drawn.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from actors.messages import CameraIntrinsics
from runtime import derive_rng
from sim.orchard import PART_LEAF, Orchard
from sim.orchard_gen import OrchardLayout, build_orchard
from sim.render import Lighting, Renderer, look_at
from sim.species import get_species

CLASS_NAMES = ("fruit",)  # one class: the counting pipeline needs "fruit", not the species
SPECIES = ("apple", "orange", "walnut", "almond")


@dataclass(frozen=True)
class DatasetConfig:
    images: int
    imgsz: int = 640  # image width in pixels; height is 3/4 of it, like the flight's RGB camera
    seed: int = 0
    images_per_orchard: int = 20
    val_fraction: float = 0.2
    species: Sequence[str] = SPECIES  # each orchard draws one of these
    hfov_deg: float = 90.0
    min_box_px: float = 4.0  # smaller boxes are left out of the labels (and of the counts)
    min_visible: float = 0.25
    jpeg_quality: int = 92
    # The grid of every orchard. There is no one layout here: each orchard draws its species and
    # spacings (OrchardDraw), and `make_orchard` puts them into its OrchardLayout.
    rows: int = 2
    trees_per_row: int = 3

    def check(self) -> None:
        if self.images < 1:
            raise ValueError(f"dataset: images must be >= 1, got {self.images}")
        if self.imgsz < 64 or self.imgsz % 4:
            raise ValueError(f"dataset: imgsz must be a multiple of 4 and >= 64 pixels, got {self.imgsz}")
        if self.images_per_orchard < 1:
            raise ValueError(f"dataset: images_per_orchard must be >= 1, got {self.images_per_orchard}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"dataset: val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.rows < 1 or self.trees_per_row < 1:
            raise ValueError(
                f"dataset: rows and trees_per_row must be >= 1, got {self.rows}, {self.trees_per_row}"
            )
        if not self.species:
            raise ValueError("dataset: species must name at least one preset")
        for s in self.species:
            get_species(s)  # raises naming the unknown preset


@dataclass
class DatasetSummary:
    out: Path
    images: dict[str, int] = field(default_factory=lambda: {"train": 0, "val": 0})
    boxes: dict[str, int] = field(default_factory=lambda: {"train": 0, "val": 0})
    orchards: dict[str, list[int]] = field(default_factory=lambda: {"train": [], "val": []})


@dataclass(frozen=True)
class OrchardDraw:
    """What one orchard of the dataset was built from."""

    index: int
    species: str
    seed: int
    height_m: float
    trunk_height_m: float
    leaf_density: float
    fruit_count: int
    tree_spacing_m: float
    row_spacing_m: float


def draw_orchard(cfg: DatasetConfig, index: int) -> OrchardDraw:
    rng = derive_rng(cfg.seed, f"dataset/orchard/{index}")
    name = str(cfg.species[int(rng.integers(len(cfg.species)))])
    sp = get_species(name)
    scale = float(rng.uniform(0.8, 1.2))
    return OrchardDraw(
        index=index,
        species=sp.name,
        seed=int(rng.integers(1 << 31)),
        height_m=sp.height_m * scale,
        trunk_height_m=sp.trunk_height_m * scale,
        leaf_density=sp.leaf_density * float(rng.uniform(0.6, 1.3)),
        fruit_count=max(5, int(sp.fruit.count * rng.uniform(0.5, 1.5))),
        tree_spacing_m=float(rng.uniform(0.9, 1.4)) * sp.height_m,
        row_spacing_m=float(rng.uniform(1.4, 1.9)) * sp.height_m,
    )


def make_orchard(cfg: DatasetConfig, d: OrchardDraw) -> Orchard:
    """The drawn orchard: the dataset's grid size, the draw's species, spacings and tree sizes."""
    layout = OrchardLayout(
        species=d.species,
        rows=cfg.rows,
        trees_per_row=cfg.trees_per_row,
        tree_spacing_m=d.tree_spacing_m,
        row_spacing_m=d.row_spacing_m,
    )
    return build_orchard(
        layout,
        d.seed,
        height_m=d.height_m,
        trunk_height_m=d.trunk_height_m,
        leaf_density=d.leaf_density,
        fruit_count=d.fruit_count,
    )


def crown_half_width_m(orchard: Orchard, row_spacing_m: float) -> float:
    """How far leaves reach across the row from the trunk line (90th percentile)."""
    leaf = orchard.face_part == PART_LEAF
    if not leaf.any():
        return 0.5
    y = orchard.vertices[orchard.faces[leaf][:, 0], 1]
    off = np.abs(y - np.round(y / row_spacing_m) * row_spacing_m)
    return float(np.quantile(off, 0.9))


def view_poses(
    orchard: Orchard, d: OrchardDraw, n: int, rng: np.random.Generator, cfg: DatasetConfig
) -> list[tuple[np.ndarray, Lighting]]:
    """Cameras in the alleys aimed at a point in a tree's crown, as a flight along the row sees it."""
    trunks = np.array([t.trunk_xy for t in orchard.trees]) if orchard.trees else np.zeros((1, 2))
    crown = crown_half_width_m(orchard, d.row_spacing_m)
    rows_y = np.unique(np.round(trunks[:, 1] / d.row_spacing_m)) * d.row_spacing_m
    out = []
    for _ in range(n):
        tx, ty = trunks[int(rng.integers(len(trunks)))]
        row_y = float(np.round(ty / d.row_spacing_m) * d.row_spacing_m)
        if len(rows_y) == 1:
            side = float(rng.choice([-1.0, 1.0]))
        else:  # stand in an alley beside the row: the last row is seen from below, the others from above
            side = -1.0 if row_y == rows_y.max() else 1.0
        # off the crown, inside the alley
        near = crown + 0.3
        far = max(near + 0.2, min(crown + 2.5, d.row_spacing_m - crown - 0.3))
        dist = float(rng.uniform(near, far))
        target = np.array(
            [
                tx + rng.uniform(-0.5, 0.5) * d.tree_spacing_m,
                ty + side * rng.uniform(0.0, 0.5) * crown,
                rng.uniform(d.trunk_height_m + 0.2 * (d.height_m - d.trunk_height_m), 0.9 * d.height_m),
            ]
        )
        eye = np.array(
            [
                target[0] + rng.uniform(-0.4, 0.4) * dist,
                ty + side * dist,
                max(0.4, target[2] + rng.uniform(-1.0, 0.6)),
            ]
        )
        light = Lighting(
            sun_azimuth_deg=float(rng.uniform(0, 360)),
            sun_elevation_deg=float(rng.uniform(15, 75)),
            sun_irradiance=float(rng.uniform(1.3, 2.4)),
            sky_irradiance=float(rng.uniform(0.4, 0.8)),
            exposure=float(np.exp(rng.normal(0.0, 0.2))),
        )
        out.append((look_at(eye, target), light))
    return out


def yolo_lines(boxes_xyxy: np.ndarray, width: int, height: int, min_box_px: float) -> list[str]:
    """`0 cx cy w h` per box, clipped to the image and normalised; boxes under `min_box_px` left out."""
    lines = []
    for x1, y1, x2, y2 in np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4):
        x1, x2 = np.clip([x1, x2], 0, width)
        y1, y2 = np.clip([y1, y2], 0, height)
        w, h = x2 - x1, y2 - y1
        if w < min_box_px or h < min_box_px:
            continue
        lines.append(
            f"0 {(x1 + x2) / 2 / width:.6f} {(y1 + y2) / 2 / height:.6f} {w / width:.6f} {h / height:.6f}"
        )
    return lines


def write_data_yaml(out: Path) -> Path:
    data = {
        "path": str(out.resolve()),
        "train": "images/train",
        "val": "images/val",
        "nc": len(CLASS_NAMES),
        "names": dict(enumerate(CLASS_NAMES)),
    }
    path = out / "data.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def plan_split(cfg: DatasetConfig) -> list[tuple[int, str, int]]:
    """(orchard index, split, images) for every orchard; at least one orchard per split."""
    n_orch = max(2, math.ceil(cfg.images / cfg.images_per_orchard))
    n_orch = min(n_orch, max(2, cfg.images))
    n_val = min(n_orch - 1, max(1, round(n_orch * cfg.val_fraction)))
    # val orchards spread over the sequence (every k-th), so both splits see every part of the draw
    step = n_orch / n_val
    val = {min(n_orch - 1, int(step * (k + 0.5))) for k in range(n_val)}
    base, extra = divmod(cfg.images, n_orch)
    plan = [(k, "val" if k in val else "train", base + (1 if k < extra else 0)) for k in range(n_orch)]
    return plan  # with 2 or more images every orchard, so both splits, gets at least one


def build_dataset(
    out: str | Path, cfg: DatasetConfig, progress: Callable[[int, int, str], None] | None = None
) -> DatasetSummary:
    """Render `cfg.images` images into `out` in the ultralytics layout; returns what was written."""
    cfg.check()
    out = Path(out)
    for split in ("train", "val"):  # a rebuilt dataset keeps nothing of an older one
        for sub, pattern in (("images", "*.jpg"), ("labels", "*.txt")):
            folder = out / sub / split
            folder.mkdir(parents=True, exist_ok=True)
            for old in folder.glob(pattern):
                old.unlink()
    width, height = cfg.imgsz, cfg.imgsz * 3 // 4
    intr = CameraIntrinsics.from_fov(width, height, cfg.hfov_deg)
    summary = DatasetSummary(out)
    done = 0
    with open(out / "meta.jsonl", "w") as meta:
        for index, split, n_images in plan_split(cfg):
            if n_images <= 0:
                continue
            d = draw_orchard(cfg, index)
            if progress is not None:
                progress(done, cfg.images, f"orchard {index} ({d.species})")
            orchard = make_orchard(cfg, d)
            renderer = Renderer(orchard, seed=d.seed)
            rng = derive_rng(cfg.seed, f"dataset/views/{index}")
            summary.orchards[split].append(index)
            for k, (pose, light) in enumerate(view_poses(orchard, d, n_images, rng, cfg)):
                noise = derive_rng(cfg.seed, f"dataset/noise/{index}/{k}")
                r = renderer.render_rgb(pose, intr, noise, light, cfg.min_visible)
                name = f"o{index:04d}_{k:04d}"
                cv2.imwrite(
                    str(out / "images" / split / f"{name}.jpg"),
                    cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality],
                )
                lines = yolo_lines(r.boxes_xyxy, width, height, cfg.min_box_px)
                (out / "labels" / split / f"{name}.txt").write_text("".join(s + "\n" for s in lines))
                summary.images[split] += 1
                summary.boxes[split] += len(lines)
                record = {
                    "image": f"images/{split}/{name}.jpg",
                    "split": split,
                    "orchard": d.__dict__,
                    "world_from_camera": np.round(pose, 6).tolist(),
                    "sun_azimuth_deg": light.sun_azimuth_deg,
                    "sun_elevation_deg": light.sun_elevation_deg,
                    "exposure": light.exposure,
                    "fruit_ids": [int(i) for i in r.fruit_ids],
                    "labels": len(lines),
                }
                meta.write(json.dumps(record) + "\n")
                done += 1
                if progress is not None:
                    progress(done, cfg.images, f"orchard {index} ({d.species})")
    write_data_yaml(out)
    return summary


def draw_labels(image_path: str | Path, label_path: str | Path) -> np.ndarray:
    """The image (BGR) with its YOLO boxes drawn, to look at a dataset."""
    img = cv2.imread(str(image_path))
    if img is None:
        raise FileNotFoundError(f"cannot read image {image_path}")
    h, w = img.shape[:2]
    for line in Path(label_path).read_text().splitlines():
        _, cx, cy, bw, bh = (float(v) for v in line.split())
        x1, y1 = int(round((cx - bw / 2) * w)), int(round((cy - bh / 2) * h))
        x2, y2 = int(round((cx + bw / 2) * w)), int(round((cy + bh / 2) * h))
        cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), (0, 255, 255), 1)
    return img
