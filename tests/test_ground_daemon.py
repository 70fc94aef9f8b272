"""The ground station commanding a real vehicle: `canopy daemon` flying against `canopy fc --pty`, a real
mosquitto between them. A land sent with the wrong token is refused and the station prints the vehicle's
reason; `canopy ground send start` takes it off; the Textual UI's `l` then `y` lands it, and the
vehicle's flight manager, PX4's land mode and the flight log all agree."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(__file__))
from mosquitto import Broker  # noqa: E402
from test_daemon import _above, _Lines, _phase, write_config, write_mission  # noqa: E402

from actors.recorder.reader import LogReader  # noqa: E402
from canopy.ground import link as ground_link  # noqa: E402
from canopy.ground.tui import GroundApp  # noqa: E402

VEHICLE = "gs-01"


def _secret(path: Path, value: str) -> Path:
    path.write_text(value)
    path.chmod(0o600)
    return path


def _ground(*args: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "canopy", "ground", *args], capture_output=True, text=True, timeout=40, env=env
    )


async def _operate(port: int, token: str, events: _Lines, states: _Lines, send) -> tuple[list, list[str]]:
    """As an operator would: the UI open, the vehicle in its table; a land with last year's token from a
    script (refused, on the ground), then `start` from a script; once it climbs, `l` then `y` in the UI."""
    app = GroundApp(ground_link.Broker("127.0.0.1", port), token, ack_timeout_s=15)
    async with app.run_test(size=(160, 30)) as pilot:
        table = app.table
        deadline = time.monotonic() + 60
        while table.row_count == 0 and time.monotonic() < deadline:
            await pilot.pause(0.05)
        # one after the other: a second python starting while the vehicle arms can starve it on a busy machine
        results = [await asyncio.to_thread(send, "land", "old"), await asyncio.to_thread(send, "start", "ok")]
        await asyncio.to_thread(events.wait, _phase("takeoff: armed in offboard"), 40, "takeoff")
        await asyncio.to_thread(states.wait, _above(0.5), 30, "a climb above 0.5 m")
        await pilot.press("l", "y")
        deadline = time.monotonic() + 20
        while not app.acks and time.monotonic() < deadline:
            await pilot.pause(0.05)
        return results, [line.split(" ", 1)[1] for line in app.log_view.lines]


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_ground_station_lands_the_daemon_and_shows_a_refusal(tmp_path):
    fc = subprocess.Popen(
        [sys.executable, "-m", "canopy", "fc", "--pty", "--duration-s", "140", "--odometry-hz", "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    daemon = sub = state_sub = None
    try:
        with Broker() as broker:
            line = fc.stdout.readline()
            assert "MAVLink 2 on pty" in line, line + fc.stderr.read()
            pty = line.split("pty ", 1)[1].split(" ")[0]
            token = _secret(tmp_path / "vehicle_token", "0nly-the-operator")
            cfg = write_config(
                tmp_path,
                f"""vehicle_id = "{VEHICLE}"
[autopilot]
url = "serial:{pty}:921600"
[cameras.rgb]
enabled = false
[cameras.d455]
enabled = false
[imu]
source = "flight_controller"
[estimator]
mode = "external"
[detector]
enabled = false
[recorder]
log_dir = "{tmp_path / "logs"}"
min_free_mb = 0.0
floor_free_mb = 0.0
[telemetry]
broker = "127.0.0.1:{broker.port}"
command_token_file = "{token}"
[mission]
file = "{write_mission(tmp_path, height_m=5.0)}"
[daemon]
land_timeout_s = 60.0
""",
            )
            events = _Lines(sub := broker.sub(f"canopy/{VEHICLE}/events", 100000, timeout_s=140))
            states = _Lines(state_sub := broker.sub(f"canopy/{VEHICLE}/state", 100000, timeout_s=140))
            log = tmp_path / "logs" / "flight.mcap"
            env = {k: v for k, v in os.environ.items() if not k.startswith("CANOPY_")}
            env["OMP_NUM_THREADS"] = "1"
            daemon = subprocess.Popen(
                [sys.executable, "-m", "canopy", "daemon", "--config", str(cfg), "--log", str(log)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
            )
            wrong = _secret(tmp_path / "old_token", "last-years-token")
            to = ("--vehicle", VEHICLE, "--broker", f"127.0.0.1:{broker.port}")

            def send(action: str, which: str) -> subprocess.CompletedProcess:
                if which == "ok":  # the token from the environment, the wrong one from a file
                    return _ground(
                        "send", action, *to, env={**env, "CANOPY_COMMAND_TOKEN": token.read_text()}
                    )
                return _ground("send", action, *to, "--token-file", str(wrong), env=env)

            (refused, start), lines = asyncio.run(
                _operate(broker.port, token.read_text(), events, states, send)
            )
            events.wait(_phase("landed"), 40, "landed")
            daemon.send_signal(signal.SIGINT)
            out, err = daemon.communicate(timeout=40)
    finally:
        for proc in (daemon, sub, state_sub):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.communicate()
        fc.terminate()
        fc.communicate(timeout=30)
    assert start.returncode == 0 and start.stdout.startswith(f"{VEHICLE}: start accepted"), start.stderr
    assert refused.returncode == 1
    assert f"{VEHICLE}: land refused: unauthorised: wrong command token" in refused.stdout
    assert f"{VEHICLE}: land accepted" in lines, lines
    assert daemon.returncode == 0, err
    summary = json.loads(out)
    assert summary["stop"] == "landed", summary  # the ground's land had landed it before SIGINT
    assert summary["phases"][-4:] == ["arming", "takeoff", "landing", "landed"], summary["phases"]
    msgs: dict[str, list] = {}
    for m in LogReader(log):
        msgs.setdefault(m.topic, []).append(m.message)
    assert [c.action for c in msgs["/commands"]] == ["start", "land"]  # the refused land never got in
    assert all(c.source == "ground" and c.request_id.startswith("ground-") for c in msgs["/commands"])
    texts = [(e.source, e.kind, e.text) for e in msgs["/events"]]
    assert ("manager", "phase", "landing: operator (ground)") in texts
    assert any(k == "command_refused" and "wrong command token" in t for _, k, t in texts)
    assert [r.action for r in msgs["/autopilot_request"]][-1] == "land"
    assert max(o.position_m[2] for o in msgs["/odometry"]) > 0.5 and msgs["/odometry"][-1].position_m[2] < 0.1
    assert not msgs["/fc_state"][-1].armed
