"""Fruit pixels from a colour model learnt on the flight's own boxes, against scenes painted by hand."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from actors.reconstruction.fruit_pixels import FruitColour

ORANGE = (235, 140, 30)
LEAF = (50, 110, 40)
SOIL = (200, 185, 160)  # sunlit soil through a gap: bright, hardly saturated


def _canopy(rng: np.random.Generator, h: int = 240, w: int = 320) -> np.ndarray:
    """Leaves of varying shade with texture noise."""
    img = np.empty((h, w, 3), np.float64)
    img[:] = LEAF
    img *= rng.uniform(0.6, 1.3, size=(h, w, 1))
    img += rng.normal(0, 8, size=(h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def _fruit(img: np.ndarray, rng: np.random.Generator, centre: tuple[int, int], r: int) -> np.ndarray:
    """Paint an orange disc with shading and noise; returns its mask."""
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.circle(mask, centre, r, 1, -1)
    shade = rng.uniform(0.75, 1.1, size=img.shape[:2])[..., None]
    painted = np.clip(np.array(ORANGE) * shade + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    img[mask > 0] = painted[mask > 0]
    return mask


def _box(centre: tuple[int, int], r: int) -> list[float]:
    return [centre[0] - r, centre[1] - r, centre[0] + r + 1, centre[1] + r + 1]


@pytest.fixture(scope="module")
def learnt() -> FruitColour:
    """Learnt from 5 frames of 6 whole fruit each, their boxes scored 0.8 (the detector's confident ones)."""
    rng = np.random.default_rng(0)
    samples = []
    for _ in range(5):
        img = _canopy(rng)
        boxes = []
        for _ in range(6):
            c, r = (int(rng.integers(20, 300)), int(rng.integers(20, 220))), int(rng.integers(5, 12))
            _fruit(img, rng, c, r)
            boxes.append(_box(c, r))
        samples.append((img, np.array(boxes, float), np.full(len(boxes), 0.8)))
    return FruitColour.fit(samples)


def test_fruit_pixels_count_the_visible_part_of_a_fruit(learnt):
    """A whole fruit, one behind leaf stripes (half hidden) and a patch of soil the detector took for a
    fruit: the counts are the painted orange pixels within a few per cent, and the soil has none."""
    rng = np.random.default_rng(1)
    img = _canopy(rng)
    whole = _fruit(img, rng, (60, 60), 10)
    hidden = _fruit(img, rng, (160, 120), 10)
    for y in range(110, 132, 4):  # leaves across the second fruit: 2 rows of every 4 hidden
        img[y : y + 2, 148:173] = LEAF
        hidden[y : y + 2, 148:173] = 0
    soil = np.zeros(img.shape[:2], bool)
    soil[190:210, 250:270] = True
    img[soil] = SOIL
    boxes = np.array([_box((60, 60), 10), _box((160, 120), 10), [250, 190, 270, 210]], float)
    got = learnt.fruit_pixels(img, boxes)
    truth = [whole.sum(), hidden.sum()]
    np.testing.assert_allclose(got[:2], truth, rtol=0.05)
    assert truth[1] < 0.7 * truth[0]
    assert got[2] <= 0.02 * soil.sum()


def test_rim_and_lattice_pixels_count_by_their_share_of_fruit(learnt):
    """A fruit behind leaf stalks 1.5 px wide every 3 px, drawn at 4x and averaged down as a camera
    does: most of its pixels are part fruit, part leaf. Counted whole or not at all (by the colour
    model's verdict) they read a third off its area; by their colour's share of fruit within 12%
    (the brighter fruit pulls a blend's chromaticity its way, so the share reads a little high)."""
    rng = np.random.default_rng(4)
    s, r, c = 4, 9, (80, 80)
    big = cv2.resize(_canopy(rng), None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
    fruit = _fruit(big, rng, (c[0] * s, c[1] * s), r * s)
    for x in range(c[0] - r, c[0] + r, 3):  # a leaf stalk 1.5 px wide every 3 px across the fruit
        big[:, x * s : x * s + 6] = LEAF
        fruit[:, x * s : x * s + 6] = 0
    img = cv2.resize(big, None, fx=1 / s, fy=1 / s, interpolation=cv2.INTER_AREA)
    truth = fruit.sum() / s**2
    box = np.array([_box(c, r)], float)
    x1, y1, x2, y2 = box[0].astype(int)
    whole_pixels = np.count_nonzero(learnt.probability(img)[y1:y2, x1:x2] > 127)
    assert abs(whole_pixels - truth) > 0.3 * truth
    np.testing.assert_allclose(learnt.fruit_pixels(img, box)[0], truth, rtol=0.12)


def test_boxes_are_clipped_to_the_image(learnt):
    rng = np.random.default_rng(2)
    img = _canopy(rng)
    mask = _fruit(img, rng, (3, 3), 8)  # mostly outside the frame
    got = learnt.fruit_pixels(img, np.array([[-5, -5, 12, 12], [400, 300, 420, 320]], float))
    np.testing.assert_allclose(got[0], mask.sum(), rtol=0.05)
    assert got[1] == 0
    assert len(learnt.fruit_pixels(img, np.zeros((0, 4)))) == 0


def test_no_confident_box_is_a_clear_error():
    img = _canopy(np.random.default_rng(3))
    with pytest.raises(ValueError, match="no box scored >= 0.5"):
        FruitColour.fit([(img, np.array([[10, 10, 20, 20]], float), np.array([0.3]))])
