"""Faults: restarts keep block channels whole, the restart cap calls the failsafe, watchdogs trip,
and stopping drains every block input so a recorder downstream loses nothing."""

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from actors.examples import Collector, Heartbeat, NoiseSource
from actors.messages import Sample
from runtime import Actor, Graph, Input, Output, Restart, RestartPolicy, SimClock


class Flaky(Actor):
    """Passes samples on; raises on chosen message numbers the first time it sees them."""

    inp = Input(Sample)
    out = Output(Sample)

    def __init__(self, name, fail_at=(), always=False):
        super().__init__(name)
        self.fail_at = set(fail_at)
        self.always = always
        self.seen = 0
        self.setups = 0

    async def setup(self):
        self.setups += 1

    async def on_inp(self, msg):
        index = int(msg.values[0])
        if index in self.fail_at:
            if not self.always:
                self.fail_at.discard(index)
            raise RuntimeError(f"bad sample {index}")
        await self.out.send(msg)


class Counting(Actor):
    out = Output(Sample)

    def __init__(self, name, n, rate_hz=100.0):
        super().__init__(name, rate_hz)
        self.n, self.i = n, 0

    async def tick(self):
        if self.i < self.n:
            await self.out.send(Sample(self.clock.now_ns(), np.array([float(self.i)])))
            self.i += 1


def flaky_graph(flaky, restart):
    g = Graph("faults")
    g.add(Counting("src", 60))
    g.add(flaky, restart)
    sink = g.add(Collector("sink"))
    g.connect("src.out", "flaky.inp", policy="block", capacity=4)
    g.connect("flaky.out", "sink.samples", policy="block", capacity=4)
    return g, sink


def test_restart_loses_no_message_on_block_channels():
    flaky = Flaky("flaky", fail_at={10, 11, 40})
    g, sink = flaky_graph(flaky, RestartPolicy(Restart.ON_FAILURE, max_restarts=5, backoff_initial_s=0.05))
    result = asyncio.run(g.run(SimClock(), duration_s=2.0))
    assert [int(m.values[0]) for m in sink.received] == list(range(60))
    assert result.health["flaky"].restarts == 3 and flaky.setups == 4
    assert not result.failsafe_reasons
    kinds = [e.kind for e in result.events if e.source == "flaky"]
    assert kinds.count("failure") == 3 and kinds.count("restart") == 3


def test_backoff_grows_exponentially_up_to_its_cap():
    policy = RestartPolicy(Restart.ON_FAILURE, backoff_initial_s=0.1, backoff_factor=2.0, backoff_max_s=0.5)
    assert [policy.backoff_s(i) for i in range(5)] == [0.1, 0.2, 0.4, 0.5, 0.5]


def test_past_the_restart_cap_the_failsafe_is_called_and_others_keep_working():
    flaky = Flaky("flaky", fail_at={5}, always=True)
    g, sink = flaky_graph(flaky, RestartPolicy(Restart.ON_FAILURE, max_restarts=2, backoff_initial_s=0.01))
    hooked = []
    g.on_failsafe(lambda reason: hooked.append(reason))
    beat_sink = g.add(Collector("beats"))
    g.add(Heartbeat("beat", rate_hz=10))
    g.connect("beat.out", "beats.ticks")
    result = asyncio.run(g.run(SimClock(), duration_s=2.0))
    assert len(hooked) == 1 and "flaky passed its restart cap" in hooked[0]
    assert result.health["flaky"].status == "failed" and result.health["flaky"].restarts == 2
    assert [int(m.values[0]) for m in sink.received] == list(range(5))
    assert len(beat_sink.received) == 21  # the rest of the graph went on


def test_escalate_calls_the_failsafe_at_once():
    flaky = Flaky("flaky", fail_at={3})
    g, _ = flaky_graph(flaky, RestartPolicy(Restart.ESCALATE))
    hooked = []
    g.on_failsafe(hooked.append)
    asyncio.run(g.run(SimClock(), duration_s=1.0))
    assert len(hooked) == 1 and "escalated" in hooked[0]


def test_a_stale_stream_trips_its_watchdog():
    class Stutter(Actor):
        out = Output(Sample)

        def __init__(self, name):
            super().__init__(name, rate_hz=50.0)

        async def tick(self):
            t = self.clock.now_ns() / 1e9
            if not 1.0 <= t < 1.5:  # silent for half a second
                await self.out.send(Sample(self.clock.now_ns(), np.zeros(1)))

    g = Graph("watch")
    g.add(Stutter("est"))
    g.add(Collector("planner"))
    g.connect("est.out", "planner.samples", policy="latest")
    g.watch("planner.samples", deadline_s=0.2)
    hooked = []
    g.on_failsafe(hooked.append)
    result = asyncio.run(g.run(SimClock(), duration_s=3.0))
    stale = [e for e in result.events if e.kind == "stale"]
    fresh = [e for e in result.events if e.kind == "fresh"]
    assert len(stale) == 1 and 1.2e9 <= stale[0].stamp_ns <= 1.3e9
    assert len(fresh) == 1 and fresh[0].stamp_ns >= 1.5e9
    assert len(hooked) == 1 and "planner.samples is stale" in hooked[0]


class SlowStart(Collector):
    """A consumer whose setup takes a while (a model loading, a kernel compiling)."""

    async def setup(self):
        await self.clock.sleep(int(0.8e9))


class LateStart(Actor):
    """An estimator that needs `first_s` of data before its first output, then sends at 50 Hz."""

    out = Output(Sample)

    def __init__(self, name, first_s):
        super().__init__(name, rate_hz=50.0)
        self.first_s = first_s

    async def tick(self):
        if self.clock.now_ns() >= self.first_s * 1e9:
            await self.out.send(Sample(self.clock.now_ns(), np.zeros(1)))


def test_sources_start_once_every_actor_is_set_up():
    g = Graph("barrier")
    g.add(NoiseSource("imu", rate_hz=100.0, dim=1))
    slow = g.add(SlowStart("model"))
    g.connect("imu.out", "model.samples", policy="block", capacity=4)
    asyncio.run(g.run(SimClock(), duration_s=1.5))
    # nothing was sent while the model loaded: its first sample is from after its setup, none lost
    assert slow.received and slow.received[0].stamp_ns >= 0.8e9
    assert len(slow.received) >= 60


class SlowHeartbeat(Heartbeat):
    async def setup(self):
        await self.clock.sleep(int(0.8e9))


def test_a_slow_setup_is_not_a_stale_stream():
    g = Graph("watch-setup")
    g.add(SlowHeartbeat("est", rate_hz=50.0))
    g.add(Collector("planner"))
    g.connect("est.out", "planner.ticks", policy="latest")
    g.watch("planner.ticks", deadline_s=0.5)
    result = asyncio.run(g.run(SimClock(), duration_s=2.0))
    assert not [e for e in result.events if e.kind == "stale"]


def test_a_watch_allows_its_startup_before_the_first_message_and_no_more():
    def run(startup_s, first_s):
        g = Graph("watch-startup")
        g.add(LateStart("est", first_s))
        g.add(Collector("manager"))
        g.connect("est.out", "manager.samples", policy="latest")
        g.watch("manager.samples", deadline_s=0.5, startup_s=startup_s)
        return [e for e in asyncio.run(g.run(SimClock(), duration_s=2.5)).events if e.kind == "stale"]

    assert len(run(0.0, 0.7)) == 1  # 0.7 s without a message is past a 0.5 s deadline
    assert run(0.5, 0.7) == []  # within the allowance: the estimator was still levelling
    late = run(0.5, 1.4)  # a first message 1.4 s after start is past 0.5 + 0.5 s
    assert len(late) == 1 and "after start" in late[0].text and 1.0e9 <= late[0].stamp_ns <= 1.2e9


def test_stop_drains_block_inputs_before_stopping_a_slow_recorder():
    g = Graph("drain")
    src = g.add(NoiseSource("imu", rate_hz=200.0, dim=2))
    rec = g.add(Collector("recorder", work_s=0.004))  # slower than its input: a backlog builds
    g.connect("imu.out", "recorder.samples", policy="block", capacity=1000)
    result = asyncio.run(g.run(SimClock(), duration_s=1.0))
    sent = result.channels["recorder.samples"].sent
    assert sent == 201 and len(rec.received) == sent
    assert result.health["imu"].status == "stopped"
    assert src is g.actors["imu"]


def test_sigint_stops_a_wall_clock_graph_without_losing_recorded_messages(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text(
        textwrap.dedent(
            """
            [[actor]]
            name = "imu"
            type = "actors.examples:NoiseSource"
            params = { rate_hz = 200.0, dim = 2 }
            [[actor]]
            name = "recorder"
            type = "actors.examples:Collector"
            params = { work_s = 0.008 }
            [[connection]]
            from = "imu.out"
            to = "recorder.samples"
            policy = "block"
            capacity = 10000
            """
        )
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "canopy", "graph", "run", str(path), "--wall", "--duration", "60"],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("recorder.samples:"))
    sent = int(line.split("sent ")[1].split(",")[0])
    received = int(line.split("received ")[1].split(",")[0])
    assert sent > 50 and received == sent
    assert out.strip().splitlines()[-1].startswith("trace_digest=")
