"""The post-flight count: detections -> ByteTrack -> COLMAP landmarks -> DBSCAN fruit -> trees.

Gets only what a real flight has (`FlightData`: frames, odometry, camera config, the mission's trees,
maybe recorded detections). `write_outputs` writes count.json, fruit.csv, landmarks.ply, the COLMAP
model folder (`model/`, open it in the COLMAP GUI) and a top view coloured by tree (top_view.png).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from actors.messages import Detections, Tracks
from actors.reconstruction.assign import assign_trees
from actors.reconstruction.cluster import Clusters, cluster_landmarks, seen_views
from actors.reconstruction.flight import FlightData
from actors.reconstruction.fruit_pixels import flight_fruit_pixels
from actors.reconstruction.triangulate import (
    FrameObservations,
    Landmarks,
    TriangulationConfig,
    map_without_poses,
    triangulate_known_poses,
)
from actors.tracker.bytetrack import ByteTrackConfig, ByteTracker, nested_duplicates

Progress = Callable[[str, int, int], None]  # (stage, done, total)


class CountError(RuntimeError):
    """A count that could not be made (no frames, no detections and no detector, ...)."""


@dataclass(frozen=True)
class CountConfig:
    fruit_radius_m: float = 0.04  # typical fruit radius: sets the DBSCAN neighbourhood and the scoring gate
    # DBSCAN neighbourhood in fruit radii: landmarks of one fruit lie up to about a radius apart (box
    # centres on its visible part stray from its centre), two fruit at least two radii (touching)
    eps_radii: float = 1.5
    class_ids: tuple[int, ...] | None = None  # detector classes that are fruit (None: all)
    # Buffered IoU: fruit boxes are a few pixels and move about their size per frame. The high/low split
    # sits lower than ByteTrack's 0.5 (tuned for pedestrians), and IoU is not weighted by the score:
    # the detector scores correct boxes on 5-15 px rendered fruit at 0.2-0.5 (median 0.33), so 0.5 would
    # start almost no track and a fused cost would match almost none (demo flight: 190 vs 250 counted
    # of 264 with fusion on and off).
    tracker: ByteTrackConfig = field(
        default_factory=lambda: ByteTrackConfig(
            match_buffer=0.3, track_thresh=0.3, new_track_margin=0.05, fuse_score=False
        )
    )
    nested_share: float | None = 0.6  # boxes this much inside a better one are the same fruit (None: off)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    # A fruit counts once views show enough of it: `min_seen_views` views whose box is at least
    # `min_seen_share` of the whole fruit's box there (larger off the optical axis, as the fruit's image
    # is: triangulate._seen_shares). The simulator's truth counts a fruit seen when 25% of its disc
    # shows in 3 frames; a disc fills pi/4 of its box, so 0.25 * 4 / pi = 0.32. The detector also finds
    # fruit through gaps in the leaves (a tenth showing) that this leaves out.
    min_seen_views: int = 3
    min_seen_share: float = 0.32
    # ... and whose fruit pixels (a colour model learnt from the flight's confident boxes, rim and
    # lattice pixels counted by their share of fruit: fruit_pixels.py) are at least `min_seen_fruit_share`
    # of the whole fruit's image: a box on sunlit soil shows none (issue 6 (a) with the shipped
    # detector: the one extra, 13 -> 12). The truth's 0.25 times what this measure reads near it on
    # rendered flights (1.1-1.2 times the truth for fruit 20-40% visible: the nominal radius, residual
    # rim colour). Needs the images; without them the box alone decides.
    fruit_colour: bool = True
    min_seen_fruit_share: float = 0.30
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
    # what the stages saw, per (camera, stamp), for tracing errors in simulation
    detections: dict[tuple[str, int], Detections] | None = None
    tracks: dict[tuple[str, int], Tracks] | None = None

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


def run_detector(
    flight: FlightData, detect: Callable, progress: Progress = _noop
) -> dict[tuple[str, int], Detections]:
    """`detect(rgb) -> (boxes, scores, class_ids)` on every frame."""
    out = {}
    n = len(flight.frames)
    for k, f in enumerate(flight.frames):
        boxes, scores, cls = detect(f.image())
        out[(f.camera, f.stamp_ns)] = Detections(f.stamp_ns, f.camera, boxes, scores, cls)
        progress("detector", k + 1, n)
    return out


def _frame_rate_hz(stamps: list[int]) -> float:
    if len(stamps) < 2:
        return 30.0
    dt = float(np.median(np.diff(np.array(stamps, dtype=np.int64)))) / 1e9
    return 1.0 / dt if dt > 0 else 30.0


def run_tracker(
    flight: FlightData,
    detections: dict[tuple[str, int], Detections],
    config: ByteTrackConfig,
    class_ids: tuple[int, ...] | None = None,
    progress: Progress = _noop,
    nested_share: float | None = None,
) -> dict[tuple[str, int], Tracks]:
    """One ByteTracker per camera over its frames in time order; frames without detections are empty.

    Returns, per frame, every confirmed track's box in it, including each track's first frame (when
    ByteTrack holds it unconfirmed): for triangulation every observation counts.
    """
    by_cam: dict[str, list[int]] = {}
    for f in flight.frames:
        by_cam.setdefault(f.camera, []).append(f.stamp_ns)
    trackers = {}
    for cam, stamps in by_cam.items():
        cfg = ByteTrackConfig(**{**asdict(config), "frame_rate_hz": _frame_rate_hz(stamps)})
        trackers[cam] = ByteTracker(cfg)
    n = len(flight.frames)
    for k, f in enumerate(flight.frames):
        det = detections.get((f.camera, f.stamp_ns))
        if det is None:
            boxes, scores = np.zeros((0, 4)), np.zeros(0)
        else:
            keep = np.ones(len(det.scores), bool) if class_ids is None else np.isin(det.class_ids, class_ids)
            boxes, scores = det.boxes_xyxy[keep], det.scores[keep]
            if nested_share is not None and len(scores) > 1:
                keep = nested_duplicates(boxes, scores, nested_share)
                boxes, scores = boxes[keep], scores[keep]
        trackers[f.camera].update(boxes, scores)
        progress("tracker", k + 1, n)
    rows: dict[tuple[str, int], list[tuple[int, np.ndarray, float]]] = {}
    for cam, tracker in trackers.items():
        stamps = by_cam[cam]
        for t in tracker.confirmed:
            for frame_id, box, score in t.history:
                rows.setdefault((cam, stamps[frame_id - 1]), []).append((t.track_id, box, score))
    out = {}
    for f in flight.frames:
        r = sorted(rows.get((f.camera, f.stamp_ns), []), key=lambda x: x[0])
        out[(f.camera, f.stamp_ns)] = Tracks(
            f.stamp_ns,
            f.camera,
            np.array([x[0] for x in r], dtype=np.int64),
            np.array([x[1] for x in r], dtype=np.float32).reshape(-1, 4),
            np.array([x[2] for x in r], dtype=np.float32),
        )
    return out


def frame_observations(
    flight: FlightData,
    tracks: dict[tuple[str, int], Tracks],
    use_poses: bool,
    slack_ns: int = 0,
    fruit_px: dict[tuple[str, int], np.ndarray] | None = None,
) -> list[FrameObservations]:
    """COLMAP images: one per frame with tracked boxes (and a pose when `use_poses`), with each box's
    fruit pixels where `fruit_px` has them."""
    pose_track = flight.poses() if use_poses else None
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
                f"{f.camera}/{f.stamp_ns}.png", f.camera, cam_from_world, keys, uv, size, wh, px
            )
        )
    return out


def count_flight(
    flight: FlightData,
    config: CountConfig | None = None,
    detect: Callable | None = None,
    progress: Progress = _noop,
    workdir: str | Path | None = None,
) -> CountResult:
    """The whole count. `detect` runs on the frames unless the flight recorded its detections."""
    cfg = config or CountConfig()
    if not flight.frames:
        raise CountError("the flight has no camera frames")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()  # stage timings for the report; counting is offline, not on a clock
    if flight.detections is not None:
        detections = flight.detections
    elif detect is not None:
        detections = run_detector(flight, detect, progress)
        timings["detector"] = time.perf_counter() - t0
    else:
        raise CountError("the flight has no recorded detections and no detector model was given")
    t1 = time.perf_counter()
    tracks = run_tracker(flight, detections, cfg.tracker, cfg.class_ids, progress, cfg.nested_share)
    timings["tracker"] = time.perf_counter() - t1
    fruit_px = None
    if cfg.fruit_colour and flight.has_images:
        t_px = time.perf_counter()
        progress("fruit pixels", 0, 1)
        fruit_px = flight_fruit_pixels(flight.frames, detections, tracks)
        timings["fruit_pixels"] = time.perf_counter() - t_px
        progress("fruit pixels", 1, 1)

    t2 = time.perf_counter()
    progress("triangulation", 0, 1)
    if flight.has_poses:
        obs = frame_observations(flight, tracks, True, cfg.pose_slack_ns, fruit_px)
        tri = replace(cfg.triangulation, fruit_radius_m=cfg.fruit_radius_m)  # the depth prior's radius
        landmarks = triangulate_known_poses(obs, {n: c.intrinsics for n, c in flight.cameras.items()}, tri)
    else:
        if workdir is None:
            raise CountError("a flight without odometry needs a work directory for COLMAP's database")
        obs = frame_observations(flight, tracks, False)
        landmarks = map_without_poses(
            obs, {n: c.intrinsics for n, c in flight.cameras.items()}, workdir, cfg.triangulation
        )
    timings["triangulation"] = time.perf_counter() - t2
    progress("triangulation", 1, 1)

    t3 = time.perf_counter()
    if landmarks.metric:
        clusters = cluster_landmarks(landmarks.xyz, landmarks.n_obs, cfg.fruit_radius_m, cfg.eps_radii)
        seen = seen_views(
            clusters,
            landmarks.seen_share,
            cfg.min_seen_share,
            fruit_share=landmarks.fruit_share,
            min_fruit_share=cfg.min_seen_fruit_share,
        )
        glimpsed = int(np.sum(seen < cfg.min_seen_views))  # reported: fruit seen, but never well enough
        clusters = clusters.subset(seen >= cfg.min_seen_views)
    else:  # unknown scale: no metric neighbourhood, so every landmark stands for one fruit
        glimpsed = 0
        k = len(landmarks)
        clusters = Clusters(
            np.arange(k), landmarks.xyz.copy(), np.ones(k, np.int64), landmarks.n_obs.astype(float)
        )
    timings["clustering"] = time.perf_counter() - t3

    trunks = {t.tree_id: t.trunk_xy_m for t in flight.trees}
    fruit_tree = (
        assign_trees(clusters.centres, trunks, cfg.tree_max_distance_m)
        if landmarks.metric
        else np.full(len(clusters), -1, np.int64)
    )
    per_tree: dict[str, int] = {str(t.tree_id): 0 for t in flight.trees}
    for t in fruit_tree:
        per_tree[str(int(t))] = per_tree.get(str(int(t)), 0) + 1
    centres = np.array([im.projection_center() for im in landmarks.reconstruction.images.values()]).reshape(
        -1, 3
    )
    stats = dict(landmarks.stats)
    stats["track_keys"] = int(len({k for o in obs for k in o.keys}))
    stats["images"] = int(len(obs))
    stats["fruit_colour"] = fruit_px is not None  # whether views were also judged by their fruit pixels
    stats["glimpsed_not_counted"] = glimpsed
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
    )


# ------------------------------------------------------------------------------------------ outputs

_TREE_COLOURS = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)


def tree_colour(tree_id: int) -> np.ndarray:
    return np.array([60, 60, 60], np.uint8) if tree_id < 0 else _TREE_COLOURS[tree_id % len(_TREE_COLOURS)]


def write_outputs(
    result: CountResult, out_dir: str | Path, flight: FlightData, extra: dict | None = None
) -> dict[str, Path]:
    """count.json, fruit.csv, landmarks.ply, model/ (COLMAP), top_view.png; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rec = result.landmarks.reconstruction
    labels = result.clusters.labels
    landmark_tree = np.where(labels >= 0, result.fruit_tree[np.maximum(labels, 0)], -1) if len(labels) else []
    for pid, tree in zip(sorted(rec.point3D_ids()), landmark_tree):
        rec.point3D(pid).color = tree_colour(int(tree))
    model_dir = out / "model"
    model_dir.mkdir(exist_ok=True)
    rec.write(str(model_dir))
    rec.export_PLY(str(out / "landmarks.ply"))
    with open(out / "fruit.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["fruit", "x_m", "y_m", "z_m", "tree", "landmarks", "observations"])
        for i, (p, t) in enumerate(zip(result.fruit_xyz, result.fruit_tree)):
            w.writerow(
                [
                    i,
                    *(f"{v:.4f}" for v in p),
                    int(t),
                    int(result.clusters.sizes[i]),
                    int(result.clusters.weights[i]),
                ]
            )
    summary = result.summary()
    summary.update(extra or {})
    (out / "count.json").write_text(json.dumps(summary, indent=1))
    plot_top_view(result, flight, out / "top_view.png")
    return {
        "count": out / "count.json",
        "fruit": out / "fruit.csv",
        "ply": out / "landmarks.ply",
        "model": model_dir,
        "plot": out / "top_view.png",
    }


def plot_top_view(
    result: CountResult, flight: FlightData, path: Path, truth_xyz: np.ndarray | None = None
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    if len(result.camera_centres):
        c = result.camera_centres
        ax.plot(c[:, 0], c[:, 1], ".", ms=2, color="0.6", label="camera positions")
    if len(result.landmarks.xyz):
        ax.scatter(
            result.landmarks.xyz[:, 0],
            result.landmarks.xyz[:, 1],
            s=4,
            c="0.3",
            marker=".",
            label="landmarks",
        )
    if len(result.fruit_xyz):
        cols = np.array([tree_colour(int(t)) for t in result.fruit_tree]) / 255.0
        ax.scatter(
            result.fruit_xyz[:, 0],
            result.fruit_xyz[:, 1],
            s=28,
            c=cols,
            edgecolors="k",
            linewidths=0.4,
            label=f"fruit ({result.count})",
        )
    for t in flight.trees:
        ax.plot(*t.trunk_xy_m, "k+", ms=12, mew=2)
        ax.annotate(
            f"tree {t.tree_id}: {result.per_tree.get(str(t.tree_id), 0)}",
            t.trunk_xy_m,
            textcoords="offset points",
            xytext=(6, 6),
            fontsize=8,
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x along the rows (m)")
    ax.set_ylabel("y across the rows (m)")
    ax.set_title(f"fruit count {result.count}, coloured by tree (top view)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
