"""The known-pose triangulation on OpenCV and scipy (the vehicle's, without pycolmap), against known
answers, against cv2.triangulatePoints, and against the pycolmap path on the same scenes."""

from __future__ import annotations

import importlib.util
from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_reconstruction import INTR, R_SIDE, scene

from actors.messages import CameraIntrinsics
from actors.reconstruction.known_poses_cv import CvViews, PointModel, RansacOptions, dlt, ransac_triangulate
from actors.reconstruction.triangulate import (
    FrameObservations,
    TriangulationConfig,
    resolve_backend,
    triangulate_known_poses,
)

HAVE_PYCOLMAP = importlib.util.find_spec("pycolmap") is not None
CV = TriangulationConfig(backend="opencv")


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (4, 4) of an OpenCV camera at `centre` looking at `target`, world z up."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    r = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the world
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, -r @ centre
    return m


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    st.floats(0.3, 1.5),
)
def test_two_view_dlt_matches_cv2_triangulate_points(offset, target_jitter, baseline):
    """Noise-free: both give the true point. With noise (0.5 px): within 1 mm of each other (both
    minimise the algebraic error; OpenCV does not normalise the rows)."""
    point = np.array([0.0, 3.0, 1.2]) + offset
    poses = [look_at(np.array([x, 0.0, 1.2]), point + target_jitter) for x in (0.0, baseline)]
    xy = np.array([(p[:3, :3] @ point + p[:3, 3])[:2] / (p[:3, :3] @ point + p[:3, 3])[2] for p in poses])
    p34 = np.array([p[:3] for p in poses])
    np.testing.assert_allclose(dlt(p34, xy), point, atol=1e-7)
    noisy = xy + np.random.default_rng(0).normal(0, 0.5 / INTR.fx, xy.shape)
    h = cv2.triangulatePoints(p34[0], p34[1], noisy[0][:, None], noisy[1][:, None])[:, 0]
    assert np.linalg.norm(dlt(p34, noisy) - h[:3] / h[3]) < 1e-3


def test_known_answer_points_are_recovered_through_distortion():
    """Points seen by a distorting camera from a 2 m pass, 0.3 px noise: within 1 cm of the truth."""
    intr = CameraIntrinsics(640, 480, 400.0, 400.0, 319.5, 239.5, (-0.2, 0.05, 0.001, -0.001, 0.01))
    rng = np.random.default_rng(3)
    pts = rng.uniform([-0.8, 2.5, 0.6], [0.8, 3.5, 1.8], (12, 3))
    frames = []
    for k in range(15):
        cw = look_at(np.array([-1.0 + 0.14 * k, 0.0, 1.2]), np.array([-1.0 + 0.14 * k, 3.0, 1.2]))
        pc = pts @ cw[:3, :3].T + cw[:3, 3]
        k_mat, dist = intrinsic_matrix(intr), np.array(intr.distortion)
        uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), k_mat, dist)
        uv = uv.reshape(-1, 2) + rng.normal(0, 0.3, (len(pts), 2))
        frames.append(FrameObservations(f"f{k}", "cam", cw, tuple(("cam", i) for i in range(len(pts))), uv,
                                        np.full(len(pts), 20.0)))  # fmt: skip
    # two of the random points lie 5 cm apart, which the fragment join would rightly take for one fruit
    lm = triangulate_known_poses(frames, {"cam": intr}, replace(CV, depth_prior=False, merge_fragments=False))
    assert len(lm) == 12 and lm.stats["backend"] == "opencv"
    for x, key in zip(lm.xyz, lm.keys):
        assert np.linalg.norm(x - pts[key[1]]) < 0.01
    assert lm.reproj_error_px.max() < 1.0 and (lm.n_obs == 15).all()


def intrinsic_matrix(intr: CameraIntrinsics) -> np.ndarray:
    return np.array([[intr.fx, 0, intr.cx + 0.5], [0, intr.fy, intr.cy + 0.5], [0, 0, 1.0]])


def test_ransac_drops_an_outlier_observation():
    """One box of a track lies 40 px off (a switch to a neighbour for a frame): it is not an inlier,
    and the point is where the other 19 put it."""
    point = np.array([[0.2, 3.5, 1.1]])
    frames = scene(point, noise_px=0.2)
    bad = 7
    uv = frames[bad].uv.copy()
    uv[0] += [40.0, 0.0]
    frames[bad] = replace(frames[bad], uv=uv)
    views = CvViews(frames, {"cam": INTR})
    obs = [(k + 1, 0) for k in range(len(frames))]
    xyz, inliers = ransac_triangulate(views, obs, RansacOptions(np.radians(2.0), np.radians(1.0)))
    assert (bad + 1, 0) not in inliers and len(inliers) == len(obs) - 1
    assert np.linalg.norm(xyz - point[0]) < 0.02


_SCENES = {
    "points": lambda: scene(np.random.default_rng(1).uniform([-1, 3, 0.5], [1, 4.5, 2], (15, 3))),
    "broken track": lambda: scene(
        np.array([[0.0, 3.5, 1.0], [0.1, 3.5, 1.0], [0.6, 4.0, 1.5]]), key_of=lambda i, k: i + 100 * (k >= 10)
    ),
    "fruit-sized boxes": lambda: scene(
        np.random.default_rng(4).uniform([-1, 2.5, 0.5], [1, 4, 2], (20, 3)), radius_m=0.04, wobble=0.1
    ),
    "two frames (depth prior)": lambda: scene(
        np.random.default_rng(5).uniform([-0.5, 3, 0.8], [0.5, 4, 1.6], (8, 3)), n_frames=2, radius_m=0.04
    ),
}


@pytest.mark.skipif(not HAVE_PYCOLMAP, reason="compares with the pycolmap path")
@pytest.mark.parametrize("name", list(_SCENES))
def test_the_backends_agree_on_known_scenes(name):
    frames = _SCENES[name]()
    cfg = TriangulationConfig(fruit_radius_m=0.04)
    a = triangulate_known_poses(frames, {"cam": INTR}, replace(cfg, backend="pycolmap"))
    b = triangulate_known_poses(frames, {"cam": INTR}, replace(cfg, backend="opencv"))
    assert a.stats["backend"] == "pycolmap" and b.stats["backend"] == "opencv"
    assert len(a) == len(b) and a.keys == b.keys and a.merged_keys == b.merged_keys
    np.testing.assert_allclose(a.xyz, b.xyz, atol=2e-3)
    np.testing.assert_array_equal(a.n_obs, b.n_obs)
    for sa, sb in zip(a.seen_share, b.seen_share):
        np.testing.assert_allclose(sa, sb, rtol=1e-2)


@pytest.mark.skipif(not HAVE_PYCOLMAP, reason="reads the model back with pycolmap")
def test_the_opencv_model_is_a_colmap_model(tmp_path):
    import pycolmap

    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, 3, 0.5], [1, 4.5, 2], (15, 3))
    lm = triangulate_known_poses(scene(pts), {"cam": INTR}, CV)
    model = lm.reconstruction
    assert isinstance(model, PointModel) and model.num_reg_images() == 20 and model.num_points3D() == 15
    centres = np.array([im.projection_center() for im in model.images.values()])
    np.testing.assert_allclose(centres[:, 0], -1.0 + 0.1 * np.arange(20), atol=1e-12)
    model.point3D(model.point3D_ids()[0]).color = np.array([255, 0, 0], np.uint8)
    model.write(tmp_path / "model")
    model.export_PLY(tmp_path / "points.ply")
    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    assert rec.num_reg_images() == 20 and rec.num_points3D() == 15
    got = np.array([rec.point3D(pid).xyz for pid in sorted(rec.point3D_ids())])
    np.testing.assert_allclose(got, lm.xyz, atol=1e-9)
    first = rec.image(1)
    np.testing.assert_allclose(first.cam_from_world().matrix(), model.images[1].cam_from_world, atol=1e-9)
    assert rec.point3D(model.point3D_ids()[0]).color.tolist() == [255, 0, 0]
    ply = (tmp_path / "points.ply").read_text().splitlines()
    assert ply[0] == "ply" and "element vertex 15" in ply and len(ply) == 15 + ply.index("end_header") + 1


def test_backend_config_is_checked():
    with pytest.raises(ValueError, match="backend must be one of auto, pycolmap, opencv"):
        TriangulationConfig(backend="colmap")
    with pytest.raises(ValueError, match="refine_poses needs backend 'pycolmap'"):
        triangulate_known_poses(
            scene(np.array([[0.0, 3.5, 1.0]])), {"cam": INTR}, replace(CV, refine_poses=True)
        )
    assert resolve_backend("auto") == ("pycolmap" if HAVE_PYCOLMAP else "opencv")
    assert resolve_backend("opencv") == "opencv"


def test_side_camera_rotation_is_the_scene_helpers():
    """look_at agrees with the scene helper's side camera (x along +x, looking along +y)."""
    np.testing.assert_allclose(look_at(np.zeros(3), np.array([0.0, 1.0, 0.0]))[:3, :3], R_SIDE.T, atol=1e-12)
