"""Fruit tracks to 3-D landmarks with COLMAP (pycolmap): known poses, or incremental mapping without.

Each frame is a COLMAP image whose keypoints are the centres of the fruit boxes tracked in it; a
fruit track (one camera's track id) is a COLMAP feature track across frames. With poses from the
odometry, each track is triangulated by pycolmap's RANSAC multi-view triangulation, then bundle
adjustment refines the points with poses and intrinsics held (or the poses refined too). Without
poses, matches between frames that share track ids go into a COLMAP database and incremental mapping
recovers poses and points (up to an unknown scale).

Pixel conventions: boxes are continuous pixel coordinates (pixel column i spans [i, i+1)), as COLMAP
uses; `CameraIntrinsics` follows OpenCV (pixel centres at integers), so COLMAP's principal point is
(cx + 0.5, cy + 0.5).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from actors.messages import CameraIntrinsics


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


@dataclass
class Landmarks:
    xyz: np.ndarray  # (L, 3) world
    keys: list[tuple[str, int]]  # feature track of each landmark
    n_obs: np.ndarray  # (L,) inlier observations
    reproj_error_px: np.ndarray  # (L,)
    tri_angle_deg: np.ndarray  # (L,)
    reconstruction: object = None  # pycolmap.Reconstruction
    point_ids: list[int] = field(default_factory=list)  # COLMAP point3D id of each landmark
    merged_keys: list[list[tuple[str, int]]] = field(default_factory=list)  # all tracks of each landmark
    metric: bool = True  # False after incremental mapping without poses (unknown scale)
    stats: dict = field(default_factory=dict)
    # per landmark and observation (with poses only), how much of the fruit the view showed: the box's
    # area over that of the whole fruit's box at the landmark's depth, and the box's fruit area over the
    # whole fruit's image (NaN where the frame's fruit pixels were not measured)
    seen_share: list[np.ndarray] = field(default_factory=list)
    fruit_share: list[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.xyz)


def colmap_camera(camera_id: int, intr: CameraIntrinsics):
    import pycolmap

    d = tuple(intr.distortion) + (0.0,) * (5 - len(intr.distortion))
    cx, cy = intr.cx + 0.5, intr.cy + 0.5
    if not any(d):
        cam = pycolmap.Camera.create_from_model_name(camera_id, "PINHOLE", intr.fx, intr.width, intr.height)
        cam.params = [intr.fx, intr.fy, cx, cy]
    elif d[4] == 0.0:
        cam = pycolmap.Camera.create_from_model_name(camera_id, "OPENCV", intr.fx, intr.width, intr.height)
        cam.params = [intr.fx, intr.fy, cx, cy, d[0], d[1], d[2], d[3]]
    else:
        cam = pycolmap.Camera.create_from_model_name(
            camera_id, "FULL_OPENCV", intr.fx, intr.width, intr.height
        )
        cam.params = [intr.fx, intr.fy, cx, cy, d[0], d[1], d[2], d[3], d[4], 0.0, 0.0, 0.0]
    return cam


def rigid3d(m: np.ndarray):
    import pycolmap

    m = np.asarray(m, dtype=np.float64)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(m[:3, :3]), m[:3, 3].copy())


def _tolerance_px_at_1m(rec, cfg: TriangulationConfig) -> dict[int, float]:
    """Per camera, `merge_radius_share` of the fruit's radius in pixels at 1 m (divide by the depth):
    the centre of a box on any visible part of a fruit lies within its outline, so how far box centres
    may stray from a fruit's projection scales with the whole fruit's size in the image."""
    return {
        cid: cfg.merge_radius_share * cfg.fruit_radius_m * float(np.sqrt(np.prod(K[[0, 1], [0, 1]])))
        for cid, K in ((cid, cam.calibration_matrix()) for cid, cam in rec.cameras.items())
    }


def _tri_angle_deg(centres: np.ndarray, xyz: np.ndarray) -> float:
    """Largest angle between two viewing rays of the point."""
    rays = xyz[None, :] - centres
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    cos = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min()))) if len(rays) > 1 else 0.0


def _observation_angles(frames: list[FrameObservations], rec) -> tuple[dict, dict]:
    """Per observation, the box's width and height as angles (rad): width / fx, height / fy; and,
    where the frame counted them, its fruit pixels as a solid angle (sr): pixels / (fx fy)."""
    boxes, fruit = {}, {}
    for image_id, f in enumerate(frames, start=1):
        fx, fy = rec.camera(rec.image(image_id).camera_id).calibration_matrix()[[0, 1], [0, 1]]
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

    def __init__(self, rec, angular: dict[tuple[int, int], float], cfg: TriangulationConfig) -> None:
        self.rec, self.angular, self.cfg = rec, angular, cfg
        self.scale = 1.0
        self.sigma_log = float(np.hypot(cfg.fruit_radius_cv, 0.2))  # uncalibrated: radius and box spread
        self.calibration_tracks = 0

    def _stat(self, xyz: np.ndarray, obs: list[tuple[int, int]]) -> float | None:
        vals = []
        for image_id, idx in obs:
            z = (self.rec.image(image_id).cam_from_world() * xyz)[2]
            a = self.angular[(image_id, idx)]
            if z <= 0 or a <= 0:
                return None
            vals.append(np.log(z * a))
        return float(np.mean(vals))

    def calibrate(self, tracks: list[tuple[np.ndarray, list[tuple[int, int]]]]) -> None:
        stats = [v for v in (self._stat(x, o) for x, o in tracks) if v is not None]
        self.calibration_tracks = len(stats)
        if len(stats) < 5:
            return
        logs = np.array(stats) - np.log(2.0 * self.cfg.fruit_radius_m)
        med = float(np.median(logs))
        self.scale = float(np.exp(med))
        self.sigma_log = float(max(1.4826 * np.median(np.abs(logs - med)), self.cfg.fruit_radius_cv))

    def mean_depth(self, xyz: np.ndarray, obs: list[tuple[int, int]]) -> float:
        return float(np.mean([(self.rec.image(i).cam_from_world() * xyz)[2] for i, _ in obs]))

    @staticmethod
    def reach(c: dict) -> float:
        return float(c.get("reach", 0.0))

    def solve(self, obs: list[tuple[int, int]], init: np.ndarray | None) -> np.ndarray | None:
        """Point minimising reprojection error (sigma `reproj_sigma_px`) plus the log-depth prior."""
        from scipy.optimize import least_squares

        rec, cfg = self.rec, self.cfg
        images = [rec.image(i) for i, _ in obs]
        cams = [rec.camera(im.camera_id) for im in images]
        uv = np.array([im.points2D[j].xy for im, (_, j) in zip(images, obs)])
        poses = [im.cam_from_world().matrix() for im in images]
        log_a = np.log([self.angular[o] for o in obs])
        target = np.log(2.0 * cfg.fruit_radius_m * self.scale)

        def residuals(x: np.ndarray) -> np.ndarray:
            pc = np.array([p[:, :3] @ x + p[:, 3] for p in poses])
            z = np.maximum(pc[:, 2], 1e-3)
            pc[:, 2] = z  # pycolmap projects nothing at or behind the camera (None): clamp as above
            proj = np.array([c.img_from_cam(q) for c, q in zip(cams, pc)]).reshape(-1, 2)
            r_img = (proj - uv).ravel() / cfg.reproj_sigma_px
            r_depth = (np.mean(np.log(z) + log_a) - target) / self.sigma_log
            return np.append(r_img, r_depth)

        if init is None or not np.all(np.isfinite(init)):
            k = len(obs) // 2  # start on the middle ray at the prior's depth
            z0 = 2.0 * cfg.fruit_radius_m * self.scale / self.angular[obs[k]]
            ray = cams[k].cam_from_img(uv[k])
            ray = np.append(ray[:2], 1.0) if np.size(ray) == 2 else np.asarray(ray, np.float64)
            pc = z0 * ray / ray[2]
            init = poses[k][:, :3].T @ (pc - poses[k][:, 3])
        sol = least_squares(residuals, np.asarray(init, np.float64), x_scale=0.1, method="lm")
        xyz = sol.x
        depths = [(im.cam_from_world() * xyz)[2] for im in images]
        return xyz if sol.success and min(depths) > 0 else None


def _new_reconstruction(frames: list[FrameObservations], cameras: dict[str, CameraIntrinsics]):
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam_ids = {}
    for i, name in enumerate(sorted(cameras), start=1):
        rec.add_camera_with_trivial_rig(colmap_camera(i, cameras[name]))
        cam_ids[name] = i
    return rec, cam_ids


def triangulate_known_poses(
    frames: list[FrameObservations],
    cameras: dict[str, CameraIntrinsics],
    config: TriangulationConfig | None = None,
) -> Landmarks:
    """Landmarks from tracks whose frames have poses; poses are held unless `refine_poses`."""
    import pycolmap

    cfg = config or TriangulationConfig()
    rec, cam_ids = _new_reconstruction(frames, cameras)
    tracks: dict[tuple[str, int], list[tuple[int, int]]] = {}
    for image_id, f in enumerate(frames, start=1):
        if f.cam_from_world is None:
            raise ValueError(f"triangulate: frame {f.name} has no pose; use map_without_poses")
        img = pycolmap.Image(f.name, np.asarray(f.uv, np.float64).reshape(-1, 2), cam_ids[f.camera], image_id)
        rec.add_image_with_trivial_frame(img, rigid3d(f.cam_from_world))
        for idx, key in enumerate(f.keys):
            tracks.setdefault(key, []).append((image_id, idx))

    opts = pycolmap.EstimateTriangulationOptions()
    opts.ransac.max_error = float(np.radians(cfg.ransac_max_error_deg))
    opts.ransac.random_seed = int(cfg.seed)
    opts.min_tri_angle = float(np.radians(cfg.min_tri_angle_deg))

    def solve(obs: list[tuple[int, int]]):
        """RANSAC triangulation of these observations -> (xyz, inlier observations) or None."""
        images = [rec.image(i) for i, _ in obs]
        uv = np.array([images[k].points2D[j].xy for k, (_, j) in enumerate(obs)])
        res = pycolmap.estimate_triangulation(
            uv, [im.cam_from_world() for im in images], [rec.camera(im.camera_id) for im in images], opts
        )
        if res is None:
            return None
        inl = np.asarray(res["inliers"], dtype=bool)
        return np.asarray(res["xyz"], dtype=np.float64), [o for o, ok in zip(obs, inl) if ok]

    radius_px_at_1m = _tolerance_px_at_1m(rec, cfg)

    def fits(xyz: np.ndarray, obs: list[tuple[int, int]], must: frozenset = frozenset()) -> bool:
        """Nearly every observation (`merge_fit_share`), and every one in the images `must`, reprojects
        within its tolerance: a share of the fruit's radius as it would look at the point's depth (at
        least `merge_min_px`). The centre of a box on any visible part of a fruit lies within its
        outline; a partly hidden fruit's box is small and off its centre, so the tolerance scales with
        the whole fruit, not with the box."""
        good = []
        for image_id, idx in obs:
            im = rec.image(image_id)
            uv = im.project_point(xyz)
            if uv is None:
                return False
            z = (im.cam_from_world() * xyz)[2]
            tol = max(cfg.merge_min_px, radius_px_at_1m[im.camera_id] / max(z, 1e-6))
            ok = np.linalg.norm(np.asarray(uv) - im.points2D[idx].xy) <= tol
            if not ok and image_id in must:
                return False
            good.append(ok)
        return sum(good) >= cfg.merge_fit_share * len(obs)

    box_angles, fruit_sr = _observation_angles(frames, rec)
    angular = {o: max(wh) for o, wh in box_angles.items()}  # the larger side
    prior = _DepthPrior(rec, angular, cfg)
    strong_deg = cfg.prior_below_deg if cfg.depth_prior else 0.0
    min_obs = cfg.min_observations
    if cfg.depth_prior:
        min_obs = min(min_obs, cfg.prior_min_observations)

    def angle(xyz: np.ndarray, obs: list[tuple[int, int]]) -> float:
        return _tri_angle_deg(np.array([rec.image(i).projection_center() for i, _ in obs]), xyz)

    def solve_strong(obs: list[tuple[int, int]], min_try: int):
        """RANSAC triangulation (tried on `min_try` or more observations) and whether it stands on its
        own: enough inliers whose rays meet at a wide enough angle."""
        got = solve(obs) if len(obs) >= min_try else None
        return got, got is not None and len(got[1]) >= cfg.min_observations and angle(*got) >= strong_deg

    def solve_any(obs: list[tuple[int, int]]):
        """(xyz, obs, used the prior): RANSAC triangulation; where the rays meet at a small angle, the
        prior-weighted solve."""
        got, strong = solve_strong(obs, 2)
        if strong:
            return got[0], got[1], False
        if not cfg.depth_prior:
            return None
        xyz = prior.solve(obs, None if got is None else got[0])
        return None if xyz is None else (xyz, obs, True)

    cands: list[dict] = []
    weak: list[tuple[tuple[str, int], list[tuple[int, int]], np.ndarray | None]] = []
    tried = 0
    for key in sorted(tracks):
        obs = tracks[key]
        if len(obs) < min_obs:
            continue
        tried += 1
        got, strong = solve_strong(obs, cfg.min_observations)
        if strong:
            cands.append({"keys": [key], "xyz": got[0], "obs": got[1], "prior": False})
        elif cfg.depth_prior and len(obs) >= cfg.prior_min_observations:
            weak.append((key, obs, None if got is None else got[0]))
    if cfg.depth_prior:
        wide = [(c["xyz"], c["obs"]) for c in cands if angle(c["xyz"], c["obs"]) >= cfg.calibrate_above_deg]
        prior.calibrate(wide)
        for key, obs, init in weak:
            xyz = prior.solve(obs, init)
            if xyz is not None and fits(xyz, obs):
                # placed along its rays to within the prior's spread: look that far for its other fragments
                reach = 3.0 * prior.sigma_log * prior.mean_depth(xyz, obs)
                cands.append({"keys": [key], "xyz": xyz, "obs": obs, "prior": True, "reach": reach})

    merges = (
        _merge_fragments(cands, solve_any, fits, cfg.merge_search_m, prior.reach)
        if cfg.merge_fragments
        else 0
    )

    point_key: dict[int, tuple[str, int]] = {}
    point_keys: dict[int, list[tuple[str, int]]] = {}
    prior_pids: set[int] = set()

    def add(c: dict) -> None:
        track = pycolmap.Track()
        for image_id, idx in c["obs"]:
            track.add_element(image_id, idx)
        pid = rec.add_point3D(c["xyz"], track)
        point_key[pid], point_keys[pid] = c["keys"][0], c["keys"]
        if c["prior"]:
            prior_pids.add(pid)

    for c in cands:
        if not c["prior"]:
            add(c)
    stats = {
        "tracks": len(tracks),
        "tried": tried,
        "triangulated": len(cands) + merges,
        "merged": merges,
        "depth_prior": sum(c["prior"] for c in cands),
        "depth_prior_scale": round(prior.scale, 4),
        "depth_prior_sigma_log": round(prior.sigma_log, 4),
    }

    if cfg.bundle_adjust and rec.num_points3D():
        bundle_adjust(rec, refine_poses=cfg.refine_poses)
    for c in cands:  # after bundle adjustment, which knows no depth prior and would undo it
        if c["prior"]:
            add(c)
    lm = _collect(rec, point_key, cfg, stats=stats, prior_pids=prior_pids, tol_1m=radius_px_at_1m)
    lm.merged_keys = [point_keys.get(pid, [k]) for pid, k in zip(lm.point_ids, lm.keys)]
    shares = [_seen_shares(rec, pid, box_angles, fruit_sr, cfg.fruit_radius_m) for pid in lm.point_ids]
    lm.seen_share = [box for box, _ in shares]
    lm.fruit_share = [fruit for _, fruit in shares]
    return lm


def _seen_shares(
    rec, pid: int, box_angles: dict, fruit_sr: dict, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """How much of the fruit each observation of point `pid` showed: its box area over the box of a
    whole fruit of `radius_m` at the point, and its fruit area over the whole fruit's image (NaN where
    not measured). A box tells the extent of what showed, the fruit pixels how much of it is fruit: a
    box on sunlit soil, or on a fruit behind a lattice of leaves, has little.

    A fruit off the optical axis images larger than pi (f r / z)^2: by 1 / cos(theta), its solid angle
    pi r^2 / d^2 spread over 1 / cos^3(theta) of image plane per steradian, with d = z / cos(theta).
    """
    p = rec.point3D(pid)
    box, fruit = [], []
    for el in p.track.elements:
        pc = rec.image(el.image_id).cam_from_world() * p.xyz
        z = pc[2]
        whole = (radius_m / z) ** 2 * np.linalg.norm(pc) / z  # (r / z)^2 / cos(theta), in rad^2
        key = (el.image_id, el.point2D_idx)
        w, h = box_angles[key]
        box.append(w * h / (4.0 * whole))
        fruit.append(fruit_sr[key] / (np.pi * whole) if key in fruit_sr else np.nan)
    return np.array(box), np.array(fruit)


def _merge_fragments(cands: list[dict], solve, fits, search_m: float, reach=lambda c: 0.0) -> int:
    """Join landmarks that are one fruit (a track broken by an id switch or an occlusion).

    `solve(obs)` gives (xyz, inlier obs, whether the depth prior placed it) or None.

    Two candidates nearer than `search_m` (or the reach of a depth-prior candidate, which is uncertain
    along its rays) are joined, nearest pairs first, when one point explains all their observations.
    In a frame that both saw, each box must fit: two boxes on one fruit (its halves either side of a
    leaf) are close enough for that, two fruit side by side are not. Returns the number of joins;
    `cands` is edited in place.
    """
    joins = 0
    while True:
        best = None
        xyz = np.array([c["xyz"] for c in cands]).reshape(-1, 3)
        if len(xyz) < 2:
            return joins
        d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
        r = np.array([max(search_m, reach(c)) for c in cands])
        iu = np.triu_indices(len(xyz), 1)
        order = np.argsort(d[iu], kind="stable")
        for o in order:
            i, j = int(iu[0][o]), int(iu[1][o])
            if d[i, j] > r.max():
                break
            if d[i, j] > max(r[i], r[j]):
                continue
            a, b = cands[i], cands[j]
            shared = frozenset({im for im, _ in a["obs"]} & {im for im, _ in b["obs"]})
            union = sorted(a["obs"] + b["obs"])
            got = solve(union)
            if got is None or len(got[1]) < len(union) or not fits(got[0], union, shared):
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


def _collect(
    rec,
    point_key: dict[int, tuple[str, int]],
    cfg: TriangulationConfig,
    stats: dict,
    prior_pids: set[int] = frozenset(),
    tol_1m: dict[int, float] | None = None,
):
    """Landmarks from the reconstruction's points, dropping the doubtful ones. `tol_1m` (per camera,
    from `_tolerance_px_at_1m`) is given when the scale is metric: then landmarks beyond `max_range_m`
    go, and the reprojection limit grows to the fit tolerance at the point's depth."""
    metric = tol_1m is not None
    rec.update_point_3d_errors()
    xyz, keys, n_obs, err, ang, pids = [], [], [], [], [], []
    for pid in sorted(rec.point3D_ids()):
        p = rec.point3D(pid)
        images = [rec.image(el.image_id) for el in p.track.elements]
        centres = np.array([im.projection_center() for im in images])
        depths = np.array([(im.cam_from_world() * p.xyz)[2] for im in images])
        depth_ok = bool(np.all(depths > 0))  # in front of every camera that saw it
        angle = _tri_angle_deg(centres, p.xyz)
        near = np.min(np.linalg.norm(centres - p.xyz, axis=1)) <= cfg.max_range_m if metric else True
        narrow = angle < cfg.min_tri_angle_deg and pid not in prior_pids  # the prior placed it, not parallax
        max_error = cfg.max_reproj_error_px
        if metric and depth_ok:  # a near fruit's boxes stray further from its centre (partly hidden)
            max_error = max(max_error, np.mean([tol_1m[im.camera_id] for im in images]) / depths.mean())
        if not depth_ok or not near or p.error > max_error or narrow:
            rec.delete_point3D(pid)
            continue
        xyz.append(p.xyz.copy())
        pids.append(pid)
        keys.append(point_key.get(pid, ("", -1)))
        n_obs.append(p.track.length())
        err.append(p.error)
        ang.append(angle)
    stats = dict(stats, landmarks=len(xyz))
    return Landmarks(
        np.array(xyz, dtype=np.float64).reshape(-1, 3),
        keys,
        np.array(n_obs, dtype=np.int64),
        np.array(err, dtype=np.float64),
        np.array(ang, dtype=np.float64),
        rec,
        pids,
        [[k] for k in keys],
        metric,
        stats,
    )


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
    point_key = {}
    for pid in rec.point3D_ids():
        el = rec.point3D(pid).track.elements[0]
        point_key[pid] = frames[el.image_id - 1].keys[el.point2D_idx]
    cfg_loose = TriangulationConfig(**{**cfg.__dict__, "min_tri_angle_deg": 0.0})
    lm = _collect(rec, point_key, cfg_loose, stats={"models": len(models)})
    return lm
