"""Fruit tracks to 3-D landmarks: known poses (pycolmap, or OpenCV and scipy), or COLMAP's incremental
mapping without.

Each frame is an image whose keypoints are the centres of the fruit boxes tracked in it; a fruit track
(one camera's track id) is a feature track across frames. With poses from the odometry, each track is
triangulated by a RANSAC multi-view triangulation, then bundle adjustment refines the points with
poses and intrinsics held (or the poses refined too, pycolmap only). The two known-pose backends share
every step but those two: pycolmap's own, or known_poses_cv.py's (which runs where pycolmap has no
wheel, as on the vehicle). Without poses, matches between frames that share track ids go into a COLMAP
database and incremental mapping recovers poses and points (up to an unknown scale).

Pixel conventions: boxes are continuous pixel coordinates (pixel column i spans [i, i+1)), as COLMAP
uses; `CameraIntrinsics` follows OpenCV (pixel centres at integers), so COLMAP's principal point is
(cx + 0.5, cy + 0.5).
"""

from __future__ import annotations

import importlib.util
import itertools
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from actors.messages import CameraIntrinsics
from actors.reconstruction.known_poses_cv import (
    CvViews,
    Obs,
    PointModel,
    RansacOptions,
    colmap_camera_params,
    ransac_triangulate,
    refine_point,
)

BACKENDS = ("auto", "pycolmap", "opencv")


@dataclass(frozen=True)
class TriangulationConfig:
    min_observations: int = 3  # frames a track needs before it becomes a landmark
    ransac_max_error_deg: float = 2.0  # angular inlier threshold of the multi-view triangulation
    min_tri_angle_deg: float = 1.0  # rays must meet at this angle, else the depth is unknown
    max_reproj_error_px: float = 4.0  # after bundle adjustment (with poses: or the fit tolerance below)
    bundle_adjust: bool = True
    refine_poses: bool = False  # False: poses held at the odometry
    max_range_m: float = 20.0  # landmarks further than this from every camera that saw them are dropped
    merge_fragments: bool = True  # join landmarks that one point explains (broken tracks of one fruit)
    merge_search_m: float = 0.5  # only landmarks this close are tried
    merge_min_px: float = 2.0  # reprojection tolerance of a join: at least this,
    merge_radius_share: float = 0.7  # or this share of the fruit's radius in the image at the point's depth
    merge_fit_share: float = 0.9  # of the observations
    seed: int = 0  # RANSAC seed, for repeatable counts
    # monocular depth prior from the box size, for tracks whose rays meet at a small angle
    depth_prior: bool = True
    fruit_radius_m: float = 0.04  # the species' nominal radius (mission / species config)
    fruit_radius_cv: float = 0.08  # its spread (coefficient of variation)
    prior_below_deg: float = 10.0  # tracks whose rays meet under this angle get the prior
    calibrate_above_deg: float = 20.0  # tracks above this calibrate box size against depth
    # Frames a track needs for the prior to place it. Short tracks placed by the prior are the least
    # sure (rendered acceptance flights: with ideal boxes 3 of 5 three-frame ones landed 9-15 cm off; with
    # the detector's, a 3-frame false positive 64 cm off), but 4 loses fruit seen in 3 frames only
    # (ideal boxes at 256 x 192, row of 5, seed 0: -7.1% instead of within 5%).
    prior_min_observations: int = 2
    reproj_sigma_px: float = 1.0  # box-centre noise in the prior-weighted solve
    backend: str = (
        "auto"  # known poses: "pycolmap", "opencv" (OpenCV and scipy), "auto" (pycolmap if installed)
    )

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(
                f"triangulation config: backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}"
            )


@dataclass(frozen=True)
class FrameObservations:
    """One frame's tracked boxes: centres in pixels, with the key of the feature track of each."""

    name: str
    camera: str
    cam_from_world: np.ndarray | None  # (4, 4), or None without poses
    keys: tuple[tuple[str, int], ...]  # (camera, track id) per keypoint
    uv: np.ndarray  # (K, 2)
    box_size_px: np.ndarray  # (K,) mean of box width and height
    box_wh_px: np.ndarray | None = None  # (K, 2) box width and height (None: box_size_px for both)
    fruit_px: np.ndarray | None = None  # (K,) fruit area in pixels of each box (None: pixels not read)
    stamp_ns: int = 0  # when the frame was taken


@dataclass
class Landmarks:
    xyz: np.ndarray  # (L, 3) world
    keys: list[tuple[str, int]]  # feature track of each landmark
    n_obs: np.ndarray  # (L,) inlier observations
    reproj_error_px: np.ndarray  # (L,)
    tri_angle_deg: np.ndarray  # (L,)
    reconstruction: object = None  # pycolmap.Reconstruction, or known_poses_cv.PointModel
    point_ids: list[int] = field(default_factory=list)  # the reconstruction's point id of each landmark
    merged_keys: list[list[tuple[str, int]]] = field(default_factory=list)  # all tracks of each landmark
    metric: bool = True  # False after incremental mapping without poses (unknown scale)
    stats: dict = field(default_factory=dict)
    # per landmark and observation (with poses only), how much of the fruit the view showed: the box's
    # area over that of the whole fruit's box at the landmark's depth, and the box's fruit area over the
    # whole fruit's image (NaN where the frame's fruit pixels were not measured)
    seen_share: list[np.ndarray] = field(default_factory=list)
    fruit_share: list[np.ndarray] = field(default_factory=list)
    # (L,) with poses, how well the views pin each landmark down: the largest standard deviation of its
    # position (m), from the geometry of its views and the box centres' scatter (`_position_sigmas`)
    position_sigma_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return len(self.xyz)


def colmap_camera(camera_id: int, intr: CameraIntrinsics):
    import pycolmap

    model, params = colmap_camera_params(intr)
    cam = pycolmap.Camera.create_from_model_name(camera_id, model, intr.fx, intr.width, intr.height)
    cam.params = params
    return cam


def rigid3d(m: np.ndarray):
    import pycolmap

    m = np.asarray(m, dtype=np.float64)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(m[:3, :3]), m[:3, 3].copy())


def resolve_backend(name: str) -> str:
    """ "auto" is pycolmap where it is installed, else OpenCV and scipy."""
    if name != "auto":
        return name
    return "pycolmap" if importlib.util.find_spec("pycolmap") is not None else "opencv"


class _ColmapViews:
    """A pycolmap reconstruction's geometry, as the shared steps ask it (`CvViews` is the other kind)."""

    def __init__(self, rec) -> None:
        self.rec = rec

    def camera_ids(self) -> list[int]:
        return sorted(self.rec.cameras)

    def camera_id(self, image_id: int) -> int:
        return self.rec.image(image_id).camera_id

    def focal(self, camera_id: int) -> tuple[float, float]:
        k = self.rec.camera(camera_id).calibration_matrix()
        return float(k[0, 0]), float(k[1, 1])

    def uv(self, image_id: int, idx: int) -> np.ndarray:
        return self.rec.image(image_id).points2D[idx].xy

    def pose(self, image_id: int) -> np.ndarray:
        return self.rec.image(image_id).cam_from_world().matrix()

    def centre(self, image_id: int) -> np.ndarray:
        return self.rec.image(image_id).projection_center()

    def depth(self, image_id: int, xyz: np.ndarray) -> float:
        return float((self.rec.image(image_id).cam_from_world() * xyz)[2])

    def img_from_cam(self, image_id: int, pc: np.ndarray):
        return self.rec.camera(self.camera_id(image_id)).img_from_cam(pc)

    def cam_from_img(self, image_id: int, uv: np.ndarray):
        return self.rec.camera(self.camera_id(image_id)).cam_from_img(uv)

    def project(self, image_id: int, xyz: np.ndarray):
        return self.rec.image(image_id).project_point(xyz)


class _ColmapBackend:
    """Known poses with pycolmap: its RANSAC multi-view triangulation, its bundle adjustment."""

    def __init__(self, frames: list[FrameObservations], cameras: dict[str, CameraIntrinsics], cfg) -> None:
        import pycolmap

        self.cfg = cfg
        self.rec, cam_ids = _new_reconstruction(frames, cameras)
        for image_id, f in enumerate(frames, start=1):
            uv = np.asarray(f.uv, np.float64).reshape(-1, 2)
            self.rec.add_image_with_trivial_frame(
                pycolmap.Image(f.name, uv, cam_ids[f.camera], image_id), rigid3d(f.cam_from_world)
            )
        self.views = _ColmapViews(self.rec)
        self.opts = pycolmap.EstimateTriangulationOptions()
        self.opts.ransac.max_error = float(np.radians(cfg.ransac_max_error_deg))
        self.opts.ransac.random_seed = int(cfg.seed)
        self.opts.min_tri_angle = float(np.radians(cfg.min_tri_angle_deg))

    def triangulate(self, obs: list[Obs], max_error_rad: float | None = None):
        """RANSAC triangulation of these observations -> (xyz, inlier observations) or None; the inlier
        threshold is the config's unless `max_error_rad` is given."""
        import pycolmap

        rec = self.rec
        self.opts.ransac.max_error = float(
            np.radians(self.cfg.ransac_max_error_deg) if max_error_rad is None else max_error_rad
        )
        images = [rec.image(i) for i, _ in obs]
        uv = np.array([images[k].points2D[j].xy for k, (_, j) in enumerate(obs)])
        res = pycolmap.estimate_triangulation(
            uv, [im.cam_from_world() for im in images], [rec.camera(im.camera_id) for im in images], self.opts
        )
        if res is None:
            return None
        inl = np.asarray(res["inliers"], dtype=bool)
        return np.asarray(res["xyz"], dtype=np.float64), [o for o, ok in zip(obs, inl) if ok]

    def _add(self, xyz: np.ndarray, obs: list[Obs]) -> int:
        import pycolmap

        track = pycolmap.Track()
        for image_id, idx in obs:
            track.add_element(image_id, idx)
        return self.rec.add_point3D(xyz, track)

    def refine(self, points: list[tuple[np.ndarray, list[Obs]]]) -> list[np.ndarray]:
        """Bundle adjustment of these points (poses too if `refine_poses`); the points are then taken out
        again, and the poses stay as adjusted."""
        pids = [self._add(x, o) for x, o in points]
        bundle_adjust(self.rec, refine_poses=self.cfg.refine_poses)
        out = [self.rec.point3D(pid).xyz.copy() for pid in pids]
        for pid in pids:
            self.rec.delete_point3D(pid)
        return out

    def model(self, points: list[tuple[np.ndarray, list[Obs]]], errors: np.ndarray):
        """The reconstruction with these points (their errors are COLMAP's own), and their ids."""
        pids = [self._add(x, o) for x, o in points]
        self.rec.update_point_3d_errors()
        return self.rec, pids


class _CvBackend:
    """Known poses without pycolmap: OpenCV's camera model, a DLT RANSAC, scipy's least squares."""

    def __init__(self, frames: list[FrameObservations], cameras: dict[str, CameraIntrinsics], cfg) -> None:
        if cfg.refine_poses:
            raise ValueError(
                "triangulation config: refine_poses needs backend 'pycolmap' (opencv holds poses)"
            )
        self.views = CvViews(frames, cameras)
        self.opts = RansacOptions(
            np.radians(cfg.ransac_max_error_deg), np.radians(cfg.min_tri_angle_deg), int(cfg.seed)
        )

    def triangulate(self, obs: list[Obs], max_error_rad: float | None = None):
        opts = self.opts if max_error_rad is None else replace(self.opts, max_error_rad=max_error_rad)
        return ransac_triangulate(self.views, obs, opts)

    def refine(self, points: list[tuple[np.ndarray, list[Obs]]]) -> list[np.ndarray]:
        return [refine_point(self.views, x, o) for x, o in points]

    def model(self, points: list[tuple[np.ndarray, list[Obs]]], errors: np.ndarray):
        model = PointModel(self.views)
        return model, [model.add_point3D(x, o, e) for (x, o), e in zip(points, errors)]


def _tolerance_px_at_1m(views, cfg: TriangulationConfig) -> dict[int, float]:
    """Per camera, `merge_radius_share` of the fruit's radius in pixels at 1 m (divide by the depth):
    the centre of a box on any visible part of a fruit lies within its outline, so how far box centres
    may stray from a fruit's projection scales with the whole fruit's size in the image."""
    return {
        cid: cfg.merge_radius_share * cfg.fruit_radius_m * float(np.sqrt(np.prod(views.focal(cid))))
        for cid in views.camera_ids()
    }


def _tri_angle_deg(centres: np.ndarray, xyz: np.ndarray) -> float:
    """Largest angle between two viewing rays of the point."""
    rays = xyz[None, :] - centres
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    cos = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min()))) if len(rays) > 1 else 0.0


def _observation_angles(frames: list[FrameObservations], views) -> tuple[dict, dict]:
    """Per observation, the box's width and height as angles (rad): width / fx, height / fy; and,
    where the frame counted them, its fruit pixels as a solid angle (sr): pixels / (fx fy)."""
    boxes, fruit = {}, {}
    for image_id, f in enumerate(frames, start=1):
        fx, fy = views.focal(views.camera_id(image_id))
        wh = (
            np.repeat(np.asarray(f.box_size_px, np.float64)[:, None], 2, axis=1)
            if f.box_wh_px is None
            else np.asarray(f.box_wh_px, np.float64).reshape(-1, 2)
        )
        for j, (w, h) in enumerate(wh):
            boxes[(image_id, j)] = (float(w / fx), float(h / fy))
        if f.fruit_px is not None:
            for j, n in enumerate(f.fruit_px):
                fruit[(image_id, j)] = float(n) / (fx * fy)
    return boxes, fruit


class _DepthPrior:
    """Depth from the box size: a fruit of radius r at depth z spans about 2 r / z radians.

    Boxes of partly hidden fruit are smaller and a detector's boxes have their own margin, so the
    relation is calibrated on the flight's own well-triangulated tracks (rays meeting at a wide angle):
    scale = median of exp(mean log(z * size)) / 2r, with its spread (MAD, floored at the radius' spread)
    as the prior's sigma on log depth. The truth never enters; only the species' nominal radius does.
    """

    def __init__(self, views, angular: dict[tuple[int, int], float], cfg: TriangulationConfig) -> None:
        self.views, self.angular, self.cfg = views, angular, cfg
        self.scale = 1.0
        self.sigma_log = float(np.hypot(cfg.fruit_radius_cv, 0.2))  # uncalibrated: radius and box spread
        self.calibration_tracks = 0
        # a whole fruit's box against 2 r / z: per track its largest (the view that showed most of it)
        self.whole_scale = 1.0

    def _largest(self, xyz: np.ndarray, obs: list[Obs]) -> float | None:
        vals = [self.views.depth(i, xyz) * self.angular[(i, j)] for i, j in obs]
        return float(np.log(max(vals))) if vals and min(vals) > 0 else None

    def _stat(self, xyz: np.ndarray, obs: list[Obs]) -> float | None:
        vals = []
        for image_id, idx in obs:
            z = self.views.depth(image_id, xyz)
            a = self.angular[(image_id, idx)]
            if z <= 0 or a <= 0:
                return None
            vals.append(np.log(z * a))
        return float(np.mean(vals))

    def calibrate(self, tracks: list[tuple[np.ndarray, list[Obs]]]) -> None:
        stats = [v for v in (self._stat(x, o) for x, o in tracks) if v is not None]
        self.calibration_tracks = len(stats)
        if len(stats) < 5:
            return
        logs = np.array(stats) - np.log(2.0 * self.cfg.fruit_radius_m)
        med = float(np.median(logs))
        self.scale = float(np.exp(med))
        self.sigma_log = float(max(1.4826 * np.median(np.abs(logs - med)), self.cfg.fruit_radius_cv))
        largest = [v for v in (self._largest(x, o) for x, o in tracks) if v is not None]
        self.whole_scale = float(np.exp(np.median(largest) - np.log(2.0 * self.cfg.fruit_radius_m)))

    def mean_depth(self, xyz: np.ndarray, obs: list[Obs]) -> float:
        return float(np.mean([self.views.depth(i, xyz) for i, _ in obs]))

    @staticmethod
    def reach(c: dict) -> float:
        return float(c.get("reach", 0.0))

    def solve(self, obs: list[Obs], init: np.ndarray | None) -> np.ndarray | None:
        """Point minimising reprojection error (sigma `reproj_sigma_px`) plus the log-depth prior."""
        from scipy.optimize import least_squares

        views, cfg = self.views, self.cfg
        uv = np.array([views.uv(i, j) for i, j in obs])
        poses = [views.pose(i) for i, _ in obs]
        log_a = np.log([self.angular[o] for o in obs])
        target = np.log(2.0 * cfg.fruit_radius_m * self.scale)

        def residuals(x: np.ndarray) -> np.ndarray:
            pc = np.array([p[:, :3] @ x + p[:, 3] for p in poses])
            z = np.maximum(pc[:, 2], 1e-3)
            pc[:, 2] = z  # nothing projects at or behind the camera: clamp as above
            proj = np.array([views.img_from_cam(i, q) for (i, _), q in zip(obs, pc)]).reshape(-1, 2)
            r_img = (proj - uv).ravel() / cfg.reproj_sigma_px
            r_depth = (np.mean(np.log(z) + log_a) - target) / self.sigma_log
            return np.append(r_img, r_depth)

        if init is None or not np.all(np.isfinite(init)):
            k = len(obs) // 2  # start on the middle ray at the prior's depth
            z0 = 2.0 * cfg.fruit_radius_m * self.scale / self.angular[obs[k]]
            ray = views.cam_from_img(obs[k][0], uv[k])
            ray = np.append(ray[:2], 1.0) if np.size(ray) == 2 else np.asarray(ray, np.float64)
            pc = z0 * ray / ray[2]
            init = poses[k][:, :3].T @ (pc - poses[k][:, 3])
        sol = least_squares(residuals, np.asarray(init, np.float64), x_scale=0.1, method="lm")
        xyz = sol.x
        depths = [views.depth(i, xyz) for i, _ in obs]
        return xyz if sol.success and min(depths) > 0 else None


def _new_reconstruction(frames: list[FrameObservations], cameras: dict[str, CameraIntrinsics]):
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam_ids = {}
    for i, name in enumerate(sorted(cameras), start=1):
        rec.add_camera_with_trivial_rig(colmap_camera(i, cameras[name]))
        cam_ids[name] = i
    return rec, cam_ids


class _KnownPoseSolver:
    """The steps from tracks to landmark candidates, on either backend's triangulation and geometry."""

    def __init__(self, backend, frames: list[FrameObservations], cfg: TriangulationConfig) -> None:
        self.backend, self.views, self.cfg = backend, backend.views, cfg
        self.tol_1m = _tolerance_px_at_1m(self.views, cfg)
        self.box_angles, self.fruit_sr = _observation_angles(frames, self.views)
        angular = {o: max(wh) for o, wh in self.box_angles.items()}  # the larger side
        self.prior = _DepthPrior(self.views, angular, cfg)
        self.strong_deg = cfg.prior_below_deg if cfg.depth_prior else 0.0

    def fit_mask(self, xyz: np.ndarray, obs: list[Obs]) -> np.ndarray | None:
        """Per observation, whether it reprojects within its tolerance: a share of the fruit's radius as
        it would look at the point's depth (at least `merge_min_px`); None if the point is behind a
        camera. The centre of a box on any visible part of a fruit lies within its outline; a partly
        hidden fruit's box is small and off its centre, so the tolerance scales with the whole fruit,
        not with the box."""
        views, cfg = self.views, self.cfg
        good = []
        for image_id, idx in obs:
            uv = views.project(image_id, xyz)
            if uv is None:
                return None
            z = views.depth(image_id, xyz)
            tol = max(cfg.merge_min_px, self.tol_1m[views.camera_id(image_id)] / max(z, 1e-6))
            good.append(np.linalg.norm(np.asarray(uv) - views.uv(image_id, idx)) <= tol)
        return np.array(good, dtype=bool)

    def tolerance_rad(self, xyz: np.ndarray, obs: list[Obs]) -> float:
        """`fit_mask`'s tolerance as an angle, at the point's mean depth over these views."""
        views, cfg = self.views, self.cfg
        cams = [views.camera_id(i) for i, _ in obs]
        z = max(float(np.mean([views.depth(i, xyz) for i, _ in obs])), 1e-6)
        f = float(np.mean([np.sqrt(np.prod(views.focal(c))) for c in cams]))
        return max(cfg.merge_min_px, float(np.mean([self.tol_1m[c] for c in cams])) / z) / f

    def fits(self, xyz: np.ndarray, obs: list[Obs], must: frozenset = frozenset()) -> bool:
        """Nearly every observation (`merge_fit_share`), and every one in the images `must`, reprojects
        within its tolerance (`fit_mask`)."""
        good = self.fit_mask(xyz, obs)
        if good is None or any(not ok and image_id in must for ok, (image_id, _) in zip(good, obs)):
            return False
        return int(good.sum()) >= self.cfg.merge_fit_share * len(obs)

    def trimmed(self, xyz: np.ndarray, obs: list[Obs], refine, rounds: int = 3):
        """The point refit (`refine(xyz, obs)`) without the observations it does not explain (a track
        that began on one fruit and was handed to another: RANSAC's angular threshold, fixed for every
        depth, can take a few of them in), while `min_observations` remain."""
        for _ in range(rounds):
            good = self.fit_mask(xyz, obs)
            if good is None or good.all() or good.sum() < self.cfg.min_observations:
                break
            obs = [o for o, ok in zip(obs, good) if ok]
            xyz = refine(xyz, obs)
        return xyz, obs

    def angle(self, xyz: np.ndarray, obs: list[Obs]) -> float:
        return _tri_angle_deg(np.array([self.views.centre(i) for i, _ in obs]), xyz)

    def solve_strong(self, obs: list[Obs], min_try: int):
        """RANSAC triangulation (tried on `min_try` or more observations) and whether it stands on its
        own: enough inliers whose rays meet at a wide enough angle.

        The config's angular threshold is fixed for every depth, and at a few metres it is more than a
        fruit's radius: a point between two fruit can then take more inliers than either, when a track
        was handed from one to the other. So the consensus is sought again within the fit tolerance at
        the first point's depth (`fit_mask`'s), where that is tighter."""
        got = self.backend.triangulate(obs) if len(obs) >= min_try else None
        if got is not None:
            tight = self.tolerance_rad(*got)
            if tight < np.radians(self.cfg.ransac_max_error_deg):
                got = self.backend.triangulate(obs, tight)
        strong = got is not None and len(got[1]) >= self.cfg.min_observations
        return got, strong and self.angle(*got) >= self.strong_deg

    def solve_any(self, obs: list[Obs]):
        """(xyz, obs, used the prior): RANSAC triangulation; where the rays meet at a small angle, the
        prior-weighted solve."""
        got, strong = self.solve_strong(obs, 2)
        if strong:
            return got[0], got[1], False
        if not self.cfg.depth_prior:
            return None
        xyz = self.prior.solve(obs, None if got is None else got[0])
        return None if xyz is None else (xyz, obs, True)

    def candidates(self, tracks: dict[tuple[str, int], list[Obs]]) -> tuple[list[dict], int]:
        """One candidate per track that triangulates on its own, or (depth prior) that the prior places
        where its boxes fit; and the number of tracks tried."""
        cfg = self.cfg
        min_obs = (
            min(cfg.min_observations, cfg.prior_min_observations) if cfg.depth_prior else cfg.min_observations
        )
        cands: list[dict] = []
        weak: list[tuple[tuple[str, int], list[Obs], np.ndarray | None]] = []
        tried = 0
        for key in sorted(tracks):
            obs = tracks[key]
            if len(obs) < min_obs:
                continue
            tried += 1
            got, strong = self.solve_strong(obs, cfg.min_observations)
            if strong:
                cands.append({"keys": [key], "xyz": got[0], "obs": got[1], "prior": False})
            elif cfg.depth_prior and len(obs) >= cfg.prior_min_observations:
                # RANSAC's point starts the prior's solve only where its rays tell some depth (views
                # from one place, a hover, leave it anywhere along them)
                told = got is not None and self.angle(*got) >= cfg.min_tri_angle_deg
                weak.append((key, obs, got[0] if told else None))
        if cfg.depth_prior:
            wide = [
                (c["xyz"], c["obs"])
                for c in cands
                if self.angle(c["xyz"], c["obs"]) >= cfg.calibrate_above_deg
            ]
            self.prior.calibrate(wide)
            for key, obs, init in weak:
                xyz = self.prior.solve(obs, init)
                if xyz is not None and self.fits(xyz, obs):
                    # placed along its rays to within the prior's spread: look that far for its fragments
                    reach = 3.0 * self.prior.sigma_log * self.prior.mean_depth(xyz, obs)
                    cands.append({"keys": [key], "xyz": xyz, "obs": obs, "prior": True, "reach": reach})
        return cands, tried


def triangulate_known_poses(
    frames: list[FrameObservations],
    cameras: dict[str, CameraIntrinsics],
    config: TriangulationConfig | None = None,
) -> Landmarks:
    """Landmarks from tracks whose frames have poses; poses are held unless `refine_poses`."""
    cfg = config or TriangulationConfig()
    for f in frames:
        if f.cam_from_world is None:
            raise ValueError(f"triangulate: frame {f.name} has no pose; use map_without_poses")
    backend_cls = _ColmapBackend if resolve_backend(cfg.backend) == "pycolmap" else _CvBackend
    solver = _KnownPoseSolver(backend_cls(frames, cameras, cfg), frames, cfg)
    tracks: dict[tuple[str, int], list[Obs]] = {}
    for image_id, f in enumerate(frames, start=1):
        for idx, key in enumerate(f.keys):
            tracks.setdefault(key, []).append((image_id, idx))
    cands, tried = solver.candidates(tracks)
    merges = (
        _merge_fragments(cands, solver.solve_any, solver.fits, cfg.merge_search_m, solver.prior.reach)
        if cfg.merge_fragments
        else 0
    )
    stats = {
        "tracks": len(tracks),
        "tried": tried,
        "triangulated": len(cands) + merges,
        "merged": merges,
        "depth_prior": sum(c["prior"] for c in cands),
        "depth_prior_scale": round(solver.prior.scale, 4),
        "depth_prior_sigma_log": round(solver.prior.sigma_log, 4),
        "backend": resolve_backend(cfg.backend),
    }
    return _landmarks(solver, cands, stats)


def _landmarks(solver: _KnownPoseSolver, cands: list[dict], stats: dict) -> Landmarks:
    """The candidates refined (bundle adjustment, which knows no depth prior: the prior's points are
    left out of it, or it would undo them), judged, and put in the backend's reconstruction."""
    cfg, views = solver.cfg, solver.views
    strong = [c for c in cands if not c["prior"]]
    xyz = [c["xyz"] for c in strong]
    if cfg.bundle_adjust and strong:
        xyz = solver.backend.refine([(c["xyz"], c["obs"]) for c in strong])
    model = _CentreModel(views, solver.box_angles, 2.0 * cfg.fruit_radius_m * solver.prior.whole_scale,
                         cfg.reproj_sigma_px)  # fmt: skip
    if cfg.bundle_adjust:  # then weighted by how much of the fruit each view showed
        xyz = [model.refine(x, c["obs"]) for x, c in zip(xyz, strong)]
        trim = [solver.trimmed(x, c["obs"], model.refine) for x, c in zip(xyz, strong)]
        xyz, strong = [x for x, _ in trim], [dict(c, obs=o) for c, (_, o) in zip(strong, trim)]
    points = list(zip(xyz, strong)) + [(c["xyz"], c) for c in cands if c["prior"]]
    keep, err, ang = _judge(views, [(x, c["obs"]) for x, c in points], cfg, solver.tol_1m,
                            [c["prior"] for _, c in points])  # fmt: skip
    kept = [p for p, k in zip(points, keep) if k]
    rec, pids = solver.backend.model([(x, c["obs"]) for x, c in kept], err[keep])
    shares = [_seen_shares(views, x, c["obs"], solver.box_angles, solver.fruit_sr, cfg.fruit_radius_m)
              for x, c in kept]  # fmt: skip
    placed = [(x, c["obs"], c["prior"]) for x, c in kept]
    sigma_m, scatter = _position_sigmas(views, placed, solver.prior, model)
    whole = round(solver.prior.whole_scale, 4)
    stats = dict(stats, residual_scale=round(scatter, 4), whole_fruit_scale=whole)
    return Landmarks(
        np.array([x for x, _ in kept], dtype=np.float64).reshape(-1, 3),
        [c["keys"][0] for _, c in kept],
        np.array([len(c["obs"]) for _, c in kept], dtype=np.int64),
        err[keep],
        ang[keep],
        rec,
        pids,
        [c["keys"] for _, c in kept],
        True,
        dict(stats, landmarks=len(kept)),
        [box for box, _ in shares],
        [fruit for _, fruit in shares],
        sigma_m,
    )


def _linearise(views, xyz: np.ndarray, obs: list[Obs]) -> tuple[np.ndarray, np.ndarray] | None:
    """The point's reprojection residuals (projection - box centre, px; (2n,)) and how they move with
    it ((2n, 3), the pinhole's derivative); None if it is at or behind a camera that saw it."""
    jac, res = [], []
    for image_id, idx in obs:
        p = views.pose(image_id)
        x, y, z = p[:, :3] @ xyz + p[:, 3]
        uv = views.project(image_id, xyz) if z > 0 else None
        if uv is None:
            return None
        fx, fy = views.focal(views.camera_id(image_id))
        jac.append(np.array([[fx / z, 0.0, -fx * x / z**2], [0.0, fy / z, -fy * y / z**2]]) @ p[:, :3])
        res.append(np.asarray(uv) - views.uv(image_id, idx))
    return np.concatenate(res), np.concatenate(jac)


class _CentreModel:
    """How far a box centre may lie from its fruit's projection, per view and axis (px).

    A box spans the visible part of a fruit. Where it is narrower than the whole fruit's image would be
    at the point's depth, the fruit's centre lies anywhere in an interval as long as the difference,
    around the box centre: a uniform spread, variance length^2 / 12, added to the box-centre noise
    `floor_px`. Whole fruit size: the depth prior's `whole_scale` (the flight's own boxes, from the view
    of each well-triangulated track that showed most of it). A box cut by the frame's edge or by a leaf
    is thus told apart from one on the whole fruit, which places the point."""

    def __init__(self, views, box_angles: dict, whole_at_1m_rad: float, floor_px: float) -> None:
        self.views, self.box_angles, self.whole, self.floor = views, box_angles, whole_at_1m_rad, floor_px

    def sigmas(self, xyz: np.ndarray, obs: list[Obs]) -> np.ndarray:
        out = []
        for key in obs:
            z = max(self.views.depth(key[0], xyz), 1e-6)
            fx, fy = self.views.focal(self.views.camera_id(key[0]))
            w, h = self.box_angles[key]
            hidden = np.array([max(self.whole / z - w, 0.0) * fx, max(self.whole / z - h, 0.0) * fy])
            out.append(np.sqrt(self.floor**2 + hidden**2 / 12.0))
        return np.concatenate(out)

    def refine(self, xyz: np.ndarray, obs: list[Obs], steps: int = 5) -> np.ndarray:
        """Gauss-Newton on the residuals weighted by their spread, from `xyz` (kept if a step fails)."""
        x = np.asarray(xyz, np.float64)
        for _ in range(steps):
            got = _linearise(self.views, x, obs)
            if got is None:
                return np.asarray(xyz, np.float64)
            res, jac = got
            w = 1.0 / self.sigmas(x, obs) ** 2
            h = jac.T @ (jac * w[:, None])
            if np.linalg.cond(h) > 1e12:
                return np.asarray(xyz, np.float64)
            step = -np.linalg.solve(h, jac.T @ (w * res))
            x = x + step
            if np.linalg.norm(step) < 1e-5:
                break
        return x if _linearise(self.views, x, obs) is not None else np.asarray(xyz, np.float64)


def _position_sigmas(
    views, points: list[tuple[np.ndarray, list[Obs], bool]], prior: _DepthPrior, model: _CentreModel
) -> tuple[np.ndarray, float]:
    """Per point (xyz, observations, placed by the depth prior), the largest standard deviation of its
    position (m); and the flight's residual scale.

    The information of a point is sum J^T J / sigma^2 over its views (J: how its projection moves with
    it; sigma: `model`'s spread of each box centre), plus, for a point the depth prior placed, the
    prior's on its mean log depth. It is divided by the square of the residual scale: the flight's own
    (the median over the well-triangulated points of sqrt(chi^2 / (2n - 3))), or a point's own where
    that is larger (a track that mixes two fruit fits no one point): the a-posteriori variance of a
    least-squares fit. Few views, rays that meet at a narrow angle, or views that showed little of the
    fruit leave it loose."""
    rows = []
    for xyz, obs, _ in points:
        got = _linearise(views, xyz, obs)
        if got is None:
            rows.append((None, np.inf))
            continue
        res, jac = got
        sig = model.sigmas(xyz, obs)
        dof = max(2 * len(obs) - 3, 1)
        rows.append((jac / sig[:, None], float(np.sqrt(np.sum((res / sig) ** 2) / dof))))
    own = np.array([r for _, r in rows])
    strong = [r for (_, r), (_, _, from_prior) in zip(rows, points) if not from_prior and np.isfinite(r)]
    scatter = float(np.median(strong)) if strong else 1.0
    out = np.full(len(points), np.inf)
    for k, ((jac, _), (xyz, obs, from_prior)) in enumerate(zip(rows, points)):
        if jac is None:
            continue
        info = jac.T @ jac / max(scatter, own[k]) ** 2
        if from_prior:  # the prior's residual (mean log depth - its target) / sigma_log, differentiated
            g = np.mean([views.pose(i)[2, :3] / views.depth(i, xyz) for i, _ in obs], axis=0)
            info = info + np.outer(g, g) / prior.sigma_log**2
        w = np.linalg.eigvalsh(info)
        out[k] = float(1.0 / np.sqrt(w[0])) if w[0] > 0 else np.inf
    return out, scatter


def _seen_shares(
    views, xyz: np.ndarray, obs: list[Obs], box_angles: dict, fruit_sr: dict, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """How much of the fruit each observation of the point showed: its box area over the box of a
    whole fruit of `radius_m` at the point, and its fruit area over the whole fruit's image (NaN where
    not measured). A box tells the extent of what showed, the fruit pixels how much of it is fruit: a
    box on sunlit soil, or on a fruit behind a lattice of leaves, has little.

    A fruit off the optical axis images larger than pi (f r / z)^2: by 1 / cos(theta), its solid angle
    pi r^2 / d^2 spread over 1 / cos^3(theta) of image plane per steradian, with d = z / cos(theta).
    """
    box, fruit = [], []
    for key in obs:
        p = views.pose(key[0])
        pc = p[:, :3] @ xyz + p[:, 3]
        z = pc[2]
        whole = (radius_m / z) ** 2 * np.linalg.norm(pc) / z  # (r / z)^2 / cos(theta), in rad^2
        w, h = box_angles[key]
        box.append(w * h / (4.0 * whole))
        fruit.append(fruit_sr[key] / (np.pi * whole) if key in fruit_sr else np.nan)
    return np.array(box), np.array(fruit)


def _merge_fragments(cands: list[dict], solve, fits, search_m: float, reach=lambda c: 0.0) -> int:
    """Join landmarks that are one fruit (a track broken by an id switch or an occlusion).

    `solve(obs)` gives (xyz, inlier obs, whether the depth prior placed it) or None.

    Two candidates nearer than `search_m` (or the reach of a depth-prior candidate, which is uncertain
    along its rays) are joined, nearest pairs first, when one point explains all their observations:
    nearly all of each one's (a long fragment's share must not hide a short one that does not fit:
    a fruit watched from a hover, joined to the rays of another fruit). In a frame that both saw, each
    box must fit: two boxes on one fruit (its halves either side of a leaf) are close enough for that,
    two fruit side by side are not. Returns the number of joins;
    `cands` is edited in place.
    """
    joins = 0
    tried: dict = {}  # a pair that did not join is tried again after each join: solve and fit it once
    while True:
        best = None
        xyz = np.array([c["xyz"] for c in cands]).reshape(-1, 3)
        if len(xyz) < 2:
            return joins
        r = np.array([max(search_m, reach(c)) for c in cands])
        # the pairs within the widest reach (a k-d tree, not all pairs), nearest first, ties by index
        pairs = cKDTree(xyz).query_pairs(r.max() * (1 + 1e-9), output_type="ndarray").reshape(-1, 2)
        pairs.sort(axis=1)
        dist = np.linalg.norm(xyz[pairs[:, 0]] - xyz[pairs[:, 1]], axis=1)
        for o in np.lexsort((pairs[:, 1], pairs[:, 0], dist)):
            i, j = int(pairs[o, 0]), int(pairs[o, 1])
            if dist[o] > max(r[i], r[j]):
                continue
            a, b = cands[i], cands[j]
            shared = frozenset({im for im, _ in a["obs"]} & {im for im, _ in b["obs"]})
            union = sorted(a["obs"] + b["obs"])
            attempt = (tuple(sorted(a["obs"])), tuple(sorted(b["obs"])))
            if attempt not in tried:
                got = solve(union)
                fit = got is not None and len(got[1]) >= len(union)
                fit = fit and all(fits(got[0], side["obs"], shared) for side in (a, b))
                tried[attempt] = got if fit else None
            got = tried[attempt]
            if got is None:
                continue
            best = (i, j, got)
            break
        if best is None:
            return joins
        i, j, (x, obs, used_prior) = best
        cands[i] = {"keys": cands[i]["keys"] + cands[j]["keys"], "xyz": x, "obs": obs, "prior": used_prior}
        if used_prior:
            cands[i]["reach"] = max(reach(a), reach(b))
        del cands[j]
        joins += 1


def bundle_adjust(rec, refine_poses: bool = False) -> None:
    """Refine points (and poses if asked); intrinsics stay at the camera config."""
    import pycolmap

    ba_cfg = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        ba_cfg.add_image(image_id)
    for camera_id in rec.cameras:
        ba_cfg.set_constant_cam_intrinsics(camera_id)
    frame_ids = sorted(rec.reg_frame_ids())
    if refine_poses:
        ba_cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    else:
        for fid in frame_ids:
            ba_cfg.set_constant_rig_from_world_pose(fid)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.refine_rig_from_world = bool(refine_poses)
    adjuster = pycolmap.create_default_bundle_adjuster(opts, ba_cfg, rec)
    adjuster.solve()


def _reproj_error_px(views, xyz: np.ndarray, obs: list[Obs]) -> float:
    """Mean distance between the point's projections and its keypoints (COLMAP's point error)."""
    errs = []
    for image_id, idx in obs:
        uv = views.project(image_id, xyz)
        if uv is None:
            return float("inf")
        errs.append(np.linalg.norm(np.asarray(uv) - views.uv(image_id, idx)))
    return float(np.mean(errs))


def _judge(
    views,
    points: list[tuple[np.ndarray, list[Obs]]],
    cfg: TriangulationConfig,
    tol_1m: dict[int, float] | None = None,
    from_prior: list[bool] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which points stay (mask), their reprojection errors and triangulation angles. A point goes when
    it is behind a camera that saw it, its error is too large, or (unless the depth prior placed it) its
    rays meet too narrowly. `tol_1m` (per camera, from `_tolerance_px_at_1m`) is given when the scale is
    metric: then points beyond `max_range_m` go, and the error limit grows to the fit tolerance at the
    point's depth."""
    metric = tol_1m is not None
    keep, err, ang = [], [], []
    for k, (xyz, obs) in enumerate(points):
        ids = [i for i, _ in obs]
        centres = np.array([views.centre(i) for i in ids]).reshape(-1, 3)
        depths = np.array([views.depth(i, xyz) for i in ids])
        depth_ok = bool(np.all(depths > 0))  # in front of every camera that saw it
        angle = _tri_angle_deg(centres, xyz)
        near = np.min(np.linalg.norm(centres - xyz, axis=1)) <= cfg.max_range_m if metric else True
        narrow = angle < cfg.min_tri_angle_deg and not (from_prior and from_prior[k])  # prior, not parallax
        max_error = cfg.max_reproj_error_px
        if metric and depth_ok:  # a near fruit's boxes stray further from its centre (partly hidden)
            max_error = max(max_error, np.mean([tol_1m[views.camera_id(i)] for i in ids]) / depths.mean())
        e = _reproj_error_px(views, xyz, obs)
        keep.append(depth_ok and near and e <= max_error and not narrow)
        err.append(e)
        ang.append(angle)
    return np.array(keep, dtype=bool), np.array(err, dtype=np.float64), np.array(ang, dtype=np.float64)


def map_without_poses(
    frames: list[FrameObservations],
    cameras: dict[str, CameraIntrinsics],
    workdir: str | Path,
    config: TriangulationConfig | None = None,
) -> Landmarks:
    """No odometry: COLMAP incremental mapping from the track matches (poses and points up to scale)."""
    import pycolmap

    cfg = config or TriangulationConfig()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    db_path = workdir / "database.db"
    if db_path.exists():
        db_path.unlink()
    cam_ids = {name: i for i, name in enumerate(sorted(cameras), start=1)}
    db = pycolmap.Database.open(str(db_path))
    for name, cid in cam_ids.items():
        db.write_camera(colmap_camera(cid, cameras[name]), use_camera_id=True)
    for image_id, f in enumerate(frames, start=1):
        db.write_image(
            pycolmap.Image(f.name, camera_id=cam_ids[f.camera], image_id=image_id), use_image_id=True
        )
        db.write_keypoints(image_id, np.asarray(f.uv, np.float32).reshape(-1, 2))
    index = [{k: j for j, k in enumerate(f.keys)} for f in frames]
    window = 10  # match each frame with the next few: tracks chain through them, wider baselines help
    for a, b in itertools.combinations(range(len(frames)), 2):
        if b - a > window or frames[a].camera != frames[b].camera:
            continue
        common = sorted(set(index[a]) & set(index[b]))
        if len(common) < 8:
            continue
        m = np.array([[index[a][k], index[b][k]] for k in common], dtype=np.uint32)
        db.write_matches(a + 1, b + 1, m)
        # the geometry (essential matrix, inliers) that the mapper starts from, estimated by COLMAP
        cam_a, cam_b = (
            colmap_camera(1, cameras[frames[a].camera]),
            colmap_camera(1, cameras[frames[b].camera]),
        )
        uv_a, uv_b = np.asarray(frames[a].uv, np.float64), np.asarray(frames[b].uv, np.float64)
        tvg = pycolmap.estimate_calibrated_two_view_geometry(cam_a, uv_a, cam_b, uv_b, m)
        db.write_two_view_geometry(a + 1, b + 1, tvg)
    db.close()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_model_size = 3
    opts.mapper.init_min_num_inliers = 8
    opts.mapper.abs_pose_min_num_inliers = 6
    opts.triangulation.ignore_two_view_tracks = False
    # the camera config is calibrated: with a few dozen fruit, a free focal length trades off against depth
    opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
    (workdir / "images").mkdir(exist_ok=True)
    models = pycolmap.incremental_mapping(
        str(db_path), str(workdir / "images"), str(workdir / "sparse"), opts
    )
    if not models:
        empty, _ = _new_reconstruction(frames, cameras)
        return Landmarks(
            np.zeros((0, 3)), [], np.zeros(0, np.int64), np.zeros(0), np.zeros(0), empty, metric=False
        )
    rec = max(models.values(), key=lambda r: r.num_points3D())
    return _unposed_landmarks(rec, frames, cfg, {"models": len(models)})


def _unposed_landmarks(
    rec, frames: list[FrameObservations], cfg: TriangulationConfig, stats: dict
) -> Landmarks:
    """The mapped points judged (with no metric scale: no range or fit tolerance, no angle limit), the
    rejected ones taken out of `rec`."""
    views = _ColmapViews(rec)
    pids = sorted(rec.point3D_ids())
    points = [
        (
            rec.point3D(pid).xyz.copy(),
            [(el.image_id, el.point2D_idx) for el in rec.point3D(pid).track.elements],
        )
        for pid in pids
    ]
    keep, err, ang = _judge(views, points, replace(cfg, min_tri_angle_deg=0.0))
    for pid, ok in zip(pids, keep):
        if not ok:
            rec.delete_point3D(pid)
    kept = [p for p, ok in zip(points, keep) if ok]
    keys = [frames[obs[0][0] - 1].keys[obs[0][1]] for _, obs in kept]
    return Landmarks(
        np.array([x for x, _ in kept], dtype=np.float64).reshape(-1, 3),
        keys,
        np.array([len(obs) for _, obs in kept], dtype=np.int64),
        err[keep],
        ang[keep],
        rec,
        [pid for pid, ok in zip(pids, keep) if ok],
        [[k] for k in keys],
        False,
        dict(stats, landmarks=len(kept)),
    )
