"""The vehicle counts its own flight: a real `canopy daemon` flies against `canopy fc --pty` with a rendered
orchard video as its RGB camera and the shipped ONNX detector; after landing it counts from its own
MCAP log (a child process at nice 19), writes count.json beside the log and publishes the final count to
a real mosquitto broker (QoS 1, retained). The count equals `canopy count` on the same log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from actors.messages import CameraIntrinsics
from sim.orchard_gen import OrchardLayout, build_orchard
from sim.render import Renderer, look_at

sys.path.insert(0, os.path.dirname(__file__))
from fc_process import FcProcess, Reaper, command, daemon, listen, phase, vehicle_file  # noqa: E402
from mosquitto import Broker  # noqa: E402

W, H = 320, 240
RANGE_M = 2.0  # from the camera to the trunk
RATE_HZ = 5.0
GROUND_S = 10.0  # seconds of the video that show the tree from the ground
CLIMB_S = 20.0  # then grey while the vehicle arms and climbs (at its height well before the end, loaded too)
HOLD_S = 8.0  # then the tree from the height it hovers at
HOLD_M = 1.0  # the mission's height: the vehicle climbs this far and hovers there (paused)


def _orchard_video(path: Path) -> Path:
    """An MJPG video file at RATE_HZ, its time line the vehicle's from the camera's opening: one small
    orange tree seen from RANGE_M in front of it, rendered by the simulator, while the vehicle waits on
    the ground (GROUND_S); grey while it climbs (CLIMB_S: a picture that does not move with the camera
    would not fit it); the tree again from HOLD_M higher while it hovers there (HOLD_S); grey after
    (the landing). Each fruit is thus seen from two places a metre apart, the parallax the count's
    evidence needs: from one place its depth is only the box size's guess."""
    orch = build_orchard(
        OrchardLayout(species="orange", rows=1, trees_per_row=1, jitter_m=0.0), 0, height_m=2.5,
        trunk_height_m=0.6, fruit_count=40, leaf_density=0.15, ground_margin_m=3.0,
    )  # fmt: skip
    tx, ty = orch.trees[0].trunk_xy
    renderer = Renderer(orch, threads=1)
    intr = CameraIntrinsics.from_fov(W, H, 90.0)

    def view(z: float) -> np.ndarray:
        image = renderer.render_rgb(look_at([tx - RANGE_M, ty, z], [tx, ty, z]), intr).image
        return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)

    grey = np.full((H, W, 3), 128, np.uint8)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), RATE_HZ, (W, H))
    parts = ((view(1.0), GROUND_S), (grey, CLIMB_S), (view(1.0 + HOLD_M), HOLD_S), (grey, 200.0))
    for frame, seconds in parts:
        for _ in range(int(seconds * RATE_HZ)):
            vw.write(frame)
    vw.release()
    return path


def _mission(tmp_path: Path) -> Path:
    cam = {
        "name": "front", "hfov_deg": 90, "vfov_deg": 74, "width": W, "height": H, "max_depth_m": 6.0,
        "body_from_camera": [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]],
    }  # fmt: skip
    mission = {
        "schema": "canopy.mission/1",
        "frame": "world",
        "origin": {"position_m": [0, 0, 0], "yaw_rad": 0.0},
        "height_m": HOLD_M,
        "rig": "front",
        "cameras": [cam],
        "waypoints_m": [[0, 0, HOLD_M], [-20, 0, HOLD_M]],  # away from the tree (it is paused first)
        "trees": [
            {"id": 0, "row": 0, "index": 0, "trunk_m": [RANGE_M + 0.1, 0.0]},
            {"id": 1, "row": 0, "index": 1, "trunk_m": [RANGE_M + 6.0, 0.0]},
        ],
    }
    p = tmp_path / "mission.json"
    p.write_text(json.dumps(mission))
    return p


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_daemon_lands_counts_its_log_and_publishes_the_final_count(tmp_path):
    with Reaper() as reap, FcProcess("--pty", duration_s=360, odometry_hz=30) as fc, Broker() as broker:
        mission = _mission(tmp_path)
        rgb = {"video_file": _orchard_video(tmp_path / "orchard.avi"), "width": W, "height": H,
               "rate_hz": RATE_HZ, "intrinsics": CameraIntrinsics.from_fov(W, H, 90.0)}  # fmt: skip
        cfg = vehicle_file(tmp_path, fc, broker, mission, rgb=rgb)
        events = listen(reap, broker, "canopy/test-01/events", 360)
        states = listen(reap, broker, "canopy/test-01/state", 360)
        counts = listen(reap, broker, "canopy/test-01/count", 360)
        log = tmp_path / "logs" / "flight.mcap"
        vehicle = reap(daemon(cfg, log, {**os.environ, "CANOPY_TEST_TOKEN": "s3cret"}))
        states.wait(lambda _line: True, 60, "the first state message")
        # on the ground, at rest in front of the tree: the first frames the count triangulates
        events.wait(lambda ln: '"kind":"camera_open"' in ln, 30, "the camera open")
        opened = time.monotonic()
        time.sleep(GROUND_S + 1.0)  # the ground's part of the video has played before the vehicle moves
        # the preview during the flight: tracks confirmed so far, per tree, not final
        preview = json.loads(counts.wait(lambda ln: '"final":false' in ln, 10, "a preview").split(" ", 1)[1])
        command(broker, "test-01", "start")
        events.wait(phase("takeoff: armed in offboard"), 60, "takeoff")
        events.wait(phase("mission"), 30, "the mission height")
        command(broker, "test-01", "pause")  # hover where it is, in front of the tree
        events.wait(phase("paused"), 10, "the pause")
        hold = opened + GROUND_S + CLIMB_S
        assert time.monotonic() < hold, "the vehicle reached its height after the video's climb ended"
        time.sleep(hold + HOLD_S + 1.0 - time.monotonic())  # the second view has played while it hovered
        vehicle.send_signal(signal.SIGINT)
        out, err = vehicle.communicate(timeout=240)
        assert vehicle.returncode == 0, err
        # a subscriber that connects after the daemon has gone still gets the final count: retained
        late = subprocess.run(
            ["mosquitto_sub", "-h", "127.0.0.1", "-p", str(broker.port), "-t", "canopy/test-01/count",
             "-q", "1", "-C", "1", "-W", "5", "-F", "%q %r %p"],
            capture_output=True, text=True, timeout=15,
        )  # fmt: skip
        counted_events = [ln for ln in events.lines if '"source":"reconstruction"' in ln]
    summary = json.loads(out)
    assert summary["stop"] == "landed", summary
    assert "counting from" in err
    got = summary["count"]
    assert got is not None and "error" not in got, (got, err[-3000:])
    count_json = log.with_name("flight.count") / "count.json"
    assert got["count_json"] == str(count_json) and count_json.is_file()
    on_board = json.loads(count_json.read_text())
    assert on_board["count"] == got["count"] > 0, on_board
    # the published final count: QoS 1, retained, final, with the log and count.json it came from
    qos, retained, payload = late.stdout.strip().split(" ", 2)
    assert (qos, retained) == ("1", "1"), late.stdout
    final = json.loads(payload)
    assert final["final"] is True and final["count"] == got["count"]
    assert final["per_tree"] == on_board["per_tree"] and sum(final["per_tree"].values()) == got["count"]
    assert final["log"] == str(log) and final["count_json"] == str(count_json)
    assert isinstance(final["stamp_ns"], int)
    assert preview["count"] > 0 and preview["per_tree"]["0"] > 0 and set(preview["per_tree"]) >= {"0", "1"}
    assert "log" not in preview
    assert counted_events and "counted" in counted_events[-1]
    # the same count from `canopy count` on the daemon's log
    r = subprocess.run(
        [sys.executable, "-m", "canopy", "count", str(log), "--mission", str(mission), "--out",
         str(tmp_path / "recount")],
        capture_output=True, text=True, timeout=180, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    again = json.loads((tmp_path / "recount" / "count.json").read_text())
    assert again["count"] == on_board["count"] and again["per_tree"] == on_board["per_tree"]
    assert np.allclose(
        [f["position_m"] for f in again["fruit"]], [f["position_m"] for f in on_board["fruit"]]
    )
