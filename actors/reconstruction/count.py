"""The post-flight count: detections -> ByteTrack -> COLMAP landmarks -> DBSCAN fruit -> trees.

Gets only what a real flight has (`FlightData`: frames, odometry, camera config, the mission's trees,
maybe recorded detections). `count_flight` is the one count: `canopy count`, the demo and the
reconstruction actor all call it. Its files (count.json, fruit.csv, ...) are written by `outputs.py`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from actors.messages import Detections, Odometry, Tracks
from actors.poses import PoseTrack
from actors.reconstruction.assign import assign_trees
from actors.reconstruction.cluster import Clusters, cluster_landmarks
from actors.reconstruction.evidence import fruit_evidence
from actors.reconstruction.flight_data import FlightData
from actors.reconstruction.frame_pass import frame_pass
from actors.reconstruction.refine_positions import OffsetCurve, PositionRefinementConfig, refine_positions
from actors.reconstruction.triangulate import (
    FrameObservations,
    Landmarks,
    TriangulationConfig,
    map_without_poses,
    triangulate_known_poses,
)
from actors.tracker.bytetrack import ByteTrackConfig
from actors.tracker.multi_camera import FRUIT_NESTED_SHARE, FRUIT_TRACKING, MultiCameraTracker, frame_rate_hz

Progress = Callable[[str, int, int], None]  # (stage, done, total)
DEFAULT_FRUIT_RADIUS_M = 0.04  # a flight whose mission names no fruit size: an apple, a walnut


class CountError(RuntimeError):
    """A count that could not be made (no frames, no detections and no detector, ...)."""


@dataclass(frozen=True)
class CountConfig:
    # typical fruit radius, the count's scale (depth prior, evidence, clustering); None: the one the
    # flight's mission names, else DEFAULT_FRUIT_RADIUS_M
    fruit_radius_m: float | None = None
    # DBSCAN neighbourhood in fruit radii: landmarks of one fruit lie up to about a radius apart (box
    # centres on its visible part stray from its centre), two fruit at least two radii (touching)
    eps_radii: float = 1.5
    class_ids: tuple[int, ...] | None = None  # detector classes that are fruit (None: all)
    tracker: ByteTrackConfig = FRUIT_TRACKING  # see multi_camera.py
    nested_share: float | None = FRUIT_NESTED_SHARE  # None: nested boxes are not merged
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    # A landmark counts once the flight has shown it as a fruit (evidence.py): two standard deviations
    # of its centre within the fruit's radius (`max_position_sigma_radii` 0.5), most views holding fruit
    # colour and boxes of one fruit's size. Chosen on tuning flights (seeds 1-5, true poses; 0.6-1.0
    # gained a little recall on some and lost more precision): looser let through landmarks placed
    # between two fruit or along the rays of one, tighter lost fruit seen from a short stretch of the
    # path. The colour test needs the images (`fruit_colour`); without them it passes.
    max_position_sigma_radii: float = 0.5
    fruit_colour: bool = True
    # the estimator's positions corrected from the fruit the first pass placed (refine_positions.py)
    positions: PositionRefinementConfig = field(default_factory=PositionRefinementConfig)
    tree_max_distance_m: float | None = None  # fruit further from every trunk count as tree -1
    pose_slack_ns: int = 50_000_000  # frames this far outside the odometry's span still get a pose


@dataclass
class CountResult:
    count: int
    fruit_xyz: np.ndarray  # (K, 3)
    fruit_tree: np.ndarray  # (K,)
    per_tree: dict[str, int]
    landmarks: Landmarks
    clusters: Clusters
    frames: int
    timings_s: dict[str, float]
    camera_centres: np.ndarray  # (F, 3) for plots
    stats: dict = field(default_factory=dict)
    # what the stages saw, per (camera, stamp): the boxes tracked, and the confirmed tracks' boxes
    detections: dict[tuple[str, int], Detections] = field(default_factory=dict)
    tracks: dict[tuple[str, int], Tracks] = field(default_factory=dict)
    # the poses the fruit were placed with: the flight's odometry, its positions corrected
    odometry: list[Odometry] = field(default_factory=list)

    def summary(self) -> dict:
        return {
            "count": int(self.count),
            "per_tree": self.per_tree,
            "frames": int(self.frames),
            "landmarks": int(len(self.landmarks)),
            "metric": bool(self.landmarks.metric),
            "fruit": [
                {"id": i, "position_m": [round(float(v), 4) for v in p], "tree": int(t)}
                for i, (p, t) in enumerate(zip(self.fruit_xyz, self.fruit_tree))
            ],
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "ms_per_100_frames": {
                k: round(1e5 * v / max(self.frames, 1), 1) for k, v in self.timings_s.items()
            },
            "stats": self.stats,
        }


def _noop(stage: str, done: int, total: int) -> None:
    pass


def run_tracker(
    flight: FlightData,
    detections: dict[tuple[str, int], Detections],
    config: CountConfig,
    progress: Progress = _noop,
) -> dict[tuple[str, int], Tracks]:
    """Every frame the detector saw through the tracker in time order, each camera at the rate its frames
    were detected; per frame, every confirmed track's box in it (`history`). A frame without detections
    was never looked at (the vehicle's detector drops frames it cannot keep up with): it is no evidence
    that its fruit were gone, so it is left out rather than tracked as empty."""
    frames = [f for f in flight.frames if (f.camera, f.stamp_ns) in detections]
    by_cam: dict[str, list[int]] = {}
    for f in frames:
        by_cam.setdefault(f.camera, []).append(f.stamp_ns)
    rates = {cam: frame_rate_hz(stamps) for cam, stamps in by_cam.items()}
    tracker = MultiCameraTracker(config.tracker, config.class_ids, config.nested_share, rates)
    n = len(frames)
    for k, f in enumerate(frames):
        tracker.update(detections[(f.camera, f.stamp_ns)])
        progress("tracker", k + 1, n)
    history = tracker.history()
    return {(f.camera, f.stamp_ns): history[(f.camera, f.stamp_ns)] for f in frames}


def frame_observations(
    flight: FlightData,
    tracks: dict[tuple[str, int], Tracks],
    use_poses: bool,
    slack_ns: int = 0,
    fruit_px: dict[tuple[str, int], np.ndarray] | None = None,
    poses: PoseTrack | None = None,
) -> list[FrameObservations]:
    """COLMAP images: one per frame with tracked boxes (and a pose when `use_poses`: from `poses`, else
    the flight's odometry), with each box's fruit pixels where `fruit_px` has them."""
    pose_track = (poses or flight.poses()) if use_poses else None
    out = []
    for f in flight.frames:
        t = tracks.get((f.camera, f.stamp_ns))
        if t is None or not len(t.track_ids):
            continue
        cam_from_world = None
        if pose_track is not None:
            if not pose_track.covers(f.stamp_ns, slack_ns):
                continue
            wc = pose_track.world_from_body(f.stamp_ns) @ np.asarray(
                flight.cameras[f.camera].body_from_camera
            )
            cam_from_world = np.linalg.inv(wc)
        b = t.boxes_xyxy.astype(np.float64)
        uv = np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2], axis=1)
        wh = np.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], axis=1)
        size = wh.mean(axis=1)
        keys = tuple((f.camera, int(i)) for i in t.track_ids)
        px = None if fruit_px is None else fruit_px.get((f.camera, f.stamp_ns))
        out.append(
            FrameObservations(
                f"{f.camera}/{f.stamp_ns}.png", f.camera, cam_from_world, keys, uv, size, wh, px, f.stamp_ns
            )
        )
    return out


def _triangulate(
    flight: FlightData,
    tracks: dict[tuple[str, int], Tracks],
    fruit_px: dict[tuple[str, int], np.ndarray] | None,
    cfg: CountConfig,
    workdir: str | Path | None,
) -> tuple[list[FrameObservations], Landmarks, list[Odometry]]:
    """Landmarks from the tracks, and the poses they were placed with: the recorded poses, their
    positions corrected from the fruit placed in each round before (refine_positions.py); without
    odometry, COLMAP's own map."""
    intrinsics = {n: c.intrinsics for n, c in flight.cameras.items()}
    if not flight.has_poses:
        if workdir is None:
            raise CountError("a flight without odometry needs a work directory for COLMAP's database")
        obs = frame_observations(flight, tracks, False)
        return obs, map_without_poses(obs, intrinsics, workdir, cfg.triangulation), []
    tri = replace(cfg.triangulation, fruit_radius_m=cfg.fruit_radius_m)  # the depth prior's radius
    track = flight.poses()
    stamps = np.array([f.stamp_ns for f in flight.frames], np.int64)
    curve = OffsetCurve.zero(int(stamps.min()), int(stamps.max()), cfg.positions.knot_s)
    rounds = []
    for k in range(cfg.positions.rounds + 1):
        poses = track.shifted(curve.at(track.t)) if k else track
        obs = frame_observations(flight, tracks, True, cfg.pose_slack_ns, fruit_px, poses)
        landmarks = triangulate_known_poses(obs, intrinsics, tri)
        if k == cfg.positions.rounds or not len(landmarks):
            break
        placed = fruit_evidence(landmarks, cfg.fruit_radius_m, cfg.max_position_sigma_radii).counted
        curve, fit = refine_positions(
            obs, landmarks, placed, intrinsics, curve, cfg.positions, cfg.fruit_radius_m
        )
        rounds.append(fit)
        if not fit["fitted"]:
            break
    landmarks.stats["position_refinement"] = rounds
    offsets = curve.at(np.array([o.stamp_ns for o in flight.odometry], np.int64))
    odometry = [replace(o, position_m=np.asarray(o.position_m) + d) for o, d in zip(flight.odometry, offsets)]
    return obs, landmarks, odometry


def _fruit(landmarks: Landmarks, cfg: CountConfig) -> tuple[Clusters, dict[str, int]]:
    """The landmarks the flight showed as fruit (evidence.py), clustered into fruit; and how many
    landmarks were left out, by reason."""
    if not landmarks.metric:  # unknown scale: no metric neighbourhood, so every landmark stands for one fruit
        k = len(landmarks)
        weights = landmarks.n_obs.astype(float)
        return Clusters(np.arange(k), landmarks.xyz.copy(), np.ones(k, np.int64), weights), {}
    ev = fruit_evidence(landmarks, cfg.fruit_radius_m, cfg.max_position_sigma_radii)
    kept = np.flatnonzero(ev.counted)
    got = cluster_landmarks(landmarks.xyz[kept], landmarks.n_obs[kept], cfg.fruit_radius_m, cfg.eps_radii)
    labels = np.full(len(landmarks), -1, np.int64)
    labels[kept] = got.labels
    return Clusters(labels, got.centres, got.sizes, got.weights), ev.summary()


def _trees(
    flight: FlightData, clusters: Clusters, metric: bool, cfg: CountConfig
) -> tuple[np.ndarray, dict[str, int]]:
    """Each fruit's tree (-1: none, or an unknown scale) and the count per tree, every mission tree listed."""
    trunks = {t.tree_id: t.trunk_xy_m for t in flight.trees}
    fruit_tree = (
        assign_trees(clusters.centres, trunks, cfg.tree_max_distance_m)
        if metric
        else np.full(len(clusters), -1, np.int64)
    )
    per_tree: dict[str, int] = {str(t.tree_id): 0 for t in flight.trees}
    for t in fruit_tree:
        per_tree[str(int(t))] = per_tree.get(str(int(t)), 0) + 1
    return fruit_tree, per_tree


def fruit_radius(cfg: CountConfig, flight: FlightData) -> float:
    """The count's fruit radius: the configuration's, else the one the flight's mission names, else the
    default."""
    return cfg.fruit_radius_m or flight.fruit_radius_m or DEFAULT_FRUIT_RADIUS_M


def count_flight(
    flight: FlightData,
    config: CountConfig | None = None,
    detect: Callable | None = None,
    progress: Progress = _noop,
    workdir: str | Path | None = None,
) -> CountResult:
    """The whole count. `detect` runs on the frames unless the flight recorded its detections."""
    cfg = config or CountConfig()
    radius = fruit_radius(cfg, flight)
    cfg = replace(cfg, fruit_radius_m=radius)
    if not flight.frames:
        raise CountError("the flight has no camera frames")
    if flight.detections is None and detect is None:
        raise CountError("the flight has no recorded detections and no detector model was given")
    # each frame read once: its detections (run, or recorded) and the fruit area of each box
    recorded = flight.detections is not None
    passed = frame_pass(
        flight, None if recorded else detect, cfg.fruit_colour, progress, cfg.tracker.track_thresh
    )
    detections = passed.detections
    timings: dict[str, float] = dict(passed.timings_s)  # stage timings; counting is offline, not on a clock
    t1 = time.perf_counter()
    tracks = run_tracker(flight, detections, cfg, progress)
    timings["tracker"] = time.perf_counter() - t1
    fruit_px = passed.tracked_fruit_px(tracks)

    t2 = time.perf_counter()
    progress("triangulation", 0, 1)
    obs, landmarks, odometry = _triangulate(flight, tracks, fruit_px, cfg, workdir)
    timings["triangulation"] = time.perf_counter() - t2
    progress("triangulation", 1, 1)

    t3 = time.perf_counter()
    clusters, left_out = _fruit(landmarks, cfg)
    timings["clustering"] = time.perf_counter() - t3

    fruit_tree, per_tree = _trees(flight, clusters, landmarks.metric, cfg)
    images = landmarks.reconstruction.images.values()
    centres = np.array([im.projection_center() for im in images]).reshape(-1, 3)
    stats = dict(landmarks.stats)
    stats["track_keys"] = int(len({k for o in obs for k in o.keys}))
    stats["images"] = int(len(obs))
    stats["fruit_colour"] = fruit_px is not None  # whether views were also judged by their fruit pixels
    stats["fruit_radius_m"] = radius
    stats["landmarks_not_counted"] = left_out  # by the first test of evidence.py each failed
    if passed.bands:  # the rows of each camera's frames the detector ran on (None: whole frames)
        stats["detector_rows"] = {cam: None if b is None else list(b) for cam, b in passed.bands.items()}
    return CountResult(
        count=int(len(clusters)),
        fruit_xyz=clusters.centres,
        fruit_tree=fruit_tree,
        per_tree=per_tree,
        landmarks=landmarks,
        clusters=clusters,
        frames=len(flight.frames),
        timings_s=timings,
        camera_centres=centres,
        stats=stats,
        detections=detections,
        tracks=tracks,
        odometry=odometry,
    )
