"""Flights on disk for counting: a flight directory (defined here) or an MCAP flight log (the recorder's).

A flight directory::

    flight.json        {"schema": "canopy.flight/1",
                        "cameras":  [{"name", "width", "height", "fx", "fy", "cx", "cy",
                                      "distortion": [k1, k2, p1, p2, k3], "body_from_camera": 4x4}],
                        "frames":   [{"stamp_ns", "camera", "image": "frames/left/000001.png"}],
                        "odometry": [{"stamp_ns", "position_m": [x, y, z], "orientation_wxyz": [w, x, y, z]}],
                        "trees":    [{"id", "trunk_m": [x, y], "row", "index"}]}
    detections.json    optional: [{"stamp_ns", "camera", "boxes": [[x1, y1, x2, y2, score, class_id]]}]
    truth.json         simulation only, never read by counting: {"fruit": [{"id", "center_m", "radius_m",
                        "tree"}], "frames": [{"stamp_ns", "camera", "fruit_ids": [...],
                        "boxes_xyxy": [[x1, y1, x2, y2]], "visible_ids", "visible_share", "disc_px",
                        "range_m"}], "odometry": [{"stamp_ns", "position_m"}]}
                       (fruit_ids and their boxes: fruit >= 25% visible; the visible_* lists: every fruit
                       with a visible pixel; older files hold fruit_ids only, and no odometry)

Intrinsics follow OpenCV (pixel centres at integers); boxes are continuous pixels. Lengths in metres,
world frame x along the rows, y across, z up; body FLU; camera OpenCV axes.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from actors.messages import CameraIntrinsics, Detections, FruitTruth, Odometry, RgbFrame
from actors.mission import Mission, MissionError
from actors.reconstruction.flight_data import CameraInfo, FlightData, FrameRef, TreeRef
from actors.reconstruction.score import FlightTruth, FruitTable
from actors.recorder.codec import type_name

SCHEMA = "canopy.flight/1"
_RGB, _DETECTIONS, _ODOMETRY = (type_name(t) for t in (RgbFrame, Detections, Odometry))


class FlightFormatError(ValueError):
    """A flight directory or log that cannot be read; the message names the file and the field."""


def _get(d: Any, key: str, where: str):
    if not isinstance(d, dict) or key not in d:
        raise FlightFormatError(f"{where}: missing {key!r}")
    return d[key]


def _read_png(path: Path):
    def load() -> np.ndarray:
        import cv2

        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FlightFormatError(f"{path}: not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    return load


def load_flight(path: str | Path, trees: list[TreeRef] | None = None) -> FlightData:
    """A flight directory (with flight.json) or an MCAP log file."""
    path = Path(path)
    if path.is_dir():
        return load_flight_dir(path, trees)
    if path.is_file() and path.suffix == ".mcap":
        return load_flight_log(path, trees)
    raise FlightFormatError(f"{path}: expected a flight directory with flight.json or an .mcap flight log")


def load_flight_dir(path: str | Path, trees: list[TreeRef] | None = None) -> FlightData:
    root = Path(path)
    meta_path = root / "flight.json"
    if not meta_path.is_file():
        raise FlightFormatError(
            f"{root}: no flight.json (expected a flight directory, see `canopy count -h`)"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise FlightFormatError(f"{meta_path}: not JSON ({exc})") from None
    where = str(meta_path)
    if meta.get("schema") != SCHEMA:
        raise FlightFormatError(f"{where}: schema is {meta.get('schema')!r}; expected {SCHEMA!r}")
    cameras = {}
    for i, c in enumerate(_get(meta, "cameras", where)):
        w = f"{where}: cameras[{i}]"
        intr = CameraIntrinsics(
            int(_get(c, "width", w)),
            int(_get(c, "height", w)),
            float(_get(c, "fx", w)),
            float(_get(c, "fy", w)),
            float(_get(c, "cx", w)),
            float(_get(c, "cy", w)),
            tuple(float(v) for v in c.get("distortion", (0.0,) * 5)),
        )
        bfc = np.array(c.get("body_from_camera", np.eye(4).tolist()), dtype=np.float64)
        if bfc.shape != (4, 4):
            raise FlightFormatError(f"{w}.body_from_camera: expected a 4x4 matrix, got shape {bfc.shape}")
        cameras[str(_get(c, "name", w))] = CameraInfo(str(c["name"]), intr, bfc)
    frames = []
    for i, f in enumerate(_get(meta, "frames", where)):
        w = f"{where}: frames[{i}]"
        img = f.get("image")
        frames.append(
            FrameRef(
                int(_get(f, "stamp_ns", w)),
                str(_get(f, "camera", w)),
                _read_png(root / img) if img else None,
                img or "",
            )
        )
    odom = []
    for i, o in enumerate(meta.get("odometry", [])):
        w = f"{where}: odometry[{i}]"
        p = np.array(_get(o, "position_m", w), dtype=np.float64)
        q = np.array(_get(o, "orientation_wxyz", w), dtype=np.float64)
        if p.shape != (3,) or q.shape != (4,):
            raise FlightFormatError(f"{w}: expected position_m [x, y, z] and orientation_wxyz [w, x, y, z]")
        odom.append(Odometry(int(_get(o, "stamp_ns", w)), p, q, np.zeros(3), np.zeros(3), source="recorded"))
    tree_refs = (
        trees
        if trees is not None
        else [
            TreeRef(
                int(_get(t, "id", f"{where}: trees[{i}]")),
                tuple(map(float, _get(t, "trunk_m", f"{where}: trees[{i}]"))),
                int(t.get("row", -1)),
                int(t.get("index", -1)),
            )
            for i, t in enumerate(meta.get("trees", []))
        ]
    )
    detections = None
    det_path = root / "detections.json"
    if det_path.is_file():
        detections = {}
        for i, d in enumerate(json.loads(det_path.read_text())):
            w = f"{det_path}: [{i}]"
            rows = np.array(_get(d, "boxes", w), dtype=np.float64).reshape(-1, 6)
            det = Detections(
                int(_get(d, "stamp_ns", w)),
                str(_get(d, "camera", w)),
                rows[:, :4].astype(np.float32),
                rows[:, 4].astype(np.float32),
                rows[:, 5].astype(np.int32),
            )
            detections[(det.camera, det.stamp_ns)] = det
    try:
        return FlightData(cameras, frames, odom, tree_refs, detections)
    except ValueError as exc:
        raise FlightFormatError(f"{where}: {exc}") from None


def _has_chunk_index(path: Path) -> bool:
    """Whether the log was closed with its summary (chunk index), so frames can be read back one by one."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - a log cut short has no footer: read it in one pass instead
        return False
    return summary is not None and bool(summary.chunk_indexes)


def _log_image(path: Path, topic: str, log_ns: int, stamp_ns: int, camera: str, decoder):
    """A loader that reads one frame's image back from a closed log through its chunk index."""

    def load() -> np.ndarray:
        from mcap.reader import make_reader

        with open(path, "rb") as fh:
            for schema, channel, rec in make_reader(fh).iter_messages(
                topics=[topic], start_time=log_ns, end_time=log_ns + 1
            ):
                if rec.publish_time != max(0, stamp_ns):
                    continue
                msg = decoder.decode(schema, channel, rec.data, f"{path}: topic {topic} at log time {log_ns}")
                if isinstance(msg, RgbFrame) and msg.camera == camera and msg.stamp_ns == stamp_ns:
                    return msg.image
        raise FlightFormatError(f"{path}: frame {camera}/{stamp_ns} is no longer in the log")

    return load


def _log_images(path: Path, where: dict[tuple[str, int], tuple[str, int]]):
    """`FlightData.image_stream` for a closed log, given each frame's (topic, log time): one pass over its
    camera topics, each chunk read once and only the asked-for frames decoded (a frame read back through
    the chunk index alone costs its whole chunk)."""
    shared = Counter(where.values())

    def stream(frames: Sequence[FrameRef]) -> Iterator[tuple[FrameRef, np.ndarray]]:
        from actors.recorder.reader import LogReader

        wanted: dict[tuple[str, int], dict[tuple[str, int], FrameRef]] = {}
        for f in frames:
            wanted.setdefault(where[(f.camera, f.stamp_ns)], {})[(f.camera, f.stamp_ns)] = f
        for raw in LogReader(path, {topic for topic, _ in where.values()}).raw():
            if not wanted:
                return
            here = wanted.get((raw.topic, raw.log_ns))
            if here is None or raw.type_name != _RGB:
                continue
            if shared[(raw.topic, raw.log_ns)] > 1:  # frames of several cameras at one time on one topic
                head = raw.decode(arrays=False)
                if (head.camera, head.stamp_ns) not in here:
                    continue
            msg = raw.decode()
            f = here.pop((msg.camera, msg.stamp_ns), None)
            if not here:
                del wanted[(raw.topic, raw.log_ns)]
            if f is not None:
                yield f, msg.image
        if wanted:
            camera, stamp = next(iter(next(iter(wanted.values()))))
            raise FlightFormatError(f"{path}: frame {camera}/{stamp} is no longer in the log")

    return stream


def load_flight_log(path: str | Path, trees: list[TreeRef] | None = None) -> FlightData:
    """An MCAP flight log from the recorder: RgbFrame, Detections and Odometry messages.

    Odometry on the simulator's `/truth` topic is not what the vehicle knew, so it is left out. From a
    closed log (footer and chunk index written) no image is decoded here: each is read back when it is
    asked for (`FlightData.images` in one pass over the log), so a long flight never holds its images
    in memory; a log cut short (no index) keeps them. Messages of other types are not decoded. Without
    `trees`, the trees of the mission the log recorded it flew (metadata `canopy`, key `mission`), if any.
    """
    from actors.recorder.reader import LogReader
    from actors.recorder.records import RecordDecoder

    decoder = RecordDecoder()  # one for every frame's loader: the schemas are parsed once
    path = Path(path)
    reader = LogReader(path)
    cameras: dict[str, CameraInfo] = {}
    frames, odom, dets, where = [], [], {}, {}
    indexed = _has_chunk_index(path)
    for raw in reader.raw():
        if raw.type_name == _RGB:
            msg = raw.decode(arrays=not indexed)
            if msg.camera not in cameras:
                cameras[msg.camera] = CameraInfo(msg.camera, msg.intrinsics, np.asarray(msg.body_from_camera))
            load = (
                _log_image(path, raw.topic, raw.log_ns, msg.stamp_ns, msg.camera, decoder)
                if indexed
                else (lambda image=msg.image: image)
            )
            frames.append(FrameRef(msg.stamp_ns, msg.camera, load, f"{msg.camera}/{msg.stamp_ns}"))
            where[(msg.camera, msg.stamp_ns)] = (raw.topic, raw.log_ns)
        elif raw.type_name == _DETECTIONS:
            msg = raw.decode()
            dets[(msg.camera, msg.stamp_ns)] = msg
        elif raw.type_name == _ODOMETRY and raw.topic != "/truth":
            odom.append(raw.decode())
    mission = _recorded_mission(path, reader.metadata.get("canopy", {}))
    if trees is None:
        trees = TreeRef.from_mission(mission) if mission is not None else []
    stream = _log_images(path, where) if indexed else None
    radius = mission.fruit_radius_m if mission is not None else None
    return FlightData(cameras, frames, odom, list(trees), dets or None, radius, image_stream=stream)


def _recorded_mission(path: Path, meta: dict[str, str]) -> Mission | None:
    """The mission a log's metadata names, if any."""
    if "mission" not in meta:
        return None
    try:
        return Mission.from_dict(json.loads(meta["mission"]))
    except (json.JSONDecodeError, MissionError) as exc:
        raise FlightFormatError(f"{path}: metadata canopy.mission: {exc}") from None


def save_flight_dir(
    path: str | Path,
    flight: FlightData,
    write_images: bool = True,
    truth: tuple[FruitTable, list[FruitTruth]] | None = None,
) -> Path:
    """Write `flight` (and, in simulation, its truth) as a flight directory."""
    import cv2

    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    frames = []
    for k, f in enumerate(flight.frames):
        entry: dict[str, Any] = {"stamp_ns": int(f.stamp_ns), "camera": f.camera}
        if write_images and f.load is not None:
            rel = f"frames/{f.camera}/{k:06d}.png"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / rel), cv2.cvtColor(f.image(), cv2.COLOR_RGB2BGR))
            entry["image"] = rel
        frames.append(entry)
    cams = []
    for c in flight.cameras.values():
        i = c.intrinsics
        cams.append(
            {
                "name": c.name,
                "width": i.width,
                "height": i.height,
                "fx": i.fx,
                "fy": i.fy,
                "cx": i.cx,
                "cy": i.cy,
                "distortion": list(i.distortion),
                "body_from_camera": np.asarray(c.body_from_camera).tolist(),
            }
        )
    meta = {
        "schema": SCHEMA,
        "cameras": cams,
        "frames": frames,
        "odometry": [
            {
                "stamp_ns": int(o.stamp_ns),
                "position_m": np.asarray(o.position_m).tolist(),
                "orientation_wxyz": np.asarray(o.orientation_wxyz).tolist(),
            }
            for o in flight.odometry
        ],
        "trees": [
            {"id": t.tree_id, "trunk_m": list(t.trunk_xy_m), "row": t.row, "index": t.index}
            for t in flight.trees
        ],
    }
    (root / "flight.json").write_text(json.dumps(meta))
    if flight.detections is not None:
        rows = [
            {
                "stamp_ns": int(d.stamp_ns),
                "camera": d.camera,
                "boxes": [
                    [*map(float, b), float(s), int(c)] for b, s, c in zip(d.boxes_xyxy, d.scores, d.class_ids)
                ],
            }
            for d in flight.detections.values()
        ]
        (root / "detections.json").write_text(json.dumps(rows))
    if truth is not None:
        table, frame_truth = truth
        (root / "truth.json").write_text(json.dumps(truth_to_dict(table, frame_truth)))
    return root


def truth_to_dict(
    table: FruitTable, frame_truth: list[FruitTruth], odometry: list[Odometry] | None = None
) -> dict:
    """truth.json's content: the fruit table, each frame's FruitTruth and, if given, the true poses."""
    frames = []
    for ft in frame_truth:
        entry: dict[str, Any] = {
            "stamp_ns": int(ft.stamp_ns),
            "camera": ft.camera,
            "fruit_ids": np.asarray(ft.fruit_ids).tolist(),
            "boxes_xyxy": np.asarray(ft.boxes_xyxy, dtype=np.float64).reshape(-1, 4).tolist(),
        }
        for name in _VISIBLE_FIELDS:
            value = getattr(ft, name)
            if value is not None:
                entry[name] = np.asarray(value).tolist()
        frames.append(entry)
    out: dict[str, Any] = {
        "fruit": [
            {"id": int(i), "center_m": np.asarray(c).tolist(), "radius_m": float(r), "tree": int(t)}
            for i, c, r, t in zip(table.fruit_id, table.center_m, table.radius_m, table.tree_id)
        ],
        "frames": frames,
    }
    if odometry is not None:
        out["odometry"] = [
            {"stamp_ns": int(o.stamp_ns), "position_m": np.asarray(o.position_m, dtype=np.float64).tolist()}
            for o in odometry
        ]
    return out


_VISIBLE_FIELDS = ("visible_ids", "visible_share", "disc_px", "range_m")
_VISIBLE_DTYPES = {"visible_ids": np.int64}


def load_truth(path: str | Path) -> tuple[FruitTable, list[np.ndarray]] | None:
    """Simulation truth of a flight directory (truth.json): the fruit table and each frame's fruit ids
    (those >= 25% visible), or None when there is none."""
    got = load_flight_truth(path)
    return None if got is None else (got.table, [np.asarray(f.fruit_ids) for f in got.frames])


def load_flight_truth(path: str | Path) -> FlightTruth | None:
    """All of truth.json (a flight directory's, or the file itself), or None when there is none."""
    p = Path(path) / "truth.json" if Path(path).is_dir() else Path(path)
    if not p.is_file():
        return None
    where = str(p)
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise FlightFormatError(f"{where}: not JSON ({exc})") from None
    fruit = _get(d, "fruit", where)
    table = FruitTable(
        np.array([f["id"] for f in fruit], dtype=np.int64),
        np.array([f["center_m"] for f in fruit], dtype=np.float64).reshape(-1, 3),
        np.array([f["radius_m"] for f in fruit], dtype=np.float64),
        np.array([f["tree"] for f in fruit], dtype=np.int64),
    )
    frames = []
    for i, f in enumerate(_get(d, "frames", where)):
        w = f"{where}: frames[{i}]"
        ids = np.array(_get(f, "fruit_ids", w), dtype=np.int64)
        boxes = np.array(f.get("boxes_xyxy", []), dtype=np.float64).reshape(-1, 4)
        if "boxes_xyxy" not in f:  # an older file: ids without boxes
            boxes = np.full((len(ids), 4), np.nan)
        vis = {
            k: (np.array(f[k], dtype=_VISIBLE_DTYPES.get(k, np.float64)) if k in f else None)
            for k in _VISIBLE_FIELDS
        }
        lengths = {len(v) for v in vis.values() if v is not None}
        if len(boxes) != len(ids) or len(lengths) > 1:
            raise FlightFormatError(f"{w}: fruit_ids and boxes_xyxy, or the visible_* lists, differ in size")
        frames.append(FruitTruth(int(_get(f, "stamp_ns", w)), str(_get(f, "camera", w)), ids, boxes, **vis))
    odometry = None
    if "odometry" in d:
        odometry = []
        for i, o in enumerate(d["odometry"]):
            w = f"{where}: odometry[{i}]"
            pos = np.array(_get(o, "position_m", w), dtype=np.float64)
            if pos.shape != (3,):
                raise FlightFormatError(f"{w}.position_m: expected [x, y, z]")
            stamp, still = int(_get(o, "stamp_ns", w)), np.zeros(3)
            odometry.append(Odometry(stamp, pos, np.array([1.0, 0, 0, 0]), still, still, source="truth"))
    return FlightTruth(table, frames, odometry)


def load_log_truth(path: str | Path) -> tuple[list[FruitTruth], list[Odometry]]:
    """The simulator's FruitTruth messages and true poses (the `/truth` topic) from an MCAP flight log."""
    from actors.recorder.reader import read_log

    frames, odometry = [], []
    for topic, msg in read_log(path):
        if isinstance(msg, FruitTruth):
            frames.append(msg)
        elif isinstance(msg, Odometry) and topic == "/truth":
            odometry.append(msg)
    return frames, odometry
