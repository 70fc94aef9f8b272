"""`canopy bench onboard`: a tiny recorded flight through the vehicle graph on the wall clock."""

from __future__ import annotations

import json
import os

import numpy as np

import actors.messages as M
from actors.mission import CameraSettings, Mission, MissionTree
from actors.recorder.mcap_writer import McapLogWriter
from actors.recorder.reader import log_info
from canopy.cli import main

SECONDS = 1.0


def _mission() -> Mission:
    cam = CameraSettings("front", 90.0, 65.0, 160, 120, 5.0, tuple(tuple(r) for r in np.eye(4)))
    return Mission(
        waypoints_m=np.array([[0.0, 0.0, 2.0], [5.0, 0.0, 2.0]]),
        height_m=2.0,
        rig="front",
        cameras=[cam],
        trees=[MissionTree(0, 0, 0, (2.0, 3.0))],
    )


def write_flight(path, stereo: bool = True, cameras: tuple[str, ...] = ("rgb",)) -> None:
    """A vehicle at rest before a textured wall 3 m away: IMU 400 Hz, stereo and depth 15 Hz, RGB 5 Hz
    from each of `cameras`."""
    rng = np.random.default_rng(0)
    intr = M.CameraIntrinsics.from_fov(160, 120, 80.0)
    texture = (rng.random((120, 200)) * 255).astype(np.uint8)
    disparity = round(intr.fx * 0.095 / 3.0)
    records = []
    for k in range(int(SECONDS * 400)):
        t = int(k * 2.5e6)
        records.append(("/imu", M.ImuSample(t, np.array([0.0, 0.0, 9.81]), np.zeros(3)), t))
    for k in range(int(SECONDS * 15)):
        t = int(k * 1e9 / 15)
        left, right = texture[:, 20:180].copy(), texture[:, 20 + disparity : 180 + disparity].copy()
        if stereo:
            records.append(("/stereo", M.StereoFrame(t, left, right, intr, 0.095), t))
        records.append(("/depth", M.DepthFrame(t, np.full((120, 160), 3.0, np.float32), intr), t))
    for k in range(int(SECONDS * 5)):
        t = int(k * 2e8)
        for cam in cameras:
            records.append((f"/{cam}", M.RgbFrame(t, "front", np.dstack([texture[:, :160]] * 3), intr), t))
    records.sort(key=lambda r: r[2])
    log = McapLogWriter(path, fsync=False, metadata={"mission": json.dumps(_mission().to_dict())})
    log.write_many(records)
    log.close()


def test_bench_onboard_replays_every_frame_and_writes_the_figures(tmp_path, capsys):
    flight, out = tmp_path / "flight.mcap", tmp_path / "onboard.json"
    write_flight(flight)
    cores_before = os.sched_getaffinity(0)
    counts = {t: i.count for t, i in log_info(flight)[0].items()}
    assert main(["bench", "onboard", str(flight), "--speed", "0.25", "--cores", "1", "--json", str(out)]) == 0
    f = json.loads(out.read_text())
    for key in ("estimator_p99_ms", "planner_p99_ms", "detector_fps", "stale_estimate_failsafe", "actors"):
        assert key in f
    # every recorded frame reached its actor's queue; each was taken, dropped, or is the last one queued
    for stream, cap in (("imu", 256), ("stereo", 2), ("depth", 1)):
        sent, taken, dropped = (f[f"{stream}_{k}"] for k in ("sent", "taken", "dropped"))
        assert sent == counts[f"/{stream}"], stream
        assert sent - cap <= taken + dropped <= sent, stream
    assert f["imu_dropped"] == 0  # 2.5 s of IMU queue at a quarter speed, even on a loaded machine
    assert f["cores"] == 1
    assert isinstance(f["stale_estimate_failsafe"], bool)
    for key in ("estimator_p99_ms", "planner_p99_ms"):  # a latency, measured inside the run
        # None: no output in this short replay (a starved machine); the bench prints "-" for it
        assert f[key] is None or 0 < f[key] < f["wall_s"] * 1000, key
    assert os.sched_getaffinity(0) == cores_before  # the pin ends with the run
    assert 0 < f["detector_fps"] <= 5 * 0.25 * 1.2  # at most the replayed RGB rate
    assert f["actors"]["recorder"]["cpu_s_per_s"] > 0  # it writes to disk, sends nothing
    for name in ("estimator", "planner", "controller", "manager", "detector", "preview"):
        a = f["actors"][name]
        assert a["cpu_s_per_s"] >= 0 and a["outputs"] > 0, name
        assert a["p50_ms"] <= a["p95_ms"] <= a["p99_ms"], name
    assert f["actors"]["estimator"]["cpu_s_per_s"] > 0
    assert "estimator p99" in capsys.readouterr().out


def test_bench_onboard_refuses_a_log_without_the_stereo_pair(tmp_path, capsys):
    flight = tmp_path / "flight.mcap"
    write_flight(flight, stereo=False)
    assert main(["bench", "onboard", str(flight)]) == 2
    err = capsys.readouterr().err
    assert "/stereo" in err and "--record-stereo" in err and "Traceback" not in err
    assert main(["bench", "onboard"]) == 2
    assert "FLIGHT" in capsys.readouterr().err


def test_bench_onboard_records_every_camera_of_a_rig_and_previews_the_first(tmp_path):
    from canopy.bench.onboard import build

    flight = tmp_path / "flight.mcap"
    write_flight(flight, cameras=("rgb_right", "rgb_left"))
    graph, source = build(flight, 1.0, tmp_path)
    feeds = {(c.src, c.dst) for c in graph.connections}
    assert ("replay.rgb_left", "detector.frames") in feeds
    assert ("replay.rgb_right", "detector.frames") not in feeds
    assert {("replay.rgb_left", "recorder.rgb_left"), ("replay.rgb_right", "recorder.rgb_right")} <= feeds
    assert {"/rgb_left", "/rgb_right"} <= set(source.infos)
