"""The whole system in simulation, one command: orchard, heights study, flight, count, report.

Stages, each timed (wall and CPU) and shown with a progress bar:

1. orchard: a small block of trees (block 0 of the study, so the mission's trees are the ones flown);
2. study: a small heights study (a few heights, one or two blocks, rigs front and side_pair) that
   picks the rig and height seeing the most fruit and writes the mission file for them;
3. flight: that mission flown in the simulator with every actor (rendered sensors, VIO, planner,
   controller, flight manager, MAVLink to the simulated flight controller), the mission's cameras
   rendered as RGB streams and everything recorded to ``flight.mcap``; with ``mqtt`` the flight's
   telemetry goes to a broker;
4. count: from the log alone (frames, odometry, camera config, the mission's trees): detector,
   ByteTrack, COLMAP, DBSCAN, trees. The simulation's truth (``truth.json``: the fruit table, each
   frame's fruit truth, the true poses) is used only afterwards, by the fair scorer: the fruit that must
   be counted, those that may be either way, the band between, and why each error happened;
5. report: ``summary.json``, ``paths.png``, ``landmarks.png``, ``count_vs_truth.png``, ``heights.png``
   and a self-contained ``report.html`` showing them.
"""

from __future__ import annotations

import base64
import html
import json
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from actors.detector.factory import FLIGHT_UPSCALE, default_model, flight_detector
from actors.messages import Detections
from actors.mission import Mission
from actors.reconstruction.count import CountConfig, CountError, count_flight
from actors.reconstruction.flight_data import TreeRef
from actors.reconstruction.flight_log import load_flight_log, load_flight_truth
from actors.reconstruction.outputs import tree_colour, write_outputs
from actors.recorder.live import LiveConfig
from actors.telemetry.mqtt import parse_broker
from actors.tracker.bytetrack import iou_matrix
from canopy.errors import UsageError
from canopy.scoring import depth_for, must_fruit, score_count
from canopy.sim_flight import (
    FlightOptions,
    Scene,
    add_flight_telemetry,
    nominal_duration_s,
    run_flight,
    write_truth,
)
from canopy.sim_flight import write_outputs as write_flight_outputs
from sim.orchard_gen import OrchardLayout
from sim.species import get_species
from sim.studies import (
    CameraConfig,
    HeightsConfig,
    OrchardConfig,
    block_seed,
    build_block,
    heights_block,
    run_blocks,
    write_heights,
)

RGB_HFOV_DEG = 90.0  # the D455 colour camera the simulated flight renders


class DemoError(RuntimeError):
    """A stage that could not run (the study found no mission, the log has no frames, ...)."""


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of one demo run; `quick()` is the CI version."""

    seed: int = 0
    layout: OrchardLayout = OrchardLayout(
        species="apple", rows=2, trees_per_row=3, tree_spacing_m=4.0, row_spacing_m=6.0
    )
    study_blocks: int = 2
    study_heights_m: tuple[float, ...] = (1.5, 2.0, 2.5, 3.0)
    study_rigs: tuple[str, ...] = ("front", "side_pair")
    study_step_m: float = 0.5
    rgb_width: int = 640  # the size the shipped detector learnt rendered fruit at (seen at 2x, below)
    rgb_height: int = 480
    # Counting tracks fruit from frame to frame: boxes of a few pixels must move less than their size
    # between frames, hence a slow flight and a higher frame rate than the suite's 5 Hz.
    rgb_rate_hz: float = 15.0
    max_speed_mps: float = 1.0
    max_depth_m: float = 5.0
    estimator: str = "vio"  # "truth" only when asked for explicitly
    detector: str = "model"  # "model" (models/fruit.onnx or `model`) or "ideal" (the renderer's boxes)
    model: str | None = None
    conf_threshold: float | None = None  # None: ByteTrack's low threshold (weak boxes keep tracks alive)
    detector_upscale: float = FLIGHT_UPSCALE  # frames are detected at twice their size: fruit are 5-15 px
    mqtt: str | None = None  # HOST[:PORT]
    foxglove: LiveConfig | None = None  # the flight's channels live to Foxglove
    record_stereo: bool = False  # the stereo pair in the log too (what `canopy bench onboard` replays)
    vehicle_id: str = "demo"
    quick: bool = False

    @classmethod
    def quick_config(cls, **kw) -> DemoConfig:
        base = dict(
            layout=replace(cls.layout, trees_per_row=1),
            study_blocks=1,
            study_heights_m=(1.5, 2.0),  # low: takeoff and landing are most of a short flight
            study_step_m=1.0,
            rgb_width=256,
            rgb_height=192,
            quick=True,
        )
        return cls(**{**base, **kw})

    @property
    def vfov_deg(self) -> float:
        """The vertical field of view of square pixels at the RGB size and horizontal field of view."""
        return float(
            np.degrees(2 * np.arctan(np.tan(np.radians(RGB_HFOV_DEG) / 2) * self.rgb_height / self.rgb_width))
        )


@dataclass
class StageTimes:
    """Wall and CPU seconds per stage (CPU time counts every thread of this process)."""

    stages: dict[str, dict[str, float]] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        w, c = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.stages[name] = {
                "wall_s": round(time.perf_counter() - w, 2),
                "cpu_s": round(time.process_time() - c, 2),
            }

    def total(self) -> dict[str, float]:
        return {
            "wall_s": round(sum(s["wall_s"] for s in self.stages.values()), 2),
            "cpu_s": round(sum(s["cpu_s"] for s in self.stages.values()), 2),
        }


Progress = Callable[..., Any]  # a rich Progress (or anything with add_task/update/advance)


# ----------------------------------------------------------------------------------------- stages
def heights_config(cfg: DemoConfig):

    return HeightsConfig(
        orchard=OrchardConfig(cfg.layout),
        camera=CameraConfig(
            hfov_deg=RGB_HFOV_DEG,
            vfov_deg=cfg.vfov_deg,
            width=cfg.rgb_width,
            height=cfg.rgb_height,
            max_depth_m=cfg.max_depth_m,
        ),
        seed=cfg.seed,
        blocks=cfg.study_blocks,
        step_m=cfg.study_step_m,
        heights_m=tuple(cfg.study_heights_m),
        rigs=tuple(cfg.study_rigs),
    )


def build_demo_orchard(cfg: DemoConfig):
    """The flown orchard: block 0 of the study (same parameters and seed, so the same trees)."""

    hc = heights_config(cfg)
    return build_block(hc.orchard, block_seed(hc.seed, 0))


def run_study(cfg: DemoConfig, out: Path, progress: Callable[[int, int], None] | None = None) -> dict:
    """The heights study into `out/study`; returns its summary and the chosen mission's path."""

    hc = heights_config(cfg)
    results = run_blocks(heights_block, hc, range(hc.blocks), progress=progress)
    study_dir = out / "study"
    summary = write_heights(study_dir, hc, results)
    rig = max(summary, key=lambda r: summary[r]["best_fraction"])
    return {
        "rig": rig,
        "height_m": summary[rig]["best_height_m"],
        "best_fraction": summary[rig]["best_fraction"],
        "blocks": hc.blocks,
        "heights_m": list(hc.heights_m),
        "rigs": summary,
        "mission": str(study_dir / "mission.json"),
        "plot": str(study_dir / "heights.png"),
    }


class _FlightWatch:
    """Shows the simulated time flown on a progress bar, from a thread (the flight runs in this one)."""

    def __init__(self, bar, task, limit_s: float) -> None:
        self.bar, self.task, self.limit_s = bar, task, limit_s
        self.world = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def attach(self, graph, parts: dict) -> None:
        self.world = parts["world"]
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.wait(0.5):
            if self.world is not None and self.bar is not None:
                self.bar.update(self.task, completed=min(self.world.sim_time_s, self.limit_s))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)


def add_telemetry(graph, cfg: DemoConfig):
    """The telemetry actor on the flight graph, to `cfg.mqtt` as vehicle `cfg.vehicle_id`."""
    return add_flight_telemetry(graph, cfg.mqtt, cfg.vehicle_id)


def publish_count(cfg: DemoConfig, counted: dict, stamp_ns: int) -> dict:
    """The final count on ``canopy/<vehicle_id>/count`` (QoS 1, retained), as the telemetry actor sends it."""
    import asyncio

    import aiomqtt

    host, port = parse_broker(cfg.mqtt)
    topic = f"canopy/{cfg.vehicle_id}/count"
    body = {
        "stamp_ns": int(stamp_ns),
        "count": counted["count"],
        "per_tree": counted["per_tree"],
        "final": True,
    }

    async def send() -> None:
        async with aiomqtt.Client(host, port, identifier=f"canopy-{cfg.vehicle_id}-count", timeout=5) as c:
            await c.publish(topic, json.dumps(body).encode(), qos=1, retain=True)

    try:
        asyncio.run(asyncio.wait_for(send(), 10.0))
    except (aiomqtt.MqttError, OSError, asyncio.TimeoutError) as exc:
        return {"topic": topic, "published": False, "error": f"{type(exc).__name__}: {exc}"}
    return {"topic": topic, "published": True}


def fly(cfg: DemoConfig, orchard, mission_path: Path, out: Path, bar=None) -> tuple[dict, dict]:
    """Fly the study's mission over the demo orchard with every actor; records `out/flight.mcap` and its
    truth, `out/truth.json`."""

    mission = Mission.load(mission_path)
    log = out / "flight.mcap"
    if log.exists():
        log.unlink()
    opts = FlightOptions(
        seed=cfg.seed,
        layout=cfg.layout,
        height_m=mission.height_m,
        rig=mission.rig,
        mission=str(mission_path),
        estimator=cfg.estimator,
        rgb=True,
        rgb_from_mission=True,
        rgb_rate_hz=cfg.rgb_rate_hz,
        max_speed_mps=cfg.max_speed_mps,
        record=str(log),
        record_stereo=cfg.record_stereo,
        live=cfg.foxglove,
    )
    limit_s = opts.time_factor * nominal_duration_s(mission, opts.max_speed_mps) + 5.0
    task = bar.add_task("flight (simulated s)", total=limit_s) if bar is not None else None
    watch = _FlightWatch(bar, task, limit_s)

    def extend(graph, parts: dict) -> None:
        if cfg.mqtt:
            parts["telemetry"] = add_telemetry(graph, cfg)
        watch.attach(graph, parts)

    try:
        summary, parts = run_flight(opts, Scene(orchard, mission, []), extend=extend)
    finally:
        watch.close()
    if bar is not None:
        bar.update(task, completed=summary["duration_s"], total=summary["duration_s"])
    if "telemetry" in parts:
        tel = parts["telemetry"]
        summary["telemetry"] = {
            "broker": cfg.mqtt,
            "vehicle_id": cfg.vehicle_id,
            "states_published": tel.published_states,
            **(tel.link.stats() if tel.link is not None else {}),
        }
    write_flight_outputs(out / "flight", summary, parts)
    shutil.copyfile(out / "flight" / "paths.png", out / "paths.png")
    write_truth(log, orchard, out / "truth.json")
    return summary, parts


def ideal_detections(frame_truth: list) -> dict:
    """The renderer's fruit boxes as detections (score 0.9, class 0): an ideal detector."""

    out = {}
    for ft in frame_truth:
        boxes = np.asarray(ft.boxes_xyxy, np.float32).reshape(-1, 4)
        out[(ft.camera, ft.stamp_ns)] = Detections(
            ft.stamp_ns,
            ft.camera,
            boxes,
            np.full(len(boxes), 0.9, np.float32),
            np.zeros(len(boxes), np.int32),
        )
    return out


def detection_quality(detections: dict, frame_truth: list, iou_min: float = 0.5) -> dict:
    """Per-frame boxes against the renderer's fruit boxes, one to one at IoU >= `iou_min`."""
    from scipy.optimize import linear_sum_assignment

    tp = n_det = n_truth = 0
    for ft in frame_truth:
        t = np.asarray(ft.boxes_xyxy, np.float64).reshape(-1, 4)
        d = detections.get((ft.camera, ft.stamp_ns))
        b = np.zeros((0, 4)) if d is None else np.asarray(d.boxes_xyxy, np.float64).reshape(-1, 4)
        n_det, n_truth = n_det + len(b), n_truth + len(t)
        if not len(b) or not len(t):
            continue
        iou = iou_matrix(b, t)
        r, c = linear_sum_assignment(-iou)
        tp += int((iou[r, c] >= iou_min).sum())
    frames = max(len(frame_truth), 1)
    return {
        "boxes_per_frame": round(n_det / frames, 2),
        "truth_boxes_per_frame": round(n_truth / frames, 2),
        "box_precision": round(tp / n_det, 3) if n_det else None,
        "box_recall": round(tp / n_truth, 3) if n_truth else None,
        "iou_min": iou_min,
    }


def _model_detector(cfg: DemoConfig, config, info: dict[str, Any]) -> Callable:
    """The ONNX detector's `detect` for the demo's frames; what it is goes into `info`."""

    conf = config.tracker.low_thresh if cfg.conf_threshold is None else cfg.conf_threshold
    try:
        model = Path(cfg.model) if cfg.model else default_model()
        yolo = flight_detector(model, conf, max(cfg.rgb_width, cfg.rgb_height), cfg.detector_upscale)
    except ValueError as exc:  # a missing or malformed model (ModelError), a bad upscale
        raise UsageError(str(exc)) from None
    info.update(model=str(model), conf_threshold=yolo.config.conf_threshold, input_hw=list(yolo.input_hw))
    return yolo.detect


def load_truth(out: Path):
    """The flight's simulation truth (`out/truth.json`, written by `fly`)."""

    truth = load_flight_truth(out / "truth.json")
    if truth is None:
        raise DemoError(f"{out}/truth.json: missing (the flight stage writes it)")
    return truth


def count(
    cfg: DemoConfig, truth, mission_path: Path, out: Path, bar=None, count_dir: str = "count"
) -> tuple[dict, dict]:
    """Count from the log alone into `out/count_dir`; then score against the flight's truth (`truth`,
    from `load_truth`), which counting never saw. Returns count.json's content and the arrays for the
    plots."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    tasks: dict[str, int] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if bar is None:
            return
        if stage not in tasks:
            tasks[stage] = bar.add_task(f"{count_dir}: {stage}", total=total)
        bar.update(tasks[stage], completed=done)

    log = out / "flight.mcap"
    mission = Mission.load(mission_path)
    t0 = time.perf_counter()
    progress("reading the log", 0, 1)
    flight = load_flight_log(log, TreeRef.from_mission(mission))
    progress("reading the log", 1, 1)
    read_s = time.perf_counter() - t0
    if not flight.frames:
        raise DemoError(f"{log}: the flight recorded no RGB frames")
    radius = get_species(cfg.layout.species).fruit.radius_m  # the species' typical fruit, not the fruit table
    config = CountConfig(fruit_radius_m=radius)
    detector: dict[str, Any] = {"kind": cfg.detector}
    timings: dict[str, float] = {"read_log": read_s}
    detect = None
    if cfg.detector == "ideal":
        t1 = time.perf_counter()
        flight.detections = ideal_detections(truth.frames)
        timings["detector"] = time.perf_counter() - t1
        detector["model"] = "the renderer's fruit boxes (FruitTruth), score 0.9"
    else:
        detect = _model_detector(cfg, config, detector)

    result = count_flight(flight, config, detect, progress)
    result.timings_s = {**timings, **result.timings_s}
    detector.update(detection_quality(result.detections, truth.frames))

    # Scoring, after the count, against the truth counting never saw.
    depth = depth_for(mission)
    scored = score_count(result, truth, depth, [t.tree_id for t in flight.trees])
    extra = {"flight": str(log), "detector": detector, "fruit_radius_m": radius, "score": scored}
    paths = write_outputs(result, out / count_dir, flight, extra)
    summary = json.loads(paths["count"].read_text())
    must = must_fruit(truth, depth)
    plot = dict(
        fruit_xyz=result.fruit_xyz,
        fruit_tree=result.fruit_tree,
        landmarks=result.landmarks.xyz,
        cameras=result.camera_centres,
        truth_xyz=truth.table.center_m[must],
        truth_tree=truth.table.tree_id[must],
        trees=[(t.tree_id, t.trunk_xy_m) for t in flight.trees],
    )
    return summary, plot


# ----------------------------------------------------------------------------------------- plots
def plot_landmarks(plot: dict, summary: dict, path: Path) -> None:
    """Top and side views: fruit found (coloured by tree), landmarks, the truth (rings), camera path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cams, lm = np.asarray(plot["cameras"]).reshape(-1, 3), np.asarray(plot["landmarks"]).reshape(-1, 3)
    fx, ft = np.asarray(plot["fruit_xyz"]).reshape(-1, 3), np.asarray(plot["fruit_tree"])
    tx = np.asarray(plot["truth_xyz"]).reshape(-1, 3)
    trunks = np.array([[x, y, 0.0] for _, (x, y) in plot["trees"]]).reshape(-1, 3)
    pts = np.vstack([cams, tx, trunks])  # the view: the flight, the truth and the trees
    lo, hi = (pts.min(axis=0) - 0.7, pts.max(axis=0) + 0.7) if len(pts) else (np.zeros(3), np.ones(3))
    lo[2] = min(lo[2], 0.0)
    spans = hi - lo
    fig, (top, side) = plt.subplots(
        2, 1, figsize=(10, 1.6 + 9.0 * (spans[1] + spans[2]) / spans[0]), sharex=True,
        gridspec_kw={"height_ratios": [spans[1], spans[2]]},
    )  # fmt: skip
    for ax, j, label in ((top, 1, "y across the rows (m)"), (side, 2, "z height (m)")):
        if len(cams):
            ax.plot(cams[:, 0], cams[:, j], ".", ms=2, c="0.6", label="camera positions (estimated)")
        if len(tx):
            ax.scatter(tx[:, 0], tx[:, j], s=46, facecolors="none", edgecolors="k", lw=0.7,
                       label=f"must be counted ({len(tx)}: clearly seen)")  # fmt: skip
        if len(lm):
            ax.scatter(lm[:, 0], lm[:, j], s=3, c="0.35", marker=".", label=f"landmarks ({len(lm)})")
        if len(fx):
            cols = np.array([tree_colour(int(t)) for t in ft]) / 255.0
            outside = int((np.any(fx < lo, axis=1) | np.any(fx > hi, axis=1)).sum())
            name = f"fruit counted ({len(fx)}, {outside} outside this view), coloured by tree"
            ax.scatter(fx[:, 0], fx[:, j], s=18, c=cols, edgecolors="k", lw=0.3, label=name)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for tid, (x, y) in plot["trees"]:
        top.plot(x, y, "+", c=tree_colour(int(tid)) / 255.0, ms=14, mew=2.5)
        top.annotate(f"tree {tid}", (x, y), textcoords="offset points", xytext=(6, 6), fontsize=8)
    for ax, j in ((top, 1), (side, 2)):  # equal scales, and limits that hold every tree and fruit
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[j], hi[j])
        ax.set_aspect("equal")
    top.legend(loc="upper right", fontsize=7, framealpha=0.9)
    side.set_xlabel("x along the rows (m)")
    kind = (summary.get("detector") or {}).get("kind", "model")
    sc = summary.get("score") or {}
    world = sc.get("world", {})
    fig.suptitle(
        f"fruit map ({kind} detector): {summary['count']} counted, band [{sc.get('must')}, "
        f"{sc.get('must', 0) + sc.get('either_way', 0)}]; as drawn (world frame) precision "
        f"{world.get('precision', 0):.2f}, recall {world.get('recall', 0):.2f}",
        fontsize=11,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _by_tree(score: dict, key: str) -> dict[int, int]:
    return {int(p["tree"]): int(p[key]) for p in score.get("per_tree", [])}


def plot_count_vs_truth(summary: dict, path: Path, ideal: dict | None = None) -> None:
    """Per tree: the band (must to must + either way), the count with the detector and with ideal boxes,
    and, faint, all the fruit the tree bears."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ideal = ideal if ideal and "error" not in ideal else None
    kind = (summary.get("detector") or {}).get("kind", "model")
    sc = summary.get("score") or {}
    must, either, on_tree = _by_tree(sc, "must"), _by_tree(sc, "either_way"), _by_tree(sc, "fruit_on_tree")
    series = [(f"counted ({kind} detector)", _by_tree(sc, "count"), "tab:blue")]
    if ideal:
        series.append(
            ("counted (ideal detector: renderer boxes)", _by_tree(ideal["score"], "count"), "tab:orange")
        )
    trees = sorted(must)
    x = np.arange(len(trees))
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(trees) + 3) + 3, 4.8))
    ax.bar(x, [on_tree[t] for t in trees], 0.9, color="0.94", edgecolor="0.8",
           label="fruit on the tree (all, most hidden)")  # fmt: skip
    ax.bar(x, [either[t] for t in trees], 0.9, bottom=[must[t] for t in trees], color="tab:green", alpha=0.3,
           edgecolor="tab:green", label="band: must to must + either way (a right count)")  # fmt: skip
    ax.hlines([must[t] for t in trees], x - 0.45, x + 0.45, colors="tab:green", lw=2)
    w = 0.6 / len(series)
    for i, (label, d, colour) in enumerate(series):
        bars = ax.bar(x + (i - (len(series) - 1) / 2) * w, [d.get(t, 0) for t in trees], w * 0.9,
                      color=colour, label=label)  # fmt: skip
        ax.bar_label(bars, fontsize=7)
    ax.set_xticks(x, [f"tree {t}" for t in trees])
    ax.set_ylabel("fruit")
    top = sc.get("must", 0) + sc.get("either_way", 0)
    title = f"count {summary['count']}, band [{sc.get('must')}, {top}]"
    title += f", {sc.get('trees_in_band')} of {sc.get('trees')} trees in band"
    if ideal:
        title += f"\nideal detector: count {ideal['count']}, {ideal['score']['trees_in_band']} trees in band"
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------------------- report
_FLIGHT_KEYS = (
    "collided", "verdict", "mission_complete", "within_time", "distance_m", "duration_s",
    "nominal_duration_s", "ate_rmse_m", "ate_max_m", "height_rmse_m", "min_clearance_m", "failsafe",
    "trace_digest", "wall_s", "realtime_factor",
)  # fmt: skip
_COUNT_KEYS = (
    "count", "per_tree", "score", "frames", "landmarks", "detector", "timings_s", "fruit_radius_m",
)  # fmt: skip
PLOTS = {
    "paths.png": "Planned (dashed), flown (blue, the simulator's truth) and estimated (red, what the "
    "vehicle flew on) paths, top and side views. Green discs are the trees from the mission file.",
    "landmarks.png": "The fruit map counting built from the log: COLMAP landmarks (grey dots) merged by "
    "DBSCAN into fruit (coloured by the tree they were assigned to), beside the fruit that must be counted "
    "(black rings: half the fruit or more in view, large enough and within the depth of view, in at least 3 "
    "frames). Top and side views, in the world frame (before the alignment the aligned score uses).",
    "landmarks_ideal.png": "The same map from the same log, tracker, triangulation and clustering, with "
    "ideal boxes (the renderer's fruit truth) in place of the detector: what counting does when detection "
    "is perfect. Offsets from the rings are the estimator's pose error carried into the map.",
    "count_vs_truth.png": "Count per tree against its band (green: from the fruit that must be counted to "
    "those plus the fruit only glimpsed, which may be counted either way; a count in the band is right), "
    "with the detector and, as a reference, with ideal boxes from the renderer through the same tracker, "
    "triangulation and clustering; the faint bar is every fruit the tree bears, most of which no camera on "
    "this path can see.",
    "heights.png": "The heights study: the fraction of the block's fruit seen against flight height, per "
    "rig (mean and spread over blocks); the star marks each rig's best height. The best rig and height "
    "were flown.",
}


def _fmt(v: Any, unit: str = "", digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def _count_cell(c: dict) -> str:
    """A count against its band, with both scores."""
    sc = c.get("score") or {}
    if not sc:
        return f"<b>{c.get('count')}</b> fruit (not scored)"
    must, either = sc["must"], sc["either_way"]
    w, a = sc["world"], sc["aligned"]
    return (
        f"<b>{c.get('count')}</b> fruit; band [{must}, {must + either}] (must {must}, either way {either}): "
        f"<b>{'in' if sc['in_band'] else 'outside'}</b>; {sc['trees_in_band']} of {sc['trees']} trees in "
        f"band; aligned precision {_fmt(a['precision'])}, recall {_fmt(a['recall'])} (ATE after the "
        f"alignment {_fmt(a.get('ate_rmse_m'), ' m')}); world precision {_fmt(w['precision'])}, recall "
        f"{_fmt(w['recall'])}; {sc['fruit_on_trees']} fruit on the trees"
    )


def _score_tables(count: dict, ideal: dict | None) -> str:
    """The error breakdown (cause -> number, after the alignment) and the band per tree, as HTML tables."""
    scored = [(label, c["score"]) for label, c in (("detector", count), ("ideal boxes", ideal))
              if c and "score" in c]  # fmt: skip
    if not scored:
        return ""
    head = "".join(f"<th>{html.escape(label)}</th>" for label, _ in scored)
    first = scored[0][1]["errors"]
    rows = [f"<tr><th>missed must fruit: {c.replace('_', ' ')}</th>"
            + "".join(f"<td>{s['errors']['missed_must'][c]}</td>" for _, s in scored) + "</tr>"
            for c in first["missed_must"]]  # fmt: skip
    rows += [f"<tr><th>extra estimate: {c.replace('_', ' ')}</th>"
             + "".join(f"<td>{s['errors']['unmatched_estimates'][c]}</td>" for _, s in scored) + "</tr>"
             for c in first["unmatched_estimates"]]  # fmt: skip
    rows.append("<tr><th>counted on the wrong tree</th>"
                + "".join(f"<td>{s['errors']['wrong_tree']}</td>" for _, s in scored) + "</tr>")  # fmt: skip
    errors = (
        "<h2>Why each error happened (after the trajectory alignment)</h2>"
        f'<table id="errors"><tr><th>cause</th>{head}</tr>{"".join(rows)}</table>'
    )
    others = [_by_tree(sc, "count") for _, sc in scored[1:]]
    per_tree = []
    for p in scored[0][1]["per_tree"]:
        cells = [p["tree"], p["must"], p["must"] + p["either_way"], p["count"]]
        cells += [o.get(p["tree"], 0) for o in others]
        cells += [p["fruit_on_tree"], "yes" if p["in_band"] else "no"]
        per_tree.append("<tr>" + "".join(f"<td>{v}</td>" for v in cells) + "</tr>")
    extra_head = "".join(f"<th>counted ({html.escape(label)})</th>" for label, _ in scored[1:])
    band = (
        "<h2>The band per tree</h2>"
        '<table id="band"><tr><th>tree</th><th>must</th><th>must + either way</th>'
        f"<th>counted ({html.escape(scored[0][0])})</th>{extra_head}<th>fruit on the tree</th>"
        f"<th>in band</th></tr>{''.join(per_tree)}</table>"
    )
    return errors + band


def write_report(out: Path, summary: dict) -> Path:
    """report.html: the key figures and every plot, embedded as base64 PNG (one self-contained file)."""
    st, fl, ct = summary.get("study", {}), summary.get("flight", {}), summary.get("count", {})
    det, orch = ct.get("detector") or {}, summary["orchard"]
    frac = st.get("best_fraction")
    seen = _fmt(None if frac is None else 100 * frac, "%")
    crash = "COLLISION" if fl.get("collided") else "no collision"
    rows = [
        ("Orchard", f"{orch['trees']} {orch['species']} trees in {orch['rows']} rows, {orch['fruit']} fruit"),
        ("Study choice", f"rig {st.get('rig')} at {_fmt(st.get('height_m'), ' m')} (sees {seen} of the "
                         "block's fruit in the visibility analysis)"),
        ("Flight", f"{crash}, mission complete: {_fmt(fl.get('mission_complete'))}; "
                   f"{_fmt(fl.get('distance_m'), ' m')} in {_fmt(fl.get('duration_s'), ' s')} simulated; "
                   f"estimator {summary['config']['estimator']}"),
        ("Estimate", f"ATE RMSE {_fmt(fl.get('ate_rmse_m'), ' m')}, height RMSE "
                     f"{_fmt(fl.get('height_rmse_m'), ' m')}, min clearance "
                     f"{_fmt(fl.get('min_clearance_m'), ' m')}"),
        ("Detector", f"{det.get('kind')}: {html.escape(str(det.get('model')))}; "
                     f"{_fmt(det.get('boxes_per_frame'))} boxes per frame vs "
                     f"{_fmt(det.get('truth_boxes_per_frame'))} true; box precision "
                     f"{_fmt(det.get('box_precision'))}, recall {_fmt(det.get('box_recall'))} (IoU 0.5)"),
    ]  # fmt: skip
    for label, c in (("Count", ct), ("Count, ideal detector", summary.get("count_ideal"))):
        if not c:
            continue
        if "error" in c:
            rows.append((label, f"FAILED: {html.escape(c['error'])}"))
            continue
        rows.append((label, _count_cell(c)))
    t = summary["timings_s"]
    stages = ", ".join(f"{k} {v['wall_s']:.0f} s" for k, v in t["stages"].items())
    total = t["total"]
    rows.append(("Time", f"{stages}; total {total['wall_s']:.0f} s wall, {total['cpu_s']:.0f} s CPU"))
    figures = []
    for name, caption in PLOTS.items():
        p = out / name
        if p.is_file():
            data = base64.b64encode(p.read_bytes()).decode("ascii")
            figures.append(
                f'<figure><img src="data:image/png;base64,{data}" alt="{name}" data-file="{name}">'
                f"<figcaption><b>{name}</b>: {html.escape(caption)}</figcaption></figure>"
            )
    table = "\n".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows)
    breakdown = _score_tables(ct, summary.get("count_ideal"))
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Canopy demo report</title>
<style>
body {{ font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin-bottom: 1.5em; }}
th, td {{ text-align: left; padding: 4px 12px; border-bottom: 1px solid #ddd; vertical-align: top; }}
th {{ white-space: nowrap; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #ccc; }}
figcaption {{ font-size: 0.9em; color: #444; }}
</style></head><body>
<h1>Canopy demo: plan, fly, count (simulation)</h1>
<p>Seed {summary["config"]["seed"]}{" (quick)" if summary["config"]["quick"] else ""}.
The count used only the flight log (frames, odometry, camera config, the mission's trees);
the orchard's fruit table was used afterwards, to score it.</p>
<table>{table}</table>
{breakdown}
{"".join(figures)}
<p>Files: summary.json, flight.mcap (open it in Foxglove), study/ (heights study and mission.json),
flight/ (flight summary), count/ (count.json, fruit.csv, landmarks.ply, model/ for the COLMAP GUI),
count_ideal/ (the same with ideal boxes), truth.json (the simulation's truth, for scoring only).</p>
</body></html>
"""
    path = out / "report.html"
    path.write_text(doc)
    return path


# ----------------------------------------------------------------------------------------- the run
def _log_stage(bar, times: StageTimes, name: str) -> None:
    t = times.stages[name]
    bar.console.log(f"{name}: {t['wall_s']:.1f} s ({t['cpu_s']:.1f} s CPU)")


def run_demo(cfg: DemoConfig, out: Path, console=None) -> dict:
    """Every stage; writes the report even when the flight collided or the count failed."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    out.mkdir(parents=True, exist_ok=True)
    times = StageTimes()
    summary: dict[str, Any] = {"config": asdict(cfg)}
    columns = (TextColumn("{task.description:<34}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as bar:

        def stage_done(name: str, task) -> None:
            bar.update(task, completed=1)
            bar.console.log(
                f"{name}: {times.stages[name]['wall_s']:.1f} s ({times.stages[name]['cpu_s']:.1f} s CPU)"
            )

        task = bar.add_task("orchard", total=1)
        with times.stage("orchard"):
            orchard = build_demo_orchard(cfg)
        summary["orchard"] = {
            "species": cfg.layout.species,
            "rows": cfg.layout.rows,
            "trees": len(orchard.trees),
            "fruit": int(len(orchard.fruit_id)),
            "faces": int(orchard.n_faces),
            "tree_spacing_m": cfg.layout.tree_spacing_m,
            "row_spacing_m": cfg.layout.row_spacing_m,
        }
        stage_done("orchard", task)

        task = bar.add_task("heights study (blocks)", total=cfg.study_blocks)
        with times.stage("study"):
            study = run_study(cfg, out, lambda done, total: bar.update(task, completed=done))
        shutil.copyfile(study["plot"], out / "heights.png")
        summary["study"] = study
        bar.console.log(
            f"study: rig {study['rig']} at {study['height_m']:g} m sees {100 * study['best_fraction']:.1f}%"
        )
        stage_done("study", task)

        with times.stage("flight"):
            flight, _parts = fly(cfg, orchard, Path(study["mission"]), out, bar)
        summary["flight"] = {k: flight.get(k) for k in (*_FLIGHT_KEYS, "telemetry") if k in flight}
        summary["flight"]["log"] = str(out / "flight.mcap")
        summary["flight"]["log_bytes"] = (out / "flight.mcap").stat().st_size
        bar.console.log(
            f"flight: {'COLLISION' if flight['collided'] else 'no collision'}, "
            f"complete {flight['mission_complete']}, {flight['duration_s']:.1f} s simulated, "
            f"ATE {flight['ate_rmse_m']}"
        )
        bar.console.log(
            f"flight: {times.stages['flight']['wall_s']:.1f} s ({times.stages['flight']['cpu_s']:.1f} s CPU)"
        )

        plot, plot_ideal = None, None
        mission = Path(study["mission"])
        truth = load_truth(out)
        with times.stage("count"):
            try:
                counted, plot = count(cfg, truth, mission, out, bar)
                summary["count"] = {k: counted.get(k) for k in _COUNT_KEYS}
                if cfg.mqtt:
                    stamp = int(round(flight["duration_s"] * 1e9))
                    summary["count"]["mqtt"] = publish_count(cfg, counted, stamp)
            except (CountError, DemoError, ValueError, RuntimeError) as exc:
                summary["count"] = {"error": f"{type(exc).__name__}: {exc}"}
        _log_stage(bar, times, "count")
        if cfg.detector != "ideal":  # the same pipeline on perfect boxes: what the detector costs
            with times.stage("count_ideal"):
                try:
                    ideal_cfg = replace(cfg, detector="ideal")
                    ideal, plot_ideal = count(ideal_cfg, truth, mission, out, bar, "count_ideal")
                    summary["count_ideal"] = {k: ideal.get(k) for k in _COUNT_KEYS}
                except (CountError, DemoError, ValueError, RuntimeError) as exc:
                    summary["count_ideal"] = {"error": f"{type(exc).__name__}: {exc}"}
            _log_stage(bar, times, "count_ideal")

        task = bar.add_task("report", total=1)
        with times.stage("report"):
            if plot_ideal is not None:
                plot_landmarks(plot_ideal, summary["count_ideal"], out / "landmarks_ideal.png")
            if plot is not None:
                plot_landmarks(plot, summary["count"], out / "landmarks.png")
                plot_count_vs_truth(summary["count"], out / "count_vs_truth.png", summary.get("count_ideal"))
            summary["plots"] = [p for p in PLOTS if (out / p).is_file()]
            summary["timings_s"] = {"stages": dict(times.stages), "total": times.total()}
            write_report(out, summary)
        bar.update(task, completed=1)
    summary["timings_s"] = {"stages": dict(times.stages), "total": times.total()}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default) + "\n")
    write_report(out, summary)  # again, with the report stage's own time
    return summary


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
