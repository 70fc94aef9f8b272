"""The fair count scorer on hand-made truth: levels, must-first matching, the band, alignment, causes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from actors.messages import Detections, FruitTruth, Odometry, Tracks
from actors.reconstruction.align import YawAlignment, ate_aligned_rmse_m, fit_yaw_alignment, paired_positions
from actors.reconstruction.score import (
    EITHER_WAY,
    MUST,
    NEVER,
    FruitTable,
    PipelineTrace,
    fruit_levels,
    match_levels,
    score_flight,
)

R = 0.04


def table_of(centres, trees=None) -> FruitTable:
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    k = len(c)
    return FruitTable(
        np.arange(k, dtype=np.int64) + 100,
        c,
        np.full(k, R),
        np.zeros(k, np.int64) if trees is None else np.asarray(trees, np.int64),
    )


def frame(stamp, seen: dict[int, tuple[float, float, float]], camera="c", boxes=None) -> FruitTruth:
    """One frame's truth from {fruit id: (share, disc px, range m)}; the >= 25% ids get `boxes`."""
    ids = np.array(sorted(seen), dtype=np.int64)
    vals = np.array([seen[i] for i in ids], dtype=np.float64).reshape(-1, 3)
    big = ids[vals[:, 0] >= 0.25] if len(ids) else ids
    b = np.zeros((len(big), 4)) if boxes is None else np.array([boxes[int(i)] for i in big], float)
    return FruitTruth(stamp, camera, big, b.reshape(-1, 4), ids, vals[:, 0], vals[:, 1], vals[:, 2])


# ------------------------------------------------------------------------------------------ levels


def test_levels_of_hand_made_sequences():
    table = table_of(np.arange(8)[:, None] * [1.0, 0, 0])
    g, thin, far = (0.6, 10.0, 2.0), (0.09, 9, 2), (0.5, 8, 5)  # far: exactly at every must limit
    seq = [
        {100: g, 101: g, 102: g, 103: (0.12, 9, 2), 104: thin, 105: far, 106: (0.3, 9, 2)},
        {100: g, 101: (0.6, 7.9, 2), 102: (0.6, 10, 5.01), 103: (0.1, 9, 2), 104: thin, 105: far},
        {100: g, 101: g, 102: g, 104: thin, 105: far, 107: (0.49, 30, 1)},
        {104: thin, 107: (0.49, 30, 1)},
    ]
    level = fruit_levels([frame(k, s) for k, s in enumerate(seq)], table, max_depth_m=5.0)
    assert list(level) == [
        MUST,  # >= 50%, >= 8 px, in range, in 3 frames
        EITHER_WAY,  # one of its 3 frames 7.9 px across
        EITHER_WAY,  # one of its 3 frames beyond the depth of view
        EITHER_WAY,  # 12% and 10%: a tenth in 2 frames
        NEVER,  # 9% in 4 frames
        MUST,  # exactly at every limit
        NEVER,  # 30% once
        EITHER_WAY,  # 49% twice
    ]


def test_depth_of_view_per_camera_and_frames_counted_per_camera():
    table = table_of([[0, 0, 0]])
    good = {100: (0.9, 12.0, 4.0)}
    frames = [frame(1, good, "left"), frame(1, good, "right"), frame(2, good, "left")]
    assert fruit_levels(frames, table, {"left": 5.0, "right": 5.0})[0] == MUST
    assert fruit_levels(frames, table, {"left": 5.0, "right": 3.0})[0] == EITHER_WAY
    with pytest.raises(ValueError, match="'right'"):
        fruit_levels(frames, table, {"left": 5.0})


def test_truth_without_visible_shares_is_refused_by_name():
    old = FruitTruth(1, "c", np.array([100]), np.zeros((1, 4)))
    with pytest.raises(ValueError, match="visible_share"):
        fruit_levels([old], table_of([[0, 0, 0]]), 5.0)


# ------------------------------------------------------------------------------------------ matching


def test_must_fruit_are_matched_first():
    # One estimate between a must fruit and an either-way one, nearer the either-way one: matching all
    # fruit at once (least distance) would give it to the either-way fruit and leave the must one missed.
    table = table_of([[0, 0, 0], [0.05, 0, 0]])
    level = np.array([MUST, EITHER_WAY])
    est = np.array([[0.045, 0, 0]])
    assert list(match_levels(est, table, level)) == [0]
    everything = match_levels(est, table, np.array([MUST, MUST]))
    assert list(everything) == [1]  # the all-at-once answer differs
    # and the either-way fruit takes the estimate left over
    est2 = np.array([[0.045, 0, 0], [0.06, 0.01, 0]])
    assert list(match_levels(est2, table, level)) == [0, 1]


def test_gate_is_two_fruit_radii():
    table = table_of([[0, 0, 0]])
    level = np.array([MUST])
    assert list(match_levels(np.array([[2 * R - 1e-9, 0, 0]]), table, level)) == [0]
    assert list(match_levels(np.array([[2 * R + 1e-9, 0, 0]]), table, level)) == [-1]


def _levels_frames(levels: dict[int, int]) -> list[FruitTruth]:
    """Frames giving each fruit id the level asked for."""
    must, either = (0.8, 12.0, 2.0), (0.2, 12.0, 2.0)
    seen = [{i: must if lv == MUST else either for i, lv in levels.items() if lv != NEVER} for _ in range(3)]
    return [frame(k, s) for k, s in enumerate(seen)]


def test_band_per_tree_and_in_total():
    # tree 0: 3 must + 2 either-way, counted 4 (in band); tree 1: 2 must, counted 3 (one too many);
    # tree 2: a never fruit only, counted 0 (in band)
    xs = np.arange(8) * 1.0
    trees = [0, 0, 0, 0, 0, 1, 1, 2]
    table = table_of(np.c_[xs, np.zeros(8), np.zeros(8)], trees)
    lv = {100: MUST, 101: MUST, 102: MUST, 103: EITHER_WAY, 104: EITHER_WAY, 105: MUST, 106: MUST, 107: NEVER}
    est = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [5, 0, 0], [6, 0, 0], [6.3, 0, 0]], float)
    est_tree = np.array([0, 0, 0, 0, 1, 1, 1])
    s = score_flight(est, est_tree, _levels_frames(lv), table, 5.0, tree_ids=[0, 1, 2, 3])
    assert (s["count"], s["must"], s["either_way"], s["fruit_on_trees"]) == (7, 5, 2, 8)
    assert s["in_band"] is True
    rows = {p["tree"]: p for p in s["per_tree"]}
    assert (rows[0]["count"], rows[0]["must"], rows[0]["either_way"], rows[0]["in_band"]) == (4, 3, 2, True)
    assert (rows[1]["count"], rows[1]["must"], rows[1]["in_band"]) == (3, 2, False)
    assert (rows[2]["fruit_on_tree"], rows[2]["in_band"]) == (1, True)
    assert rows[3]["fruit_on_tree"] == 0 and rows[3]["in_band"]  # a mission tree with no fruit
    assert s["trees"] == 4 and s["trees_in_band"] == 3
    assert s["world"]["precision"] == pytest.approx(6 / 7) and s["world"]["recall"] == 1.0
    assert s["errors"]["unmatched_estimates"]["nothing_near"] == 1


# ------------------------------------------------------------------------------------------ alignment


def _rotz(yaw):
    return YawAlignment(yaw, np.zeros(3)).rotation


def _trajectory(n=200, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 60, n)
    return np.c_[0.5 * t, 3 * np.sin(t / 9), 1.5 + 0.2 * np.cos(t / 4)] + rng.normal(0, 0.02, (n, 3))


def test_alignment_recovers_a_known_yaw_and_offset():
    true = _trajectory()
    yaw, offset = 0.137, np.array([0.4, -0.25, 0.08])
    est = (true - offset) @ _rotz(yaw)  # true = R est + offset
    got = fit_yaw_alignment(est, true)
    assert got.yaw_rad == pytest.approx(yaw, abs=1e-6)
    np.testing.assert_allclose(got.translation_m, offset, atol=1e-6)
    assert ate_aligned_rmse_m(est, true) == pytest.approx(0.0, abs=1e-6)


def test_alignment_is_the_least_squares_yaw_of_a_brute_force_search():
    rng = np.random.default_rng(4)
    true = _trajectory(seed=1)
    est = (true - [1.0, 0.3, -0.1]) @ _rotz(-0.4) + rng.normal(0, 0.15, true.shape)

    def cost(yaw):  # for a fixed yaw the best translation is the difference of the means
        moved = est @ _rotz(yaw).T
        return float(np.sum((moved - moved.mean(0) - (true - true.mean(0))) ** 2))

    grid = np.linspace(-np.pi, np.pi, 20001)
    best = grid[np.argmin([cost(y) for y in grid])]
    step = grid[1] - grid[0]
    bounds = (best - step, best + step)
    fine = minimize_scalar(cost, bounds=bounds, method="bounded", options={"xatol": 1e-10})
    got = fit_yaw_alignment(est, true)
    assert got.yaw_rad == pytest.approx(fine.x, abs=1e-6)
    moved = got.apply(est)
    np.testing.assert_allclose(moved.mean(0), true.mean(0), atol=1e-9)


finite = st.floats(-5, 5, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(yaw=st.floats(-3.1, 3.1), dx=finite, dy=finite, dz=finite, seed=st.integers(0, 1000))
def test_moving_the_estimate_rigidly_about_z_changes_nothing_after_alignment(yaw, dx, dy, dz, seed):
    rng = np.random.default_rng(seed)
    true = _trajectory(60, seed)
    est = true + rng.normal(0, 0.1, true.shape)
    g = YawAlignment(yaw, np.array([dx, dy, dz]))
    assert ate_aligned_rmse_m(g.apply(est), true) == pytest.approx(ate_aligned_rmse_m(est, true), abs=1e-9)
    a, b = fit_yaw_alignment(est, true), fit_yaw_alignment(g.apply(est), true)
    np.testing.assert_allclose(b.apply(g.apply(est)), a.apply(est), atol=1e-8)


def _odom(stamps, xyz):
    q = np.array([1.0, 0, 0, 0])
    return [Odometry(int(s), np.asarray(p, float), q, np.zeros(3), np.zeros(3)) for s, p in zip(stamps, xyz)]


def test_paired_positions_interpolate_the_truth_at_the_estimate_stamps():
    truth = _odom([0, 10, 20], [[0, 0, 0], [1, 2, 0], [3, 2, 4]])
    est = _odom([-5, 5, 15, 20, 25], np.zeros((5, 3)))
    src, dst = paired_positions(est, truth)
    assert len(src) == 3  # -5 and 25 lie outside the truth
    np.testing.assert_allclose(dst, [[0.5, 1, 0], [2, 2, 2], [3, 2, 4]])


@settings(max_examples=25, deadline=None)
@given(yaw=st.floats(-3.1, 3.1), dx=finite, dy=finite, seed=st.integers(0, 100))
def test_aligned_score_does_not_see_a_drifted_frame(yaw, dx, dy, seed):
    # a map and a trajectory that both moved by one yaw + offset (odometry drift) score as unmoved
    rng = np.random.default_rng(seed)
    centres = np.c_[rng.uniform(0, 6, 30), rng.uniform(-1, 1, 30), rng.uniform(0.5, 2.5, 30)]
    table = table_of(centres)
    frames = _levels_frames({100 + k: MUST if k % 3 else EITHER_WAY for k in range(30)})
    est = centres[:25] + rng.normal(0, 0.01, (25, 3))
    true_xyz = np.c_[np.linspace(0, 6, 50), np.full(50, -1.5), np.full(50, 1.5)]
    stamps = np.arange(50) * 10
    g = YawAlignment(yaw, np.array([dx, dy, 0.0]))
    odom_t = _odom(stamps, true_xyz)
    odom_drifted = _odom(stamps, g.apply(true_xyz))
    moved = score_flight(g.apply(est), np.zeros(25), frames, table, 5.0, odom_drifted, odom_t)
    still = score_flight(est, np.zeros(25), frames, table, 5.0, _odom(stamps, true_xyz), odom_t)
    for key in ("precision", "recall", "matched_must"):
        assert moved["aligned"][key] == still["aligned"][key] == still["world"][key]
    assert moved["aligned"]["ate_rmse_m"] == pytest.approx(0.0, abs=1e-6)


# ------------------------------------------------------------------------------------------ causes


def test_every_error_names_its_cause_on_a_hand_made_trace():
    #        A     B     C     D     E     F     G      H     N
    xs = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 5.1, 7.0, 8.0]
    trees = [0, 0, 0, 0, 0, 1, 1, 1, 1]
    table = table_of(np.c_[xs, np.zeros(9), np.zeros(9)], trees)
    ids = {name: 100 + k for k, name in enumerate("ABCDEFGHN")}
    box = {ids[n]: [20.0 * k, 10.0, 20.0 * k + 10, 20.0] for k, n in enumerate("ABCDEFGHN")}
    musts = "ABCDEFGH"  # N is never seen
    frames, dets, tracks = [], {}, {}
    track_of = {"A": 1, "D": 4, "E": 5, "F": 6, "G": 7, "H": 8}  # C is detected but never tracked
    for k in range(6):
        frames.append(frame(k, {ids[n]: (0.8, 12.0, 2.0) for n in musts}, boxes=box))
        detected = [n for n in musts if n != "B" or k < 2]  # B: detected in 2 frames only
        b = np.array([box[ids[n]] for n in detected], np.float32)
        b[:, :2] += 1.0  # a detection a pixel off the truth box still stands for it
        dets[("c", k)] = Detections(k, "c", b, np.full(len(b), 0.9, np.float32), np.zeros(len(b), np.int32))
        tk = sorted(track_of.items(), key=lambda x: x[1])
        tracks[("c", k)] = Tracks(
            k,
            "c",
            np.array([t for _, t in tk], np.int64),
            np.array([box[ids[n]] for n, _ in tk], np.float32),
            np.full(len(tk), 0.9, np.float32),
        )
    # landmarks: A -> estimate 0; D none; E's landmark rejected; F and G both in estimate 1 (at G);
    # H -> estimate 2, placed 30 cm off
    trace = PipelineTrace(
        dets,
        tracks,
        [[("c", 1)], [("c", 5)], [("c", 6)], [("c", 7)], [("c", 8)]],
        np.array([0, -1, 1, 1, 2]),
    )
    est = np.array(
        [
            [0.0, 0, 0],  # A, but given to tree 1
            [5.1, 0, 0],  # G (and F merged into it)
            [7.0, 0.3, 0],  # H misplaced: nothing near
            [0.0, 0.1, 0],  # 2.5 radii from A: a duplicate
            [8.0, 0.0, 0],  # on N, which no frame shows well enough
        ]
    )
    s = score_flight(est, np.array([1, 1, 1, 0, 1]), frames, table, 5.0, trace=trace, tree_ids=[0, 1])
    assert (s["must"], s["count"]) == (8, 5)
    assert s["world"]["precision"] == pytest.approx(2 / 5) and s["world"]["recall"] == pytest.approx(2 / 8)
    causes = {m["fruit"]: m["cause"] for m in s["errors"]["missed"]}
    assert causes == {
        ids["B"]: "not_detected",
        ids["C"]: "not_tracked",
        ids["D"]: "not_triangulated",
        ids["E"]: "rejected",
        ids["F"]: "merged",
        ids["H"]: "misplaced",
    }
    extra = {e["estimate"]: (e["cause"], e["near_fruit"]) for e in s["errors"]["extra"]}
    assert extra == {2: ("nothing_near", None), 3: ("duplicate", ids["A"]), 4: ("below_either_way", ids["N"])}
    assert s["errors"]["missed_must"]["merged"] == 1 and s["errors"]["unmatched_estimates"]["duplicate"] == 1
    assert s["errors"]["wrong_tree"] == 1
    assert s["errors"]["wrong_tree_fruit"] == [{"estimate": 0, "fruit": ids["A"], "tree": 0, "counted_on": 1}]
    rows = {p["tree"]: p for p in s["per_tree"]}
    assert rows[1]["from_other_trees"] == 1 and rows[0]["to_other_trees"] == 1


def test_without_a_trace_misses_are_unknown_and_the_result_is_json():
    import json

    table = table_of([[0, 0, 0], [1, 0, 0]])
    s = score_flight(np.zeros((0, 3)), np.zeros(0), _levels_frames({100: MUST, 101: MUST}), table, 5.0)
    assert s["errors"]["missed_must"]["unknown"] == 2 and s["world"]["recall"] == 0.0
    json.dumps(s)


def test_a_drifted_map_misses_in_the_world_frame_and_not_after_alignment():
    centres = np.c_[np.arange(10) * 0.6, np.full(10, 0.5), np.full(10, 1.5)]
    table = table_of(centres)
    frames = _levels_frames({100 + k: MUST for k in range(10)})
    true_xyz = np.c_[np.linspace(0, 6, 40), np.zeros(40), np.full(40, 1.5)]
    drift = YawAlignment(0.05, np.array([0.3, -0.2, 0.0]))  # what VIO might do over a row
    stamps = np.arange(40) * 10
    s = score_flight(
        drift.apply(centres), np.zeros(10), frames, table, 5.0,
        _odom(stamps, drift.apply(true_xyz)), _odom(stamps, true_xyz),
    )  # fmt: skip
    assert s["world"]["recall"] == 0.0 and s["world"]["errors"]["unmatched_estimates"]["nothing_near"] == 10
    assert s["aligned"]["precision"] == 1.0 and s["aligned"]["recall"] == 1.0
    assert s["aligned"]["yaw_deg"] == pytest.approx(-np.degrees(0.05), abs=1e-9)
    assert s["world"]["ate_rmse_m"] > 0.3 and s["aligned"]["ate_rmse_m"] < 1e-9
