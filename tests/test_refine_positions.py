"""The count's correction of the estimator's positions (refine_positions.py) on scenes with a known drift."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.messages import CameraIntrinsics, Odometry
from actors.poses import PoseTrack
from actors.reconstruction.refine_positions import OffsetCurve, PositionRefinementConfig, refine_positions
from actors.reconstruction.triangulate import FrameObservations, Landmarks

INTR = CameraIntrinsics.from_fov(640, 480, 70.0)
# a camera looking along +y (x right, y down in the image): world x -> image x, world -z -> image y
CAM_FROM_BODY_ROT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _drift(t: np.ndarray, size_m: float) -> np.ndarray:
    """A smooth wander of the estimator's position, a few seconds long, as a VIO's."""
    return size_m * np.stack(
        [np.sin(2 * np.pi * t / 3.0), 0.5 * np.cos(2 * np.pi * t / 4.0), np.sin(2 * np.pi * t / 5.0 + 1)], 1
    )


RADIUS_M = 0.035


def _scene(drift_m: float, seed: int = 0, cut_share: float = 0.0):
    """Fruit 1.2-2 m to the side of a 5 m pass at 1 m/s and 15 Hz; the frames posed with the true
    path plus a drift of `drift_m`; the landmarks where the true fruit are, 2 cm off. Boxes are the
    whole fruit's image, except that in `cut_share` of the views a leaf in front hides the half of the
    fruit nearer the camera's axis: the box is half as wide, its centre a quarter of the fruit's image
    further out."""
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-0.5, 5.5, 80), rng.uniform(1.2, 2.0, 80), rng.uniform(0.6, 2.4, 80)])
    t = np.arange(0, 5.0, 1 / 15)
    stamps = (t * 1e9).astype(np.int64) + 10**9
    centres = np.column_stack([t, np.zeros_like(t), np.full_like(t, 1.5)])
    estimated = centres + _drift(t, drift_m)
    frames = []
    for s, c, e in zip(stamps, centres, estimated):
        cam = (CAM_FROM_BODY_ROT @ (pts - c).T).T
        seen = np.flatnonzero(cam[:, 2] > 0.3)
        uv = INTR.matrix() @ (cam[seen] / cam[seen, 2:3]).T
        uv = uv[:2].T + rng.normal(0, 0.2, (len(seen), 2))
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        seen, uv = seen[inside], uv[inside]
        across = 2 * RADIUS_M * INTR.fx / cam[seen, 2]
        wh = np.stack([across, across], 1)
        cut = rng.random(len(seen)) < cut_share
        wh[cut, 0] /= 2
        uv[cut, 0] += np.sign(pts[seen[cut], 0] - c[0]) * across[cut] / 4  # the leaf nearer than the fruit
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3] = CAM_FROM_BODY_ROT
        cam_from_world[:3, 3] = -CAM_FROM_BODY_ROT @ e
        keys = tuple(("cam", int(j)) for j in seen)
        frames.append(
            FrameObservations(
                f"cam/{s}.png", "cam", cam_from_world, keys, uv, wh.mean(1), wh, stamp_ns=int(s)
            )
        )
    views = np.zeros(len(pts), np.int64)
    for f in frames:
        for _, j in f.keys:
            views[j] += 1
    lm = Landmarks(
        xyz=pts + rng.normal(0, 0.02, pts.shape),
        keys=[("cam", j) for j in range(len(pts))],
        n_obs=views,
        reproj_error_px=np.zeros(len(pts)),
        tri_angle_deg=np.full(len(pts), 20.0),
        merged_keys=[[("cam", j)] for j in range(len(pts))],
    )
    return frames, lm, stamps, centres, estimated


def _refined_error(frames, lm, stamps, centres, estimated, used=None, cfg=None):
    cfg = cfg or PositionRefinementConfig()
    curve = OffsetCurve.zero(int(stamps[0]), int(stamps[-1]), cfg.knot_s)
    used = np.ones(len(lm), bool) if used is None else used
    curve, fit = refine_positions(frames, lm, used, {"cam": INTR}, curve, cfg, RADIUS_M)
    err = estimated + curve.at(stamps) - centres
    return err - err.mean(0), fit  # a shift of the whole path and map together is no error of the fit


def test_a_drifting_path_is_straightened_by_the_fruit_it_saw():
    frames, lm, stamps, centres, estimated = _scene(0.03)
    drift = estimated - centres
    drift -= drift.mean(0)
    err, fit = _refined_error(frames, lm, stamps, centres, estimated)
    assert fit["fitted"] and fit["median_px_after"] < fit["median_px_before"]
    rms_before, rms_after = np.sqrt((drift**2).sum(1).mean()), np.sqrt((err**2).sum(1).mean())
    assert rms_after < 0.25 * rms_before, (rms_before, rms_after)


def test_a_true_path_stays_where_it_is():
    frames, lm, stamps, centres, estimated = _scene(0.0)
    err, fit = _refined_error(frames, lm, stamps, centres, estimated)
    assert fit["fitted"]
    assert np.abs(err).max() < 0.004


def test_views_of_part_of_a_fruit_do_not_bend_a_true_path():
    frames, lm, stamps, centres, estimated = _scene(0.0, cut_share=0.6)
    err, _ = _refined_error(frames, lm, stamps, centres, estimated)
    assert np.abs(err).max() < 0.004
    # the same views, cut ones and all, bend it twice as far: the test sees what the filter keeps out
    every = PositionRefinementConfig(min_whole_share=0.1)
    bent, _ = _refined_error(frames, lm, stamps, centres, estimated, cfg=every)
    assert np.abs(bent).max() > 2 * np.abs(err).max()


def test_without_landmarks_to_use_the_path_is_left_alone():
    frames, lm, stamps, centres, estimated = _scene(0.03)
    err, fit = _refined_error(frames, lm, stamps, centres, estimated, used=np.zeros(len(lm), bool))
    assert not fit["fitted"]
    drift = estimated - centres
    np.testing.assert_allclose(err, drift - drift.mean(0))


@settings(max_examples=50, deadline=None)
@given(
    knots=st.lists(st.floats(-1, 1), min_size=2, max_size=12),
    knot_s=st.floats(0.05, 2.0),
    at_s=st.lists(st.floats(-5, 30), min_size=1, max_size=20),
)
def test_offset_curve_is_linear_between_knots_and_held_at_the_ends(knots, knot_s, at_s):
    t0 = 10**9
    curve = OffsetCurve(t0, knot_s, np.repeat(np.asarray(knots)[:, None], 3, axis=1))
    stamps = (t0 + np.asarray(at_s) * 1e9).astype(np.int64)
    want = np.interp((stamps - t0) / 1e9, knot_s * np.arange(len(knots)), knots)
    np.testing.assert_allclose(curve.at(stamps)[:, 0], want, atol=1e-9)


def test_a_shifted_pose_track_moves_positions_only():
    odo = [
        Odometry(
            int(k * 1e8),
            np.array([k, 0.0, 1.0]),
            np.array([np.cos(k / 4), 0, 0, np.sin(k / 4)]),
            np.zeros(3),
            np.zeros(3),
        )
        for k in range(5)
    ]
    track = PoseTrack(odo)
    shift = np.arange(15, dtype=float).reshape(5, 3) / 100
    moved = track.shifted(shift)
    for s in (0, 50_000_000, 250_000_000, 400_000_000):
        a, b = track.world_from_body(s), moved.world_from_body(s)
        np.testing.assert_allclose(a[:3, :3], b[:3, :3])
        want = a[:3, 3] + [np.interp(s, track.t, shift[:, i]) for i in range(3)]
        np.testing.assert_allclose(b[:3, 3], want, atol=1e-12)


@pytest.mark.parametrize(
    "field,value", [("knot_s", 0.0), ("step_sigma_m", float("nan")), ("offset_sigma_m", -1.0), ("rounds", -1)]
)
def test_a_bad_config_names_its_field(field, value):
    with pytest.raises(ValueError, match=field):
        PositionRefinementConfig(**{field: value})
