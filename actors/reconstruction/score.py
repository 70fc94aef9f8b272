"""Simulation only: a count scored against the truth, one to one, so misses and duplicates cannot cancel.

A fruit's visible share is continuous, so any single "seen" threshold turns fruit near it into misses
one way and extras the other. The scorer therefore puts every fruit in one of three levels for the flight
(`LevelRule`): *must* (clearly seen: half its disc or more, big enough and within the depth of view, in
several frames), *either way* (glimpsed: a tenth of it in a couple of frames), *never* (the rest). A count
is right when must <= count <= must + either way, per tree and in total.

Estimates are matched one to one (Hungarian on distance, gated at `gate_radii` fruit radii) to the must
fruit first, then the estimates left over to the either-way fruit: precision = matched estimates / all
estimates, recall = matched must / must. Matching runs twice, in the world frame and after moving the
estimated map by the yaw-and-translation that lays the estimated trajectory onto the true one (`align`),
so odometry drift does not read as miscounting. Every miss and every extra is given a cause.

`score()` and `visible_truth()` are the older single-threshold score, kept for truth recorded without
visible shares.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from actors.messages import Detections, FruitTruth, Odometry, Tracks
from actors.reconstruction.align import YawAlignment, fit_yaw_alignment, paired_positions

NEVER, EITHER_WAY, MUST = 0, 1, 2
LEVEL_NAMES = {NEVER: "never", EITHER_WAY: "either_way", MUST: "must"}

# why a must fruit has no estimate, in pipeline order
MISS_CAUSES = (
    "not_detected",
    "not_tracked",
    "not_triangulated",
    "rejected",
    "merged",
    "misplaced",
    "unknown",
)
# why an estimate matched no fruit
EXTRA_CAUSES = ("duplicate", "below_either_way", "nothing_near")


@dataclass(frozen=True)
class FruitTable:
    """Simulation truth about fruit (never given to counting): id, centre, radius, tree."""

    fruit_id: np.ndarray  # (K,)
    center_m: np.ndarray  # (K, 3)
    radius_m: np.ndarray  # (K,)
    tree_id: np.ndarray  # (K,)


@dataclass(frozen=True)
class FlightTruth:
    """All the simulation truth of one flight: the fruit table, each frame's fruit, the true poses."""

    table: FruitTable
    frames: list[FruitTruth]
    odometry: list[Odometry] | None = None


@dataclass(frozen=True)
class LevelRule:
    must_share: float = 0.5  # of the fruit's disc visible
    must_frames: int = 3
    must_min_disc_px: float = 8.0  # the whole disc's diameter
    either_share: float = 0.1
    either_frames: int = 2


@dataclass(frozen=True)
class PipelineTrace:
    """What the counter did, as far as the causes of its errors need: per frame its detections and
    confirmed tracks, per landmark its feature tracks and the estimate (counted fruit) it went into."""

    detections: dict[tuple[str, int], Detections]
    tracks: dict[tuple[str, int], Tracks]
    landmark_keys: list[list[tuple[str, int]]]
    landmark_estimate: np.ndarray  # (L,) index into the estimates, or -1 (landmark not counted)

    @classmethod
    def from_count(cls, result) -> PipelineTrace:
        """From a `count.CountResult` (which must carry its detections and tracks)."""
        if not result.tracks:
            raise ValueError("score: the count result carries no tracks to trace")
        lm = result.landmarks
        keys = lm.merged_keys if len(lm.merged_keys) == len(lm) else [[k] for k in lm.keys]
        return cls(
            result.detections, result.tracks, [list(k) for k in keys], np.asarray(result.clusters.labels)
        )


def depth_of_view(mission) -> dict[str, float]:
    """Each camera's depth of view (m) from a mission (`actors.mission.Mission`)."""
    return {c.name: float(c.max_depth_m) for c in mission.cameras}


# ------------------------------------------------------------------------------------------ levels


def _rows_of(table: FruitTable, ids: np.ndarray) -> np.ndarray:
    """Rows of the table for fruit ids (-1 for ids it does not hold)."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    order = np.argsort(table.fruit_id, kind="stable")
    sorted_ids = np.asarray(table.fruit_id, dtype=np.int64)[order]
    if not len(sorted_ids):
        return np.full(len(ids), -1, np.int64)
    pos = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
    return np.where(sorted_ids[pos] == ids, order[pos], -1)


def _depth_for(max_depth_m: float | dict[str, float], camera: str) -> float:
    if isinstance(max_depth_m, dict):
        if camera not in max_depth_m:
            raise ValueError(f"score: no depth of view for camera {camera!r} (have {sorted(max_depth_m)})")
        return float(max_depth_m[camera])
    return float(max_depth_m)


def fruit_levels(
    frames: list[FruitTruth],
    table: FruitTable,
    max_depth_m: float | dict[str, float],
    rule: LevelRule | None = None,
) -> np.ndarray:
    """Per row of `table`, its level (NEVER, EITHER_WAY or MUST) over the flight's frames.

    `max_depth_m` is the cameras' depth of view (one for all, or per camera name), as the mission states
    it: a fruit further than that from the camera centre is not clearly seen, whatever its share.
    """
    rule = rule or LevelRule()
    k = len(table.fruit_id)
    clear, some = np.zeros(k, np.int64), np.zeros(k, np.int64)
    for ft in frames:
        fields = (ft.visible_ids, ft.visible_share, ft.disc_px, ft.range_m)
        if any(f is None for f in fields):
            raise ValueError(
                f"score: FruitTruth at {ft.stamp_ns} ({ft.camera}) has no visible_ids / visible_share / "
                "disc_px / range_m (recorded before they existed): score it with score()"
            )
        rows = _rows_of(table, ft.visible_ids)
        share = np.asarray(ft.visible_share, dtype=np.float64)
        ok = rows >= 0
        good = ok & (share >= rule.must_share) & (np.asarray(ft.disc_px) >= rule.must_min_disc_px)
        good &= np.asarray(ft.range_m) <= _depth_for(max_depth_m, ft.camera)
        clear[np.unique(rows[good])] += 1
        some[np.unique(rows[ok & (share >= rule.either_share)])] += 1
    level = np.full(k, NEVER, np.int64)
    level[some >= rule.either_frames] = EITHER_WAY
    level[clear >= rule.must_frames] = MUST
    return level


# ------------------------------------------------------------------------------------------ matching


def _gated_assignment(est: np.ndarray, ref: np.ndarray, gate: np.ndarray) -> list[tuple[int, int]]:
    """As many (estimate, reference) pairs within `gate` (per reference) as possible, then the nearest."""
    if not len(est) or not len(ref):
        return []
    d = np.linalg.norm(est[:, None, :] - ref[None, :, :], axis=2)
    ok = d <= gate[None, :]
    if not ok.any():
        return []
    # a pair outside the gate costs more than all pairs inside together: the most pairs win first
    big = 1.0 + float(d[ok].sum()) * 2.0
    r, c = linear_sum_assignment(np.where(ok, d, big))
    return [(int(i), int(j)) for i, j in zip(r, c) if ok[i, j]]


def match_levels(
    est_xyz: np.ndarray, table: FruitTable, level: np.ndarray, gate_radii: float = 2.0
) -> np.ndarray:
    """Per estimate, the table row it matched (-1: none): to must fruit first, then the estimates left
    over to either-way fruit."""
    est_xyz = np.asarray(est_xyz, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(est_xyz), -1, np.int64)
    centre = np.asarray(table.center_m, dtype=np.float64).reshape(-1, 3)
    radius = np.asarray(table.radius_m, dtype=np.float64)
    for lv in (MUST, EITHER_WAY):
        rows = np.flatnonzero(level == lv)
        free = np.flatnonzero(out < 0)
        for i, j in _gated_assignment(est_xyz[free], centre[rows], gate_radii * radius[rows]):
            out[free[i]] = rows[j]
    return out


# ------------------------------------------------------------------------------------------ causes


def _box_owner(boxes: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per box, the truth box it stands for (IoU >= 0.5 or its centre inside; the best IoU wins), or -1."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    truth = np.asarray(truth, dtype=np.float64).reshape(-1, 4)
    if not len(boxes) or not len(truth):
        return np.full(len(boxes), -1, np.int64)
    x1 = np.maximum(boxes[:, None, 0], truth[None, :, 0])
    y1 = np.maximum(boxes[:, None, 1], truth[None, :, 1])
    x2 = np.minimum(boxes[:, None, 2], truth[None, :, 2])
    y2 = np.minimum(boxes[:, None, 3], truth[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area_b = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    area_t = (truth[:, 2] - truth[:, 0]) * (truth[:, 3] - truth[:, 1])
    iou = inter / np.maximum(area_b[:, None] + area_t[None, :] - inter, 1e-12)
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    inside = (cx[:, None] >= truth[None, :, 0]) & (cx[:, None] <= truth[None, :, 2])
    inside &= (cy[:, None] >= truth[None, :, 1]) & (cy[:, None] <= truth[None, :, 3])
    cand = (iou >= 0.5) | inside
    score = np.where(cand, iou, -1.0)
    best = np.argmax(score, axis=1)
    return np.where(cand[np.arange(len(boxes)), best], best, -1)


def _evidence(trace: PipelineTrace, frames: list[FruitTruth], table: FruitTable):
    """Per table row: frames with a detection of it, and the track keys that followed it (in two frames
    or more: a point needs two views)."""
    det_frames = np.zeros(len(table.fruit_id), np.int64)
    key_hits: dict[tuple[str, int], Counter] = {}
    for ft in frames:
        frame = (ft.camera, int(ft.stamp_ns))
        rows = _rows_of(table, ft.fruit_ids)
        det = trace.detections.get(frame)
        if det is not None and len(det.boxes_xyxy):
            own = _box_owner(det.boxes_xyxy, ft.boxes_xyxy)
            hit = np.unique(rows[own[own >= 0]])
            det_frames[hit[hit >= 0]] += 1
        trk = trace.tracks.get(frame)
        if trk is not None and len(trk.track_ids):
            own = _box_owner(trk.boxes_xyxy, ft.boxes_xyxy)
            for tid, o in zip(trk.track_ids, own):
                if o >= 0 and rows[o] >= 0:
                    key_hits.setdefault((ft.camera, int(tid)), Counter())[int(rows[o])] += 1
    fruit_keys: dict[int, set] = {}
    for key, hits in key_hits.items():
        for row, n in hits.items():
            if n >= 2:
                fruit_keys.setdefault(row, set()).add(key)
    return det_frames, fruit_keys


def _miss_causes(
    missed: np.ndarray,
    match: np.ndarray,
    trace: PipelineTrace | None,
    frames: list[FruitTruth],
    table: FruitTable,
    min_detected_frames: int = 3,
) -> dict[int, str]:
    """Per missed must row, the first stage of the pipeline that lost it."""
    if trace is None:
        return {int(r): "unknown" for r in missed}
    det_frames, fruit_keys = _evidence(trace, frames, table)
    landmarks_of: dict[tuple[str, int], list[int]] = {}
    for li, keys in enumerate(trace.landmark_keys):
        for key in keys:
            landmarks_of.setdefault((str(key[0]), int(key[1])), []).append(li)
    out = {}
    for r in map(int, missed):
        keys = fruit_keys.get(r, set())
        lms = {li for k in keys for li in landmarks_of.get(k, [])}
        ests = {int(trace.landmark_estimate[li]) for li in lms} - {-1}
        if det_frames[r] < min_detected_frames:
            out[r] = "not_detected"
        elif not keys:
            out[r] = "not_tracked"
        elif not lms:
            out[r] = "not_triangulated"
        elif not ests:
            out[r] = "rejected"
        elif any(match[e] >= 0 and match[e] != r for e in ests if e < len(match)):
            out[r] = "merged"
        else:
            out[r] = "misplaced"
    return out


def _extra_causes(
    est_xyz: np.ndarray, match: np.ndarray, table: FruitTable, level: np.ndarray, gate_radii: float
) -> dict[int, tuple[str, int]]:
    """Per unmatched estimate, (cause, nearest table row or -1)."""
    centre = np.asarray(table.center_m, dtype=np.float64).reshape(-1, 3)
    radius = np.asarray(table.radius_m, dtype=np.float64)
    matched_rows = np.unique(match[match >= 0])
    out = {}
    tree = cKDTree(centre) if len(centre) else None
    reach = gate_radii * (float(radius.max()) if len(radius) else 0.0)
    for e in np.flatnonzero(match < 0):
        p = est_xyz[e]
        if len(matched_rows):
            d = np.linalg.norm(centre[matched_rows] - p, axis=1) / radius[matched_rows]
            j = int(np.argmin(d))
            if d[j] <= 4.0:
                out[int(e)] = ("duplicate", int(matched_rows[j]))
                continue
        near = tree.query_ball_point(p, reach) if tree is not None else []
        best = None
        for j in near:
            d = np.linalg.norm(centre[j] - p) / radius[j]
            if level[j] == NEVER and d <= gate_radii and (best is None or d < best[0]):
                best = (d, j)
        out[int(e)] = ("below_either_way", int(best[1])) if best else ("nothing_near", -1)
    return out


# ------------------------------------------------------------------------------------------ the score


def _frame_score(
    est_xyz: np.ndarray,
    est_tree: np.ndarray,
    table: FruitTable,
    level: np.ndarray,
    frames: list[FruitTruth],
    trace: PipelineTrace | None,
    gate_radii: float,
) -> tuple[dict, dict, np.ndarray]:
    """(summary, errors, match) of one placement of the estimates."""
    match = match_levels(est_xyz, table, level, gate_radii)
    n_est = len(est_xyz)
    must = int(np.sum(level == MUST))
    mlev = np.where(match >= 0, level[np.maximum(match, 0)], -1)
    matched_must, matched_either = int(np.sum(mlev == MUST)), int(np.sum(mlev == EITHER_WAY))
    matched = matched_must + matched_either
    dist = [float(np.linalg.norm(est_xyz[e] - table.center_m[r])) for e, r in enumerate(match) if r >= 0]
    missed = np.setdiff1d(np.flatnonzero(level == MUST), match[match >= 0])
    miss = _miss_causes(missed, match, trace, frames, table)
    extra = _extra_causes(est_xyz, match, table, level, gate_radii)
    wrong = [(e, int(r)) for e, r in enumerate(match) if r >= 0 and int(est_tree[e]) != int(table.tree_id[r])]
    summary = {
        "precision": float(matched / n_est) if n_est else (1.0 if must == 0 else 0.0),
        "recall": float(matched_must / must) if must else 1.0,
        "matched_must": matched_must,
        "matched_either_way": matched_either,
        "position_error_m_median": float(np.median(dist)) if dist else None,
    }
    errors = {
        "missed_must": {c: sum(1 for v in miss.values() if v == c) for c in MISS_CAUSES},
        "unmatched_estimates": {c: sum(1 for v, _ in extra.values() if v == c) for c in EXTRA_CAUSES},
        "wrong_tree": len(wrong),
        "missed": [
            {
                "fruit": int(table.fruit_id[r]),
                "tree": int(table.tree_id[r]),
                "position_m": [round(float(v), 4) for v in table.center_m[r]],
                "cause": c,
            }
            for r, c in sorted(miss.items())
        ],
        "extra": [
            {
                "estimate": e,
                "tree": int(est_tree[e]),
                "position_m": [round(float(v), 4) for v in est_xyz[e]],
                "cause": c,
                "near_fruit": int(table.fruit_id[j]) if j >= 0 else None,
            }
            for e, (c, j) in sorted(extra.items())
        ],
        "wrong_tree_fruit": [
            {
                "estimate": e,
                "fruit": int(table.fruit_id[r]),
                "tree": int(table.tree_id[r]),
                "counted_on": int(est_tree[e]),
            }
            for e, r in wrong
        ],
    }
    return summary, errors, match


def score_flight(
    est_xyz: np.ndarray,
    est_tree: np.ndarray,
    frames: list[FruitTruth],
    table: FruitTable,
    max_depth_m: float | dict[str, float],
    odometry_est: list[Odometry] | None = None,
    odometry_true: list[Odometry] | None = None,
    trace: PipelineTrace | None = None,
    tree_ids: list[int] | None = None,
    rule: LevelRule | None = None,
    gate_radii: float = 2.0,
) -> dict:
    """The fair score of one flight's count, JSON-ready.

    `est_xyz`, `est_tree`: the counted fruit and their trees (-1: none). `frames`: the renderer's
    FruitTruth of every RGB frame. `max_depth_m`: the cameras' depth of view (`depth_of_view(mission)`).
    With both odometries the estimates are also scored after the trajectory alignment (else the aligned
    score equals the world one). With `trace` each missed must fruit names the stage that lost it.
    `tree_ids`: the mission's trees (those with no fruit count too).
    """
    rule = rule or LevelRule()
    est_xyz = np.asarray(est_xyz, dtype=np.float64).reshape(-1, 3)
    est_tree = np.asarray(est_tree, dtype=np.int64).reshape(-1)
    if len(est_tree) != len(est_xyz):
        raise ValueError(f"score: {len(est_xyz)} estimates but {len(est_tree)} tree labels")
    if (
        trace is not None
        and len(trace.landmark_estimate)
        and int(np.max(trace.landmark_estimate)) >= len(est_xyz)
    ):
        raise ValueError("score: the trace's landmarks point past the estimates it was given")
    level = fruit_levels(frames, table, max_depth_m, rule)

    alignment, pairs = YawAlignment(), 0
    if odometry_est and odometry_true:
        src, dst = paired_positions(odometry_est, odometry_true)
        pairs = len(src)
        if pairs:
            alignment = fit_yaw_alignment(src, dst)
    world, world_errors, _ = _frame_score(est_xyz, est_tree, table, level, frames, trace, gate_radii)
    world["errors"] = {k: world_errors[k] for k in ("missed_must", "unmatched_estimates", "wrong_tree")}
    aligned_xyz = alignment.apply(est_xyz)
    aligned, errors, match = _frame_score(aligned_xyz, est_tree, table, level, frames, trace, gate_radii)
    if pairs:
        moved = alignment.apply(src) - dst
        world["ate_rmse_m"] = float(np.sqrt(np.mean(np.sum((src - dst) ** 2, axis=1))))
        aligned["ate_rmse_m"] = float(np.sqrt(np.mean(np.sum(moved**2, axis=1))))
    aligned["yaw_deg"] = float(np.degrees(alignment.yaw_rad))
    aligned["translation_m"] = [float(v) for v in alignment.translation_m]
    aligned["trajectory_pairs"] = int(pairs)

    on_tree = table.tree_id >= 0
    trees = sorted({int(t) for t in table.tree_id[on_tree]} | {int(t) for t in (tree_ids or [])})
    per_tree = []
    ours = match >= 0
    true_tree = np.where(ours, table.tree_id[np.maximum(match, 0)], -2) if len(table.tree_id) else match
    for t in trees:
        fruit = table.tree_id == t
        n_must, n_either = int(np.sum(fruit & (level == MUST))), int(np.sum(fruit & (level == EITHER_WAY)))
        count = int(np.sum(est_tree == t))
        per_tree.append(
            {
                "tree": t,
                "count": count,
                "must": n_must,
                "either_way": n_either,
                "fruit_on_tree": int(np.sum(fruit)),
                "in_band": n_must <= count <= n_must + n_either,
                "from_other_trees": int(np.sum(ours & (est_tree == t) & (true_tree != t))),
                "to_other_trees": int(np.sum(ours & (est_tree != t) & (true_tree == t))),
            }
        )
    must, either = int(np.sum(level == MUST)), int(np.sum(level == EITHER_WAY))
    return {
        "count": int(len(est_xyz)),
        "must": must,
        "either_way": either,
        "fruit_on_trees": int(np.sum(on_tree)),
        "in_band": must <= len(est_xyz) <= must + either,
        "unassigned": int(np.sum(est_tree < 0)),
        "world": world,
        "aligned": aligned,
        "trees": len(trees),
        "trees_in_band": int(sum(p["in_band"] for p in per_tree)),
        "errors": errors,
        "per_tree": per_tree,
        "rule": {
            **asdict(rule),
            "gate_radii": float(gate_radii),
            "max_depth_m": dict(max_depth_m) if isinstance(max_depth_m, dict) else float(max_depth_m),
        },
    }


# ------------------------------------------------------------------------------------------ older score


def visible_truth(frame_fruit_ids: list[np.ndarray], min_frames: int = 3) -> np.ndarray:
    """Fruit ids labelled visible in at least `min_frames` frames (each frame counted once per fruit)."""
    if not frame_fruit_ids:
        return np.zeros(0, np.int64)
    ids = np.concatenate([np.unique(np.asarray(f, dtype=np.int64)) for f in frame_fruit_ids])
    u, c = np.unique(ids, return_counts=True)
    return u[c >= min_frames]


def score(
    est_xyz: np.ndarray,
    est_tree: np.ndarray,
    table: FruitTable,
    truth_ids: np.ndarray,
    gate_radii: float = 2.0,
) -> dict:
    """The single-threshold score: `truth_ids` (e.g. `visible_truth`) are the fruit that must be found."""
    est_xyz = np.asarray(est_xyz, dtype=np.float64).reshape(-1, 3)
    est_tree = np.asarray(est_tree).reshape(-1)
    pos = {int(i): k for k, i in enumerate(table.fruit_id)}
    rows = np.array([pos[int(i)] for i in truth_ids if int(i) in pos], dtype=np.int64)
    gt_xyz, gt_r, gt_tree = table.center_m[rows], table.radius_m[rows], table.tree_id[rows]
    n_est, n_gt = len(est_xyz), len(rows)
    pairs = _gated_assignment(est_xyz, gt_xyz, gate_radii * gt_r)
    tp = len(pairs)
    tree_ok = sum(1 for i, j in pairs if est_tree[i] == gt_tree[j])
    per_tree_truth: dict[str, int] = {}
    for t in gt_tree:
        per_tree_truth[str(int(t))] = per_tree_truth.get(str(int(t)), 0) + 1
    dist = [float(np.linalg.norm(est_xyz[i] - gt_xyz[j])) for i, j in pairs]
    return {
        "ground_truth": int(n_gt),
        "ground_truth_per_tree": per_tree_truth,
        "error_pct": float(100.0 * (n_est - n_gt) / n_gt) if n_gt else None,
        "matched": tp,
        "precision": float(tp / n_est) if n_est else (1.0 if n_gt == 0 else 0.0),
        "recall": float(tp / n_gt) if n_gt else 1.0,
        "tree_accuracy": float(tree_ok / tp) if tp else None,
        "position_error_m_median": float(np.median(dist)) if dist else None,
        "gate_radii": float(gate_radii),
    }
