"""The real apple crops shipped for tests (tests/data/applebbch81, see its README): one crop of each
test photo in models/fruit.json, so tests need no data outside the repository."""

from __future__ import annotations

import shutil
from pathlib import Path

SUBSET = Path(__file__).resolve().parent / "data" / "applebbch81"


def crops() -> list[Path]:
    return sorted((SUBSET / "images").glob("*.jpg"))


def copy_crops(root: Path, images: list[Path]) -> Path:
    """Copy these crops and their labels into root/images and root/labels; returns root."""
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for p in images:
        shutil.copy(p, root / "images" / p.name)
        label = SUBSET / "labels" / f"{p.stem}.txt"
        if label.is_file():
            shutil.copy(label, root / "labels" / label.name)
    return root
