"""Split a YOLO image folder BY PHOTO into train, validation and a test split used for nothing else.

Crops of one photo overlap, so a split by crop would leak the validation fruit into training. The
lists are written as .txt files of image paths, which data.yaml's `train` / `val` / `test` accept
beside folders.

The test split is drawn once and fixed in models/fruit.json before any training (`draw_test_photos`):
it chooses no checkpoint, input size or threshold. Validation photos are drawn from the rest.

    python -m canopy.train.split ../shared/data/applebbch81 --val-photos 8 --out runs/apple_split \
        --exclude-test models/fruit.json
    python -m canopy.train.split ../shared/data/applebbch81 --test-only models/fruit.json \
        --out runs/apple_test --subset tests/data/applebbch81
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np

from canopy.train.data import IMAGE_SUFFIXES, photo_id

TEST_SEED, TEST_PHOTOS = 0, 20
TEST_RULE = (
    "numpy.random.default_rng(seed).choice(sorted(pool), size=n, replace=False), then sorted; "
    "pool: the `added_70` prefixes of the data's photos.json (photos no earlier model trained or "
    "validated on)"
)


def draw_test_photos(pool: list[str], n: int = TEST_PHOTOS, seed: int = TEST_SEED) -> list[str]:
    """The test photos: n prefixes of `pool` without replacement, as TEST_RULE says, sorted."""
    prefixes = sorted(set(pool))
    if not 0 < n <= len(prefixes):
        raise ValueError(f"test split: {n} photos asked of a pool of {len(prefixes)}")
    return sorted(np.random.default_rng(seed).choice(prefixes, size=n, replace=False).tolist())


def _groups(root: Path) -> dict[str, list[Path]]:
    images = sorted(p for p in (Path(root) / "images").rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise ValueError(f"{root}/images: no images")
    groups: dict[str, list[Path]] = defaultdict(list)
    for p in images:
        groups[photo_id(p)].append(p)
    return groups


def split_by_photo(
    root: Path, n_val: int, seed: int = 0, exclude: tuple[str, ...] = ()
) -> tuple[list[Path], list[Path], list[str], list[str]]:
    """Image paths and photo ids of train and validation; every crop of a photo on the same side.

    `exclude` holds photo prefixes (`DSC_1042`) left out of both: the test split."""
    groups = _groups(root)
    ids = sorted(i for i in groups if i.split("/")[-1] not in set(exclude))
    if not 0 < n_val < len(ids):
        raise ValueError(
            f"{root}: {len(ids)} photos; --val-photos must be between 1 and {len(ids) - 1}, got {n_val}"
        )
    rng = np.random.default_rng([seed, 2024])
    val_ids = sorted(rng.choice(ids, size=n_val, replace=False).tolist())
    train_ids = [i for i in ids if i not in set(val_ids)]
    train = [p for i in train_ids for p in groups[i]]
    val = [p for i in val_ids for p in groups[i]]
    return train, val, train_ids, val_ids


def _yaml(out: Path, splits: dict[str, str], names: dict[int, str] | None) -> Path:
    lines = [f"path: {out.resolve()}", *(f"{k}: {v}" for k, v in splits.items()), "names:"]
    lines += [f"  {k}: {v}" for k, v in (names or {0: "fruit"}).items()]
    yaml_path = out / "data.yaml"
    yaml_path.write_text("\n".join(lines) + "\n")
    return yaml_path


def write_split(
    root: Path,
    out: Path,
    n_val: int,
    seed: int = 0,
    names: dict[int, str] | None = None,
    exclude: tuple[str, ...] = (),
) -> Path:
    """Write train.txt, val.txt, split.json and data.yaml into `out`; returns the data.yaml path.

    split.json records `root` as given (a relative path stays relative, so it can go into fruit.json)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train, val, train_ids, val_ids = split_by_photo(Path(root), n_val, seed, exclude)
    (out / "train.txt").write_text("".join(f"{p.resolve()}\n" for p in train))
    (out / "val.txt").write_text("".join(f"{p.resolve()}\n" for p in val))
    split = {
        "root": str(root),
        "seed": seed,
        "train_photos": train_ids,
        "val_photos": val_ids,
        "excluded_test_photos": sorted(exclude),
        "n_train_images": len(train),
        "n_val_images": len(val),
    }
    (out / "split.json").write_text(json.dumps(split, indent=2))
    return _yaml(out, {"train": "train.txt", "val": "val.txt"}, names)


def write_test_split(root: Path, out: Path, photos: list[str], names: dict[int, str] | None = None) -> Path:
    """Write test.txt (every crop of the given photo prefixes) and a data.yaml whose `test` is it."""
    groups = _groups(Path(root))
    by_prefix = {i.split("/")[-1]: v for i, v in groups.items()}
    missing = [p for p in photos if p not in by_prefix]
    if missing:
        raise ValueError(f"{root}: no crops of test photo(s) {', '.join(missing)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "test.txt").write_text("".join(f"{q.resolve()}\n" for p in photos for q in by_prefix[p]))
    return _yaml(out, {"test": "test.txt"}, names)


def copy_test_subset(root: Path, out: Path, photos: list[str]) -> list[Path]:
    """Copy the middle crop (by sorted name) of each test photo and its label into out/images, out/labels.

    The repository's tests run on this subset (tests/data/applebbch81), so they need no data beside it;
    the files are copied byte for byte, labels with their images."""
    by_prefix = {i.split("/")[-1]: v for i, v in _groups(Path(root)).items()}
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(exist_ok=True)
    copied = []
    for p in photos:
        crop = by_prefix[p][len(by_prefix[p]) // 2]
        shutil.copy(crop, out / "images" / crop.name)
        label = Path(root) / "labels" / f"{crop.stem}.txt"
        if label.is_file():  # a crop without apples has no label file
            shutil.copy(label, out / "labels" / label.name)
        copied.append(out / "images" / crop.name)
    return copied


def recorded_test_photos(info_json: Path) -> list[str]:
    """The fixed test photo prefixes recorded in a model's json (models/fruit.json)."""
    try:
        info = json.loads(Path(info_json).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{info_json}: not a readable model json ({exc})") from None
    try:
        return list(info["test_split"]["test_photos"])
    except KeyError:
        raise ValueError(f"{info_json}: no `test_split.test_photos`") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="a folder with images/ and labels/")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--val-photos", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--exclude-test", type=Path, metavar="MODEL.json", help="leave out the test photos recorded here"
    )
    ap.add_argument(
        "--test-only", type=Path, metavar="MODEL.json", help="write only the test split recorded here"
    )
    ap.add_argument(
        "--subset", type=Path, metavar="DIR", help="with --test-only: also copy one crop per test photo here"
    )
    a = ap.parse_args(argv)
    try:
        if a.test_only:
            photos = recorded_test_photos(a.test_only)
            print(write_test_split(a.root, a.out, photos))
            if a.subset:
                print(f"{len(copy_test_subset(a.root, a.subset, photos))} crops -> {a.subset}")
        else:
            exclude = tuple(recorded_test_photos(a.exclude_test)) if a.exclude_test else ()
            print(write_split(a.root, a.out, a.val_photos, a.seed, exclude=exclude))
    except ValueError as exc:
        ap.exit(2, f"canopy.train.split: {exc}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
