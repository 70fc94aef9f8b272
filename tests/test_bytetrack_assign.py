"""ByteTrack's assignment: the matching that minimises the sum of (cost - thresh) over its pairs.

Checked on the reference's own example, against a brute-force optimum over every partial matching, and
on a scene run through the tracker where taking the most pairs would swap two fruit's ids.
"""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.tracker.bytetrack import ByteTracker, assign, iou_matrix


def box(cx, cy, w=40.0, h=40.0):
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def objective(cost: np.ndarray, pairs, thresh: float) -> float:
    return float(sum(cost[r, c] - thresh for r, c in pairs))


def brute_force_optimum(cost: np.ndarray, thresh: float) -> float:
    """Every partial one-to-one matching of rows to columns, pairs under `thresh` only."""
    n, m = cost.shape
    best = 0.0  # the empty matching
    for k in range(1, min(n, m) + 1):
        for rows in itertools.combinations(range(n), k):
            for cols in itertools.permutations(range(m), k):
                c = cost[list(rows), list(cols)]
                if np.all(c < thresh):
                    best = min(best, float(np.sum(c - thresh)))
    return best


def test_the_references_example_prefers_one_confident_pair():
    """Threshold 0.8: (0,0) alone scores 0.225 - 0.8 = -0.575; (0,1) and (1,0) together only -0.235."""
    cost = np.array([[0.225, 0.744], [0.621, np.inf]])
    pairs, un_rows, un_cols = assign(cost, 0.8)
    assert pairs == [(0, 0)] and un_rows == [1] and un_cols == [1]


def test_a_pair_at_or_above_the_threshold_is_never_taken():
    pairs, un_rows, un_cols = assign(np.array([[0.5, 0.7], [0.9, np.nan]]), 0.5)
    assert pairs == [] and un_rows == [0, 1] and un_cols == [0, 1]
    assert assign(np.zeros((0, 3)), 0.5) == ([], [], [0, 1, 2])
    assert assign(np.zeros((2, 0)), 0.5) == ([], [0, 1], [])


_matrices = st.tuples(st.integers(1, 5), st.integers(1, 5), st.integers(0, 2**32 - 1), st.floats(0.2, 1.0))


@settings(max_examples=200, deadline=None)
@given(_matrices)
def test_assignment_reaches_the_brute_force_optimum(args):
    n, m, seed, thresh = args
    rng = np.random.default_rng(seed)
    cost = rng.uniform(0.0, 1.2, (n, m))
    cost[rng.random((n, m)) < 0.2] = np.inf  # gated pairs, as a cost matrix may carry them
    pairs, un_rows, un_cols = assign(cost, thresh)
    assert len({r for r, _ in pairs}) == len(pairs) == len({c for _, c in pairs})
    assert all(cost[r, c] < thresh for r, c in pairs)
    assert sorted(un_rows + [r for r, _ in pairs]) == list(range(n))
    assert sorted(un_cols + [c for _, c in pairs]) == list(range(m))
    assert np.isclose(objective(cost, pairs, thresh), brute_force_optimum(cost, thresh), atol=1e-9)


def test_a_fruit_missed_for_one_frame_keeps_its_id_while_a_new_one_appears():
    """Fruit A and B side by side, tracked for five frames; in the sixth B is hidden and a new fruit C
    shows on A's other side, while A's box shifts a little towards B. Taking the most pairs gives A's id
    to C and B's to A; ByteTrack's objective keeps A's, starts C anew, and B gets its own back."""
    xa, xb, xc = 100.0, 116.0, 78.0
    tracker = ByteTracker()
    ids: list[dict[str, int]] = []
    for k in range(10):
        if k < 5:
            dets = {"A": box(xa, 100), "B": box(xb, 100)}
        elif k == 5:
            dets = {"A": box(xa + 3, 100), "C": box(xc, 100)}
        else:
            dets = {"A": box(xa, 100), "B": box(xb, 100), "C": box(xc, 100)}
        names = list(dets)
        boxes = np.array([dets[n] for n in names])
        seen = {}
        for t in tracker.update(boxes, np.full(len(names), 0.9)):
            seen[names[int(np.argmax(iou_matrix(t.box_xyxy[None], boxes)[0]))]] = t.track_id
        ids.append(seen)
    a, b = ids[4]["A"], ids[4]["B"]
    assert ids[5] == {"A": a}  # C is new: confirmed from its second frame on
    c = ids[6]["C"]
    assert c not in (a, b)
    assert all(frame == {"A": a, "B": b, "C": c} for frame in ids[6:])
