"""YOLO-format datasets in the ultralytics layout, and augmentation for orchard photos.

A data.yaml names `path` (the root, relative to the yaml), `train` and `val` (a folder of images, a
.txt list of image paths, or a list of either, so several datasets train at once) and `names` (a
dict {id: name} or a list). An entry may also be a mapping `{path: ..., scale: S}`: its images are
seen at S times the input size, as the detector will see them (our extension of the layout: rendered
flight frames hold 5-15 px fruit and are detected at twice their size, real photos at theirs).
Labels sit beside the images with `images` replaced by `labels` in the path and a .txt suffix: one
`class cx cy w h` row per box, normalised to the image size.

Every random draw comes from a numpy Generator seeded from (seed, epoch, sample index), so a run is
the same for a seed whatever the number of loader workers.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from actors.detector.yolo import scaled_size

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


class DataError(ValueError):
    """A data.yaml, an image list or a label file that is not what the YOLO layout expects."""


@dataclass(frozen=True)
class DataSpec:
    yaml_path: Path
    names: dict[int, str]
    splits: dict[str, list[Path]]  # split name -> image paths
    scales: dict[str, list[float]]  # split name -> the scale of each image (1 unless its entry says)

    def images(self, split: str) -> list[Path]:
        if split not in self.splits:
            raise DataError(
                f"{self.yaml_path}: no `{split}` split; it has {', '.join(self.splits) or 'none'}"
            )
        return self.splits[split]

    def image_scales(self, split: str) -> list[float]:
        self.images(split)
        return self.scales[split]


def _names(raw, where: Path) -> dict[int, str]:
    if isinstance(raw, list):
        return {i: str(n) for i, n in enumerate(raw)}
    if isinstance(raw, dict):
        try:
            return {int(k): str(v) for k, v in sorted(raw.items(), key=lambda kv: int(kv[0]))}
        except (TypeError, ValueError) as exc:
            raise DataError(f"{where}: `names` keys must be integers, got {list(raw)}") from exc
    raise DataError(f"{where}: `names` must be a list or a dict {{id: name}}, got {type(raw).__name__}")


def _images_of_entry(entry: str, root: Path, where: Path, key: str) -> list[Path]:
    p = Path(entry)
    p = p if p.is_absolute() else root / p
    if p.is_dir():
        found = sorted(q for q in p.rglob("*") if q.suffix.lower() in IMAGE_SUFFIXES)
        if not found:
            raise DataError(
                f"{where}: `{key}` folder {p} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})"
            )
        return found
    if p.suffix == ".txt" and p.is_file():
        out = []
        for line in p.read_text().splitlines():
            line = line.strip()
            if line:
                q = Path(line)
                out.append(q if q.is_absolute() else (p.parent / q if line.startswith(".") else root / q))
        return out
    raise DataError(f"{where}: `{key}` entry {entry!r} -> {p} is neither an image folder nor a .txt list")


def load_spec(yaml_path: str | os.PathLike) -> DataSpec:
    """Read a data.yaml into image lists per split and the class names."""
    yp = Path(yaml_path)
    if not yp.is_file():
        raise DataError(f"{yp}: no such data.yaml")
    try:
        raw = yaml.safe_load(yp.read_text())
    except yaml.YAMLError as exc:
        raise DataError(f"{yp}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise DataError(f"{yp}: expected a mapping with `path`, `train`, `val`, `names`")
    if "names" not in raw:
        raise DataError(f"{yp}: missing `names` (class names)")
    root = Path(raw.get("path") or ".")
    root = root if root.is_absolute() else (yp.parent / root)
    splits, scales = {}, {}
    for key in ("train", "val", "test"):
        if raw.get(key) is None:
            continue
        entries = raw[key] if isinstance(raw[key], list) else [raw[key]]
        splits[key], scales[key] = [], []
        for e in entries:
            path, scale = _entry(e, yp, key)
            found = _images_of_entry(path, root, yp, key)
            splits[key] += found
            scales[key] += [scale] * len(found)
    return DataSpec(yp, _names(raw["names"], yp), splits, scales)


def _entry(e, where: Path, key: str) -> tuple[str, float]:
    """A split entry: a path, or {path, scale}."""
    if not isinstance(e, dict):
        return str(e), 1.0
    if "path" not in e or set(e) - {"path", "scale"}:
        raise DataError(f"{where}: `{key}` entry {e!r} must be a path or a mapping with `path` and `scale`")
    try:
        scale = float(e.get("scale", 1.0))
    except (TypeError, ValueError):
        scale = 0.0
    if not 0.1 <= scale <= 8.0:
        raise DataError(
            f"{where}: `{key}` entry {e['path']!r}: scale must be a number in [0.1, 8], "
            f"got {e.get('scale')!r}"
        )
    return str(e["path"]), scale


def label_path(image: Path) -> Path:
    """The ultralytics convention: the last `images` folder in the path becomes `labels`."""
    parts = list(image.parts)
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            break
    return Path(*parts).with_suffix(".txt")


def read_labels(image: Path, nc: int) -> np.ndarray:
    """Boxes of one image as [n, 5] float32 rows (class, cx, cy, w, h) normalised; none if no file."""
    lp = label_path(image)
    if not lp.is_file():
        return np.zeros((0, 5), np.float32)
    rows = []
    for i, line in enumerate(lp.read_text().splitlines(), 1):
        f = line.split()
        if not f:
            continue
        if len(f) != 5:
            raise DataError(f"{lp}:{i}: expected `class cx cy w h`, got {line!r}")
        try:
            r = [float(v) for v in f]
        except ValueError as exc:
            raise DataError(f"{lp}:{i}: not numbers: {line!r}") from exc
        if not (0 <= r[0] < nc and r[0] == int(r[0])):
            raise DataError(f"{lp}:{i}: class {f[0]} outside 0..{nc - 1}")
        rows.append(r)
    return np.array(rows, np.float32).reshape(-1, 5)


_DSC = re.compile(r"^(DSC_\d+)_")
_CROP = re.compile(r"^(.*?)_\d+$")


def photo_id(image: Path) -> str:
    """The photo a crop was cut from, prefixed by its dataset folder: `applebbch81/DSC_1048`.

    Crops named `DSC_nnnn_..._k` (AppleBBCH81) group by their DSC number; other names drop a
    trailing `_<crop index>`. Crops of one photo overlap, so splits and `trained_on` use this id.
    """
    stem = image.stem
    m = _DSC.match(stem) or _CROP.match(stem)
    pid = m.group(1) if m else stem
    parts = image.parts
    root = (
        parts[len(parts) - 1 - parts[::-1].index("images") - 1]
        if "images" in parts[:-1]
        else image.parent.name
    )
    return f"{root}/{pid}"


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: cannot read the image")
    return img


def to_xyxy(labels: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (class, cx, cy, w, h) rows to class ids and pixel x1, y1, x2, y2 boxes."""
    cls = labels[:, 0].astype(np.int64)
    b = labels[:, 1:] * np.array([w, h, w, h], np.float32)
    xyxy = np.concatenate([b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2], 1)
    return cls, xyxy


@dataclass(frozen=True)
class Augment:
    """Orchard augmentation: scale and crop, flips, HSV and brightness for sun and shade, blur, mosaic."""

    scale: tuple[float, float] = (0.7, 1.5)
    fliplr: float = 0.5
    flipud: float = 0.1
    hue: float = 0.015
    sat: float = 0.6
    val: float = 0.4
    contrast: float = 0.25
    blur: float = 0.15
    mosaic: float = 0.5


def letterbox_fixed(img: np.ndarray, size: int) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Resize keeping the aspect ratio, pad to size x size with grey 114 (YOLOv8 convention)."""
    h, w = img.shape[:2]
    r = min(size / h, size / w)
    nw, nh = round(w * r), round(h * r)
    px, py = (size - nw) / 2, (size - nh) / 2
    out = np.full((size, size, 3), 114, np.uint8)
    rs = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR)
    x0, y0 = int(round(px - 0.1)), int(round(py - 0.1))
    out[y0 : y0 + nh, x0 : x0 + nw] = rs
    return out, r, (x0, y0)


class YoloDataset:
    """Images and boxes of one split, at a fixed square size, augmented when `augment` is set."""

    def __init__(
        self,
        images: list[Path],
        nc: int,
        imgsz: int,
        augment: Augment | None = None,
        seed: int = 0,
        crop: int | None = None,
        cache: bool = False,
        no_mosaic_from: int | None = None,
        scales: list[float] | None = None,
    ):
        """`imgsz` sets the scale (an image's long side maps to imgsz, as at inference); `crop` is the
        side of the training sample cut at that scale (default imgsz: smaller crops cost less CPU and
        keep the fruit at their inference size); `scales` multiplies imgsz per image (see the module
        docstring). Keys given to `__getitem__` encode the epoch: key = epoch * len + index, so
        persistent loader workers need no shared state."""
        if not images:
            raise DataError("the split holds no images")
        self.images = list(images)
        self.scales = list(scales) if scales is not None else [1.0] * len(self.images)
        if len(self.scales) != len(self.images):
            raise DataError(f"{len(self.scales)} scales for {len(self.images)} images")
        self.labels = [read_labels(p, nc) for p in self.images]
        self.imgsz = imgsz
        self.crop = crop or imgsz
        self.aug = augment
        self.seed = seed
        self.cache = cache
        self._cache: dict[int, np.ndarray] = {}
        self.no_mosaic_from = no_mosaic_from

    def __len__(self) -> int:
        return len(self.images)

    def _read(self, i: int) -> np.ndarray:
        """Decoded image i, kept at most 2x imgsz on its long side when caching (JPEG decoding dominates)."""
        if i in self._cache:
            return self._cache[i]
        img = read_image(self.images[i])
        if self.cache:
            h, w = img.shape[:2]
            r = 2 * self.imgsz * self.scales[i] / max(h, w)
            if r < 1:
                img = cv2.resize(img, (round(w * r), round(h * r)), interpolation=cv2.INTER_AREA)
            self._cache[i] = img
        return img

    def _scaled(self, i: int, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image i resized so its long side is imgsz times its scale and a random one; boxes in its pixels."""
        img = self._read(i)
        h, w = img.shape[:2]
        s = self.imgsz * self.scales[i] / max(h, w)
        if rng is not None and self.aug is not None:
            s *= rng.uniform(*self.aug.scale)
        nw, nh = max(1, round(w * s)), max(1, round(h * s))
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        cls, xyxy = to_xyxy(self.labels[i], nw, nh)
        return img, cls, xyxy

    def _place(self, canvas, boxes_out, cls_out, img, cls, xyxy, region, rng):
        """Copy a random window of img into region (x0, y0, x1, y1) of the canvas; keep boxes inside."""
        x0, y0, x1, y1 = region
        rw, rh = x1 - x0, y1 - y0
        h, w = img.shape[:2]
        # window origin in the image; if the image is smaller than the region it is padded
        ox = int(rng.integers(0, w - rw + 1)) if w > rw else -int(rng.integers(0, rw - w + 1))
        oy = int(rng.integers(0, h - rh + 1)) if h > rh else -int(rng.integers(0, rh - h + 1))
        sx0, sy0 = max(ox, 0), max(oy, 0)
        sx1, sy1 = min(ox + rw, w), min(oy + rh, h)
        canvas[y0 + sy0 - oy : y0 + sy1 - oy, x0 + sx0 - ox : x0 + sx1 - ox] = img[sy0:sy1, sx0:sx1]
        if len(xyxy):
            b = xyxy - np.array([ox, oy, ox, oy], np.float32)
            area0 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
            lim = np.array([max(0, -ox), max(0, -oy), min(rw, w - ox), min(rh, h - oy)], np.float32)
            b[:, [0, 2]] = b[:, [0, 2]].clip(lim[0], lim[2])
            b[:, [1, 3]] = b[:, [1, 3]].clip(lim[1], lim[3])
            bw, bh = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
            keep = (bw > 2) & (bh > 2) & (bw * bh > 0.35 * np.maximum(area0, 1e-6))
            b = b[keep] + np.array([x0, y0, x0, y0], np.float32)
            boxes_out.append(b)
            cls_out.append(cls[keep])

    def _colour(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        a = self.aug
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.float32)
        gains = 1 + rng.uniform(-1, 1, 3) * np.array([a.hue, a.sat, a.val])
        hsv[..., 0] = (hsv[..., 0] * gains[0]) % 180
        hsv[..., 1:] = (hsv[..., 1:] * gains[1:]).clip(0, 255)
        out = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR).astype(np.float32)
        c = 1 + rng.uniform(-a.contrast, a.contrast)
        out = ((out - out.mean()) * c + out.mean()).clip(0, 255).astype(np.uint8)
        if rng.random() < a.blur:
            k = int(rng.choice([3, 5]))
            out = cv2.GaussianBlur(out, (k, k), 0)
        return out

    def sample(self, index: int, epoch: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sample: BGR uint8 image [S, S, 3], class ids [n], boxes x1 y1 x2 y2 in its pixels [n, 4].

        Without augmentation S is imgsz times the image's scale (letterboxed); with it S is the crop size."""
        s = self.crop
        if self.aug is None:
            s = scaled_size(self.imgsz, self.scales[index])
            img = read_image(self.images[index])
            h, w = img.shape[:2]
            lb, r, (px, py) = letterbox_fixed(img, s)
            cls, xyxy = to_xyxy(self.labels[index], w, h)
            return lb, cls, xyxy * r + np.array([px, py, px, py], np.float32)
        rng = np.random.default_rng([self.seed, epoch, index])
        canvas = np.full((s, s, 3), 114, np.uint8)
        boxes, classes = [], []
        mosaic = self.aug.mosaic if self.no_mosaic_from is None or epoch < self.no_mosaic_from else 0.0
        if rng.random() < mosaic:
            cx, cy = (int(v) for v in rng.integers(s // 4, 3 * s // 4 + 1, 2))
            regions = [(0, 0, cx, cy), (cx, 0, s, cy), (0, cy, cx, s), (cx, cy, s, s)]
            picks = [index, *rng.integers(0, len(self), 3).tolist()]
            for j, reg in zip(picks, regions):
                if reg[2] > reg[0] and reg[3] > reg[1]:
                    self._place(canvas, boxes, classes, *self._scaled(j, rng), reg, rng)
        else:
            self._place(canvas, boxes, classes, *self._scaled(index, rng), (0, 0, s, s), rng)
        xyxy = np.concatenate(boxes) if boxes else np.zeros((0, 4), np.float32)
        cls = np.concatenate(classes) if classes else np.zeros((0,), np.int64)
        if rng.random() < self.aug.fliplr:
            canvas = canvas[:, ::-1]
            xyxy = np.stack([s - xyxy[:, 2], xyxy[:, 1], s - xyxy[:, 0], xyxy[:, 3]], 1)
        if rng.random() < self.aug.flipud:
            canvas = canvas[::-1]
            xyxy = np.stack([xyxy[:, 0], s - xyxy[:, 3], xyxy[:, 2], s - xyxy[:, 1]], 1)
        canvas = self._colour(np.ascontiguousarray(canvas), rng)
        return canvas, cls, xyxy.astype(np.float32)

    def __getitem__(self, key: int):
        import torch

        epoch, index = divmod(int(key), len(self))
        img, cls, xyxy = self.sample(index, epoch)
        x = torch.from_numpy(np.ascontiguousarray(img[..., ::-1].transpose(2, 0, 1))).float() / 255.0
        return x, torch.from_numpy(cls.astype(np.int64)), torch.from_numpy(xyxy.astype(np.float32))


class EpochSampler:
    """Shuffled keys epoch * n + index for a YoloDataset; the order depends only on (seed, epoch)."""

    def __init__(self, n: int, seed: int, epoch: int = 0):
        self.n, self.seed, self.epoch = n, seed, epoch

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        order = np.random.default_rng([self.seed, self.epoch, 7]).permutation(self.n)
        return iter((self.epoch * self.n + order).tolist())


def collate(batch):
    """Stack images; pad boxes to the batch's largest count ([B, M, 4], classes [B, M], mask [B, M])."""
    import torch

    imgs = torch.stack([b[0] for b in batch])
    m = max(1, max(len(b[1]) for b in batch))
    boxes = torch.zeros(len(batch), m, 4)
    cls = torch.zeros(len(batch), m, dtype=torch.long)
    mask = torch.zeros(len(batch), m, dtype=torch.bool)
    for i, (_, c, b) in enumerate(batch):
        boxes[i, : len(c)] = b
        cls[i, : len(c)] = c
        mask[i, : len(c)] = True
    return imgs, cls, boxes, mask
