"""The onboard graph in real time on a recorded flight: `canopy bench onboard FLIGHT.mcap`.

The log's sensor streams (IMU, stereo pair, depth, and its RGB cameras if recorded) go back out at their
recorded times on the wall clock, restamped onto it, into the graph the vehicle runs (`add_vehicle`:
estimator, planner, controller, flight manager; the detector and the count preview on the first RGB
camera; the recorder of every stream, to a scratch file). Channel policies, capacities and the
estimate deadline are the vehicle's own. The detector infers on all cores but one, so that the flight
actors always keep a core.

Open loop: the controller's setpoints cannot move the recorded vehicle, so the autopilot link is
replaced by a sink with its ports (`NullAutopilot`) that takes everything and answers nothing; the
flight manager therefore never sees the flight controller armed and stays on the ground (the
controller runs at its rate on what the manager gives it), while the estimator, planner, detector and
preview work on every recorded frame as in the air.

Per actor: latency from the stamp an output carries (or, for actors stamping with their own time, the
newest input they took) to the output's send, both on the wall clock; and CPU seconds per second of
the actor's task steps plus what it ran in worker threads (onnxruntime's own thread pool is not
counted per actor, only in the process total).
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import json
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from actors.messages import AutopilotRequest, FlightControllerState, Odometry, PilotText, RateThrustSetpoint
from actors.mission import Mission
from actors.reconstruction.flight_data import TreeRef
from actors.recorder.reader import log_info
from actors.recorder.replay import ReplaySource, topic_port
from canopy.bench import BenchResult
from canopy.errors import UsageError
from canopy.vehicle_config import DaemonSection
from canopy.vehicle_graph import SensorPorts, VehicleSettings, add_count_preview, add_recorder, add_vehicle
from runtime import Actor, Graph, Input, Output, WallClock

NEEDED = ("/imu", "/stereo", "/depth")
HOW_TO_RECORD = (
    "record them with `canopy fly --record-stereo`, or on the vehicle with recorder.stereo_depth = true"
)
STREAMS = {"imu": "estimator.imu", "stereo": "estimator.stereo", "depth": "planner.depth"}
_actor = contextvars.ContextVar("bench_actor", default=None)


class NullAutopilot(Actor):
    """The autopilot link's ports, wired to nothing: replay is open loop (see the module docstring)."""

    setpoint = Input(RateThrustSetpoint)
    request = Input(AutopilotRequest)
    odometry = Input(Odometry)
    pilot_text = Input(PilotText)
    state = Output(FlightControllerState)
    fc_odometry = Output(Odometry)

    async def on_setpoint(self, msg: RateThrustSetpoint) -> None:
        return None

    async def on_request(self, msg: AutopilotRequest) -> None:
        return None

    async def on_odometry(self, msg: Odometry) -> None:
        return None

    async def on_pilot_text(self, msg: PilotText) -> None:
        return None


class _Timed:
    """Drives a coroutine, adding the thread CPU time of each of its steps to `cpu[name]`."""

    def __init__(self, coro, cpu: dict[str, int], name: str) -> None:
        self.coro, self.cpu, self.name = coro, cpu, name

    def __await__(self):
        value, exc = None, None
        while True:
            t0 = time.thread_time_ns()
            try:
                yielded = self.coro.send(value) if exc is None else self.coro.throw(exc)
            except StopIteration as stop:
                return stop.value
            finally:
                self.cpu[self.name] += time.thread_time_ns() - t0
            try:
                value, exc = (yield yielded), None
            except BaseException as err:  # noqa: BLE001 - cancellation, handed to the coroutine
                value, exc = None, err


class MeteredClock(WallClock):
    """The wall clock, counting CPU per actor: its tasks' steps and its `run_blocking` calls."""

    def __init__(self, workers: int) -> None:
        super().__init__(workers)
        self.cpu: dict[str, int] = defaultdict(int)

    def spawn(self, coro, name: str = ""):
        actor = name.removeprefix("actor:") if name.startswith("actor:") else _actor.get()
        if actor is None:
            return super().spawn(coro, name)

        async def timed():
            _actor.set(actor)
            return await _Timed(coro, self.cpu, actor)

        return super().spawn(timed(), name)

    async def run_blocking(self, fn, *args):
        actor = _actor.get()
        if actor is None:
            return await super().run_blocking(fn, *args)

        def timed(*a):
            t0 = time.thread_time_ns()
            try:
                return fn(*a)
            finally:
                self.cpu[actor] += time.thread_time_ns() - t0

        return await super().run_blocking(timed, *args)


class LatencyMeter:
    """Latency of every output from the wall time its input stamp was first sent (see the docstring)."""

    def __init__(self, clock: WallClock) -> None:
        self.clock = clock
        self.first_seen: dict[int, tuple[int, str]] = {}  # stamp -> (wall ns, actor) of its first send
        self.last_input: dict[str, int] = {}
        self.latency_ms: dict[str, list[float]] = defaultdict(list)

    def install(self, graph: Graph) -> None:
        for name, actor in graph.actors.items():
            for port in actor.outputs.values():
                port.send = self._send(name, port.send)
            for port in actor.inputs.values():
                if port.channel is not None:
                    port.channel.get_nowait = self._get(name, port.channel.get_nowait)

    def _get(self, name: str, get):
        def wrapped():
            msg = get()
            seen = self.first_seen.get(getattr(msg, "stamp_ns", None))
            if seen is not None:
                self.last_input[name] = seen[0]
            return msg

        return wrapped

    def _send(self, name: str, send):
        async def wrapped(msg):
            now = self.clock.now_ns()
            stamp = getattr(msg, "stamp_ns", None)
            seen = self.first_seen.get(stamp)
            # an input stamp carried through; else (own clock, or its own output resent) the newest input
            origin = seen[0] if seen is not None and seen[1] != name else self.last_input.get(name)
            if origin is not None and name != "replay":
                self.latency_ms[name].append((now - origin) / 1e6)
            if stamp is not None:
                self.first_seen.setdefault(stamp, (now, name))
            await send(msg)

        return wrapped


def detector_threads(cores: int) -> int:
    """The preview detector's inference threads: all but one of the cores, so that the flight actors
    always keep one (the preview has no deadline; the estimate has 0.5 s)."""
    return max(1, cores - 1)


def build(log: Path, speed: float, scratch: Path):
    """The onboard graph fed by the replay of `log`; returns (graph, replay source)."""
    try:
        infos, reader = log_info(log)
    except (ValueError, OSError) as exc:  # LogFormatError included
        raise UsageError(f"FLIGHT {log}: {exc}") from None
    missing = [t for t in NEEDED if t not in infos]
    if missing:
        raise UsageError(f"FLIGHT {log}: no {', '.join(missing)} in the log; {HOW_TO_RECORD}")
    mission_json = reader.metadata.get("canopy", {}).get("mission")
    if mission_json is None:
        raise UsageError(
            f"FLIGHT {log}: no mission in the log's metadata (canopy fly and the daemon record it)"
        )
    mission = Mission.from_dict(json.loads(mission_json))
    cameras = rgb_topics(infos)
    topics = [*NEEDED, *cameras]
    source = ReplaySource("replay", log, topics=topics, speed=speed, restamp=True)
    g = Graph("onboard-replay")
    g.add(source)
    ports = SensorPorts(imu="replay.imu", stereo="replay.stereo", depth="replay.depth")
    add_vehicle(g, mission, ports, VehicleSettings(), autopilot=NullAutopilot("autopilot"))
    sources: dict[str, Any] = {
        "imu": "replay.imu",
        "odometry": "estimator.odometry",
        "autopilot_request": "manager.request",
        "trajectory": "manager.trajectory",
        "events": ["manager.events"],
    }
    if cameras:
        from actors.detector.actor import DetectorActor
        from actors.detector.factory import DEFAULT_MODEL
        from actors.detector.yolo import DetectorConfig

        # the vehicle's preview detects on one camera; every camera is still recorded
        preview = f"replay.{topic_port(cameras[0])}"
        threads = detector_threads(len(os.sched_getaffinity(0)))
        g.add(DetectorActor("detector", DetectorConfig(DEFAULT_MODEL, intra_op_threads=threads)))
        g.connect(preview, "detector.frames", "drop_oldest", 1)  # as the daemon wires it
        add_count_preview(
            g, TreeRef.from_mission(mission), "detector.detections", preview, "estimator.odometry"
        )
        sources["detections"] = "detector.detections"
        sources.update({topic_port(t): f"replay.{topic_port(t)}" for t in cameras})
    capacity = {topic_port(t): 8 for t in cameras}
    add_recorder(g, scratch / "onboard.mcap", sources, capacity=capacity, images="jpeg")
    return g, source


def rgb_topics(infos) -> list[str]:
    """The log's RGB cameras (`/rgb`, or `/rgb_<name>` for a rig), the preview's camera first."""
    return sorted((t for t in infos if t == "/rgb" or t.startswith("/rgb_")), key=lambda t: (t != "/rgb", t))


def _pct(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None, "outputs": 0}
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99), "outputs": len(values)}


def cpu_share(seconds: float = 0.5) -> float:
    """CPU seconds per second one spinning thread gets here (1.0 on an idle core): the in-run baseline
    that says how loaded the machine was."""
    t0, c0 = time.monotonic(), time.thread_time()
    while time.monotonic() - t0 < seconds:
        pass
    return (time.thread_time() - c0) / (time.monotonic() - t0)


def measure(log: Path, speed: float = 1.0, cores: int | None = None) -> dict[str, Any]:
    """Run the onboard graph on `log` at `speed` x real time, pinned to `cores` CPUs; the figures."""
    have = sorted(os.sched_getaffinity(0))
    if cores is not None:
        if not 1 <= cores <= len(have):
            raise UsageError(f"--cores {cores}: this process may use 1..{len(have)} cores")
        _pin(have[:cores])
    try:
        return _measure(log, speed)
    finally:
        _pin(have)  # a caller in the same process (a test, a notebook) keeps its cores


def _pin(cpus: list[int]) -> None:
    for tid in os.listdir("/proc/self/task"):  # every thread already started; later ones inherit it
        with contextlib.suppress(ProcessLookupError, FileNotFoundError):  # a thread that ended meanwhile
            os.sched_setaffinity(int(tid), cpus)


def _measure(log: Path, speed: float) -> dict[str, Any]:
    share = cpu_share()
    with tempfile.TemporaryDirectory(prefix="canopy-onboard-") as scratch:
        graph, source = build(log, speed, Path(scratch))
        clock = MeteredClock(workers=DaemonSection().workers)  # the daemon's worker threads
        meter = LatencyMeter(clock)
        t0, c0 = time.monotonic(), time.process_time()
        try:
            result = asyncio.run(graph.run(clock, on_started=meter.install))
        finally:
            clock.close()
        wall_s, cpu_s = time.monotonic() - t0, time.process_time() - c0
    ch = result.channels
    previewed = "detector" in graph.actors
    updates = graph.actors["estimator"].image_update_ns  # wall time of each, waits for a worker included
    counts = {t: i.count for t, i in source.infos.items()}

    def dropped(dst: str) -> int:
        return ch[dst].dropped if dst in ch else 0

    actors = {
        name: {**_pct(meter.latency_ms.get(name, [])), "cpu_s_per_s": clock.cpu.get(name, 0) / 1e9 / wall_s}
        for name in graph.actors
        if name != "replay"
    }
    detections = ch["recorder.detections"].sent if "recorder.detections" in ch else 0
    return {
        "log": str(log),
        "speed": speed,
        "cores": len(os.sched_getaffinity(0)),
        "wall_s": wall_s,
        "process_cpu_s_per_s": cpu_s / wall_s,
        "one_thread_cpu_share": share,
        # the graph's CPU per second of recorded flight: what it needs, however loaded the machine is
        "process_cpu_s_per_flight_s": cpu_s / max(max(i.duration_s for i in source.infos.values()), 1e-9),
        "log_messages": counts,
        "replay_max_lag_ms": source.max_lag_ns / 1e6,
        "estimator_p99_ms": actors["estimator"]["p99_ms"],
        "planner_p99_ms": actors["planner"]["p99_ms"],
        "detector_fps": detections / wall_s if previewed else None,
        "rgb_cameras": rgb_topics(source.infos),  # replayed and recorded; the first feeds the detector
        "detector_threads": graph.actors["detector"].config.intra_op_threads if previewed else None,
        "rgb_dropped": dropped("detector.frames"),
        **{f"{k}_dropped": dropped(dst) for k, dst in STREAMS.items()},
        **{f"{k}_sent": ch[dst].sent for k, dst in STREAMS.items()},  # into the actor's queue
        **{f"{k}_taken": ch[dst].received for k, dst in STREAMS.items()},  # taken by the actor
        "estimator_stereo_updates": len(updates),  # the frames it used
        "estimator_stereo_update_wall_p50_ms": float(np.median(updates)) / 1e6 if updates else None,
        "stale_estimate_failsafe": any("manager.odometry" in r for r in result.failsafe_reasons),
        "failsafe_reasons": list(result.failsafe_reasons),
        "actors": actors,
    }


def run(
    quick: bool = False, log: Path | None = None, speed: float = 1.0, cores: int | None = None
) -> BenchResult:
    if log is None:
        raise UsageError("bench onboard needs a recorded flight: canopy bench onboard FLIGHT.mcap")
    f = measure(log, speed, cores)
    ms = lambda v: "-" if v is None else f"{v:.1f} ms"  # noqa: E731
    behind = f["replay_max_lag_ms"] > 100
    rows = [
        (
            "replay" + (" FELL BEHIND: the machine is too slow or loaded" if behind else ""),
            f"{f['wall_s']:.1f} s wall at {speed:g}x on {f['cores']} core(s)",
            f"lag max {f['replay_max_lag_ms']:.0f} ms",
        ),
        ("estimator p99", ms(f["estimator_p99_ms"]), "goal < 66 ms (a 15 Hz frame)"),
        ("planner p99", ms(f["planner_p99_ms"]), "goal <= 66 ms"),
        ("detector", "-" if f["detector_fps"] is None else f"{f['detector_fps']:.1f} fps", "goal >= 5 fps"),
        (
            "dropped imu / stereo / depth / rgb",
            f"{f['imu_dropped']} / {f['stereo_dropped']} / {f['depth_dropped']} / {f['rgb_dropped']}",
            f"of {f['imu_sent']} / {f['stereo_sent']} / {f['depth_sent']} sent",
        ),
        ("stale-estimate failsafe", "tripped" if f["stale_estimate_failsafe"] else "no", "goal: no"),
        (
            "process CPU",
            f"{f['process_cpu_s_per_s']:.2f} s/s",
            f"{f['process_cpu_s_per_flight_s']:.2f} s per s of flight; one spinning thread got "
            f"{f['one_thread_cpu_share']:.2f} s/s before the run (1.00: an idle core)",
        ),
    ]
    for name, a in f["actors"].items():
        rows.append(
            (
                f"  {name}",
                f"p50 {ms(a['p50_ms'])}  p95 {ms(a['p95_ms'])}  p99 {ms(a['p99_ms'])}",
                f"{a['cpu_s_per_s']:.2f} cpu s/s, {a['outputs']} outputs",
            )
        )
    return BenchResult(f, rows)
