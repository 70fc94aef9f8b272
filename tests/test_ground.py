"""`canopy ground` against a real mosquitto and a real vehicle-side telemetry actor: the views, secrets
from files and the environment (never arguments), `send` with the vehicle's ack, and the Textual UI
driven by its pilot as an operator would (keys in, the log's ack lines read back)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
from mosquitto import Broker  # noqa: E402
from test_telemetry import TOKEN, build  # noqa: E402

from actors.messages import Command  # noqa: E402
from actors.telemetry.mqtt import LinkConfig  # noqa: E402
from canopy.ground import link as ground_link  # noqa: E402
from canopy.ground.tui import GroundApp  # noqa: E402
from canopy.ground.view import COLUMNS, GroundView, count_text, per_tree_text  # noqa: E402
from runtime import WallClock  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
USERS = {"vehicle": "vpass", "ground": "gpass"}


def ground(*args: str, env: dict | None = None, timeout: float = 30) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in ("CANOPY_COMMAND_TOKEN", "CANOPY_MQTT_PASSWORD")}
    return subprocess.run(
        [sys.executable, "-m", "canopy", "ground", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**clean, **(env or {})},
    )


def secret_file(path: Path, value: str, mode: int = 0o600) -> Path:
    path.write_text(value + "\n")
    path.chmod(mode)
    return path


@contextlib.contextmanager
def flying(users: dict | None = None, duration_s: float = 40):
    """A broker and the telemetry test graph (vehicle v1, token TOKEN) running on the wall clock."""
    with Broker(users=users) as b:
        creds = {"username": "vehicle", "password": "vpass"} if users else {}
        g, _src, _tel, sink = build(LinkConfig(b.host, b.port, **creds))
        clock = WallClock()
        thread = threading.Thread(
            target=lambda: asyncio.run(g.run(clock, duration_s=duration_s)), daemon=True
        )
        thread.start()
        try:
            yield b, sink
        finally:
            g.request_stop()
            thread.join(15)
            clock.close()


def commands(sink) -> list[str]:
    return [m.action for m in sink.got if isinstance(m, Command)]


def test_view_folds_messages_and_ignores_junk():
    v = GroundView()
    assert v.update("canopy/a/status", b"online") == "status"
    assert v.update("canopy/a/state", b'{"mode": "hold", "position_m": [1, 2, 3], "velocity_mps": [3, 4, 0]}')
    assert not v.update("canopy/a/state", b"{broken")
    assert not v.update("canopy/a/health", b"[1]")
    assert not v.update("other/a/state", b"{}")
    assert not v.update("canopy/a/cmd", b'{"token": "x"}')
    ack = {"request_id": "r1", "action": "land", "accepted": False, "reason": "bad schema: ['x'] [red]"}
    assert v.update("canopy/a/cmd/ack", json.dumps(ack).encode()) == "cmd/ack"
    row = GroundView.row(v.vehicles["a"])
    assert row[:6] == ["a", "[green]online[/]", "hold", "-", "1.0, 2.0, 3.0", "5.00"]
    assert row[9] == "land refused: bad schema: ['x'] \\[red]"  # the vehicle's text is escaped, not markup
    assert v.bad_messages == 2


def test_live_and_final_counts_are_kept_apart():
    v = GroundView()
    v.update("canopy/a/count", b'{"count": 12, "per_tree": {"t1": 12}, "final": false}')
    assert count_text(v.vehicles["a"]) == "12 live"
    v.update("canopy/a/count", b'{"count": 41, "per_tree": {"t1": 41}, "final": true}')
    v.update("canopy/a/count", b'{"count": 13, "per_tree": {"t1": 13}, "final": false}')  # a late preview
    assert count_text(v.vehicles["a"]) == "41 final (live 13)"
    assert v.vehicles["a"].final_count["count"] == 41


def test_once_shows_retained_state_and_count(tmp_path):
    with Broker() as b:
        b.pub("canopy/v7/status", "online", retain=True)
        state = {
            "mode": "offboard",
            "armed": True,
            "position_m": [1, 2, 3],
            "velocity_mps": [0, 0, 0],
            "battery_v": 15.1,
            "battery_remaining": 0.5,
        }
        b.pub("canopy/v7/state", json.dumps(state), retain=True)
        b.pub(
            "canopy/v7/count", json.dumps({"count": 42, "per_tree": {"t1": 42}, "final": True}), retain=True
        )
        b.pub("canopy/v8/status", "offline", retain=True)
        out = tmp_path / "g.json"
        res = ground("--broker", f"127.0.0.1:{b.port}", "--once", "--json", str(out))
    assert res.returncode == 0, res.stderr
    view = json.loads(out.read_text())
    assert view["v7"]["state"] == state and view["v7"]["final_count"]["count"] == 42
    assert view["v8"]["status"] == "offline"
    assert "v7" in res.stdout and "42 final" in res.stdout and "15.1 V 50%" in res.stdout


def test_secrets_are_never_arguments_and_files_must_be_private(tmp_path, monkeypatch, capsys):
    from canopy.cli import main

    def run(*args: str) -> tuple[int, str]:
        try:
            code = main(["ground", *args])
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
        return code, capsys.readouterr().err

    monkeypatch.delenv("CANOPY_COMMAND_TOKEN", raising=False)
    monkeypatch.delenv("CANOPY_MQTT_PASSWORD", raising=False)
    nowhere = ("--broker", "127.0.0.1:1")
    for opt in ("--password", "--token"):
        code, err = run(*nowhere, opt, "x", "--once")
        assert code == 2 and f"{opt}: secrets are not taken as arguments" in err, err
    code, err = run("send", "land", "--vehicle", "v1", *nowhere, "--token", "x")
    assert code == 2 and "--token-file FILE or CANOPY_COMMAND_TOKEN" in err
    loose = secret_file(tmp_path / "token", "s3cret", 0o640)
    code, err = run("send", "land", "--vehicle", "v1", *nowhere, "--token-file", str(loose))
    assert code == 2 and "--token-file" in err and "mode 0640" in err and "chmod 600" in err, err
    code, err = run("send", "land", "--vehicle", "v1", *nowhere, "--token-file", str(tmp_path / "none"))
    assert code == 2 and "--token-file" in err and "No such file" in err, err
    empty = secret_file(tmp_path / "empty", "", 0o600)
    code, err = run("send", "land", "--vehicle", "v1", *nowhere, "--token-file", str(empty))
    assert code == 2 and "is empty" in err
    loose = secret_file(tmp_path / "pw", "gpass", 0o604)
    code, err = run(*nowhere, "--username", "g", "--password-file", str(loose), "--once")
    assert code == 2 and "--password-file" in err and "readable by group or others" in err
    code, err = run("send", "land", "--vehicle", "v1", *nowhere)
    assert code == 2 and "no command token: set CANOPY_COMMAND_TOKEN" in err
    code, err = run("send", "land", "--vehicle", "v+", *nowhere)
    assert code == 2 and "--vehicle 'v+'" in err
    code, err = run("send", "land", "--vehicle", "v1")
    assert code == 2 and "--broker HOST[:PORT]: required" in err


def test_live_view_with_a_password_file_and_bad_credentials(tmp_path):
    with flying(USERS) as (b, _sink):
        out = tmp_path / "live.json"
        pw = secret_file(tmp_path / "pw", "gpass")
        broker = ("--broker", f"127.0.0.1:{b.port}", "--username", "ground")
        res = ground(*broker, "--password-file", str(pw), "--duration", "2.5", "--json", str(out))
        bad = ground(*broker, "--once", env={"CANOPY_MQTT_PASSWORD": "nope"})
    assert res.returncode == 0, res.stderr
    v = json.loads(out.read_text())["v1"]
    assert v["status"] == "online" and v["state"]["mode"] == "offboard"
    assert set(v["health"]["actors"]) == {"src", "telemetry", "sink"}
    assert v["events"] >= 2 and v["last_event"]["kind"] in ("waypoint", "link_up")
    assert v["live_count"]["per_tree"] == {"tree-1": v["live_count"]["count"]}
    assert "v1" in res.stdout and "3/3 ok" in res.stdout and " live" in res.stdout
    assert bad.returncode == 2 and "refused the login" in bad.stderr


def test_send_shows_the_ack_accepted_or_refused(tmp_path):
    with flying() as (b, sink):
        broker = ("--broker", f"127.0.0.1:{b.port}")
        ok = ground("send", "pause", "--vehicle", "v1", *broker, env={"CANOPY_COMMAND_TOKEN": TOKEN})
        wrong = secret_file(tmp_path / "token", "guess")
        ack = tmp_path / "ack.json"
        no = ground(
            "send", "land", "--vehicle", "v1", *broker, "--token-file", str(wrong), "--json", str(ack)
        )
        gone = ground(
            "send",
            "land",
            "--vehicle",
            "v9",
            *broker,
            "--timeout",
            "1.5",
            env={"CANOPY_COMMAND_TOKEN": TOKEN},
        )
        deadline = time.monotonic() + 5
        while "pause" not in commands(sink) and time.monotonic() < deadline:
            time.sleep(0.05)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.startswith("v1: pause accepted (request ground-")
    assert no.returncode == 1 and "v1: land refused: unauthorised: wrong command token" in no.stdout
    assert json.loads(ack.read_text())["ack"]["accepted"] is False
    assert gone.returncode == 1 and "v9: no acknowledgement of land within 1.5 s" in gone.stderr
    assert commands(sink) == ["pause"]  # the refused land never reached the flight


async def _until(pilot, pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {timeout_s} s")
        await pilot.pause(0.05)


def _log(app) -> list[str]:
    return [line.split(" ", 1)[1] for line in app.log_view.lines]


def test_tui_keys_send_commands_and_show_acks():
    """An operator's session: the vehicle shows up; `p` pauses; `l` asks first, `n` cancels; `l` `y`
    lands; a station with the wrong token presses `r` and reads the refusal."""

    async def session(port: int) -> tuple[list[str], list[str], list]:
        broker = ground_link.Broker("127.0.0.1", port)
        app = GroundApp(broker, TOKEN, ack_timeout_s=10)
        async with app.run_test(size=(160, 30)) as pilot:
            table = app.table
            await _until(pilot, lambda: table.row_count == 1, 15, "vehicle in the table")
            await pilot.press("p")
            await _until(pilot, lambda: len(app.acks) == 1, 15, "ack of pause")
            await pilot.press("l")
            await _until(
                pilot, lambda: app.screen.id != "_default" and app.screen.query("#question"), 5, "question"
            )
            await pilot.pause(0.6)  # the 4 Hz redraw goes on under the question
            question = str(app.screen.query_one("#question").content)
            await pilot.press("n")
            await pilot.press("l", "y")
            await _until(pilot, lambda: len(app.acks) == 2, 15, "ack of land")
            await _until(pilot, lambda: "land accepted" in str(table.get_row("v1")), 5, "table's ack")
            row = table.get_row("v1")
            ours = _log(app)
        wrong = GroundApp(broker, "guess")
        async with wrong.run_test(size=(160, 30)) as pilot:
            await _until(pilot, lambda: wrong.table.row_count == 1, 15, "vehicle")
            await pilot.press("r")
            await _until(pilot, lambda: wrong.acks, 15, "ack of resume")
            theirs = _log(wrong)
        return [question, *ours], theirs, row

    with flying() as (b, sink):
        ours, theirs, row = asyncio.run(session(b.port))
        deadline = time.monotonic() + 5
        while len(commands(sink)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert ours[0] == "Land v1?"
    assert "v1: pause accepted" in ours and "land for v1: cancelled" in ours and "v1: land accepted" in ours
    assert ours.index("land for v1: cancelled") < ours.index("v1: land accepted")
    assert any(line.startswith("land sent to v1 (ground-") for line in ours)
    assert "land accepted" in row[9]
    assert "v1: resume refused: unauthorised: wrong command token" in theirs
    assert commands(sink) == ["pause", "land"]  # the cancelled land and the refused resume never arrived


_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
_fields = ("mode", "armed", "position_m", "velocity_mps", "battery_v", "battery_remaining", "actors")
_fields += ("channels", "failsafe", "count", "per_tree", "final", "accepted", "action", "reason", "text")


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from(["status", "state", "health", "count", "events", "cmd/ack", "cmd", "x/y"]),
    st.one_of(
        st.binary(max_size=40),
        st.dictionaries(st.sampled_from(_fields), _json, max_size=6).map(lambda d: json.dumps(d).encode()),
        _json.map(lambda v: json.dumps(v).encode()),
    ),
)
def test_any_message_folds_in_without_raising(kind, payload):
    """Whatever a broker delivers (another client may publish anything), the view and its row survive."""
    v = GroundView()
    v.update(f"canopy/a/{kind}", payload)
    for vehicle in v.vehicles.values():
        row = GroundView.row(vehicle)
        assert len(row) == len(COLUMNS) and all(isinstance(c, str) for c in row)
        count_text(vehicle)
        per_tree_text(vehicle.count)
        json.dumps(v.as_json())
