"""Graphs: actors and typed connections, started and stopped in dependency order."""

from __future__ import annotations

import asyncio
import contextlib
import math
import numbers
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from runtime.actor import Actor
from runtime.channel import Channel, ChannelStats, Policy
from runtime.clock import Clock, TaskHandle, s_to_ns
from runtime.rng import derive_rng
from runtime.supervisor import ActorHealth, FailsafeHook, RestartPolicy, Supervisor, SupervisorEvent
from runtime.trace import Trace


class GraphError(ValueError):
    """A graph that cannot be built: unknown actors or ports, mismatched types, cycles."""


@dataclass(frozen=True)
class Connection:
    src: str  # "actor.port"
    dst: str
    policy: Policy = Policy.DROP_OLDEST
    capacity: int = 8
    feedback: bool = False  # closes a loop; left out of the start and stop order


@dataclass
class RunResult:
    end_ns: int
    trace_digest: str
    messages: int
    health: dict[str, ActorHealth]
    channels: dict[str, ChannelStats]
    events: list[SupervisorEvent]
    failsafe_reasons: list[str]


@dataclass
class _Watch:
    port: str
    deadline_s: float
    failsafe: bool
    startup_s: float = 0.0


@dataclass
class Graph:
    name: str = "graph"
    actors: dict[str, Actor] = field(default_factory=dict)
    connections: list[Connection] = field(default_factory=list)
    policies: dict[str, RestartPolicy] = field(default_factory=dict)
    watches: list[_Watch] = field(default_factory=list)
    failsafe_hooks: list[FailsafeHook] = field(default_factory=list)
    supervisor: Supervisor | None = None
    _stop: asyncio.Event | None = None
    _stop_requested: bool = False

    # -- declaring ------------------------------------------------------------------------
    def add(self, actor: Actor, restart: RestartPolicy | None = None) -> Actor:
        if actor.name in self.actors:
            raise GraphError(f"graph {self.name}: two actors are named {actor.name!r}")
        if "." in actor.name:
            raise GraphError(f"graph {self.name}: actor name {actor.name!r} may not contain '.'")
        self.actors[actor.name] = actor
        if restart is not None:
            self.policies[actor.name] = restart
        return actor

    def _port(self, ref: str, direction: str):
        actor_name, _, port_name = ref.partition(".")
        actor = self.actors.get(actor_name)
        if actor is None:
            raise GraphError(f"graph {self.name}: no actor named {actor_name!r} (in {ref!r})")
        ports = actor.outputs if direction == "output" else actor.inputs
        port = ports.get(port_name)
        if port is None:
            have = ", ".join(sorted(ports)) or "none"
            raise GraphError(
                f"graph {self.name}: {type(actor).__name__} {actor_name!r} has no {direction} {port_name!r}"
                f" (its {direction}s: {have})"
            )
        return port

    def connect(
        self,
        src: str,
        dst: str,
        policy: Policy | str = Policy.DROP_OLDEST,
        capacity: int = 8,
        feedback: bool = False,
    ) -> Connection:
        out = self._port(src, "output")
        inp = self._port(dst, "input")
        if out.msg_type is not inp.msg_type:
            raise GraphError(
                f"graph {self.name}: cannot connect {src} ({out.msg_type.__name__}) "
                f"to {dst} ({inp.msg_type.__name__}): the message types differ"
            )
        if isinstance(capacity, bool) or not isinstance(capacity, numbers.Integral) or capacity < 1:
            raise GraphError(f"connection {src} -> {dst}: capacity must be an integer >= 1, got {capacity!r}")
        if not isinstance(feedback, bool):
            raise GraphError(f"connection {src} -> {dst}: feedback must be true or false, got {feedback!r}")
        parsed = Policy.parse(policy, f"connection {src} -> {dst}")
        conn = Connection(src, dst, parsed, int(capacity), feedback)
        for other in self.connections:
            if other.dst == dst and (other.policy, other.capacity) != (conn.policy, conn.capacity):
                raise GraphError(
                    f"graph {self.name}: {dst} is fed by {other.src} and {src} with different policies"
                )
        self.connections.append(conn)
        return conn

    def watch(self, port: str, deadline_s: float, failsafe: bool = True, startup_s: float = 0.0) -> None:
        """Flag the stream into input `port` when it is older than `deadline_s` (a fault by default).
        Before its first message it has `startup_s` more, from when the graph is up (a producer that
        must gather data before its first output, as the VIO levelling itself at rest)."""
        self._port(port, "input")
        if not (isinstance(deadline_s, (int, float)) and math.isfinite(deadline_s) and deadline_s > 0):
            raise GraphError(f"watch {port}: deadline_s must be a finite number > 0, got {deadline_s!r}")
        if not (isinstance(startup_s, (int, float)) and math.isfinite(startup_s) and startup_s >= 0):
            raise GraphError(f"watch {port}: startup_s must be a finite number >= 0, got {startup_s!r}")
        self.watches.append(_Watch(port, float(deadline_s), bool(failsafe), float(startup_s)))

    def on_failsafe(self, hook: FailsafeHook) -> None:
        self.failsafe_hooks.append(hook)

    # -- order ----------------------------------------------------------------------------
    def order(self) -> list[str]:
        """Actors with sources first (topological over non-feedback connections, ties by name)."""
        deps: dict[str, set[str]] = {name: set() for name in self.actors}
        for c in self.connections:
            if not c.feedback:
                deps[c.dst.partition(".")[0]].add(c.src.partition(".")[0])
        done: list[str] = []
        remaining = dict(deps)
        while remaining:
            ready = sorted(n for n, d in remaining.items() if d <= set(done))
            if not ready:
                cycle = ", ".join(sorted(remaining))
                raise GraphError(
                    f"graph {self.name}: a loop without a feedback connection among {cycle}; "
                    "mark one connection of the loop feedback = true"
                )
            done.extend(ready)
            for n in ready:
                remaining.pop(n)
        return done

    def sources(self) -> list[str]:
        fed = {c.dst.partition(".")[0] for c in self.connections if not c.feedback}
        return [n for n in self.order() if n not in fed]

    # -- running --------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Stop at the next opportunity (SIGINT, a command, a test)."""
        self._stop_requested = True
        if self._stop is not None:
            self._stop.set()

    def _wire(self, clock: Clock, seed: int, trace: Trace | None) -> dict[str, Channel]:
        for name, actor in self.actors.items():
            actor.bind(clock, derive_rng(seed, name))
        channels: dict[str, Channel] = {}
        for c in self.connections:
            actor_name, _, port = c.dst.partition(".")
            ch = self.actors[actor_name].attach_input(port, c.capacity, c.policy)
            ch.tracer = trace
            channels[c.dst] = ch
            out = self._port(c.src, "output")
            if ch not in out.channels:
                out.channels.append(ch)
        return channels

    async def run(
        self,
        clock: Clock,
        seed: int = 0,
        duration_s: float | None = None,
        trace: Trace | None = None,
        on_started: Callable[[Graph], Any] | None = None,
        stop_when: Callable[[], bool] | None = None,
    ) -> RunResult:
        """Run until `duration_s` of clock time, a stop request, `stop_when()`, or every source has finished.

        `stop_when` is checked between clock steps, so under `SimClock` the stop is deterministic.
        """
        order = self.order()
        trace = trace if trace is not None else Trace()
        channels = self._wire(clock, seed, trace)
        sup = Supervisor(clock, dict(self.policies))
        sup.expect(order, self.sources())
        self.supervisor = sup
        for hook in self.failsafe_hooks:
            sup.on_failsafe(hook)
        for w in self.watches:
            channel = channels.get(w.port) or self._port(w.port, "input").channel
            sup.watch(channel, w.deadline_s, w.failsafe, w.startup_s)
        self._stop = asyncio.Event()
        if self._stop_requested:
            self._stop.set()
        start_ns = clock.now_ns()
        until_ns = None if duration_s is None else start_ns + s_to_ns(duration_s)

        tasks: dict[str, TaskHandle] = {}
        for name in reversed(order):  # consumers first, so nothing sent is missed
            tasks[name] = clock.spawn(sup.supervise(self.actors[name]), name=f"actor:{name}")
        dog_task = clock.spawn(sup.run_watchdogs(start_ns), name="watchdogs")
        if on_started is not None:
            on_started(self)

        sources = [tasks[n] for n in self.sources()]
        sources_done = asyncio.Event()
        remaining = [len(sources)]

        def _source_done(_handle: TaskHandle) -> None:
            remaining[0] -= 1
            if remaining[0] <= 0:
                sources_done.set()

        for handle in sources:
            handle.add_done_callback(_source_done)
        waiters = [
            asyncio.create_task(clock.drive(until_ns, stop_when), name="clock"),
            asyncio.create_task(self._stop.wait(), name="stop"),
        ]
        if sources:
            waiters.append(asyncio.create_task(sources_done.wait(), name="sources-done"))
        try:
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waiters:
                w.cancel()
            await asyncio.gather(*waiters, return_exceptions=True)
            await self._shutdown(clock, order, tasks, dog_task)
        return RunResult(
            end_ns=clock.now_ns(),
            trace_digest=trace.hexdigest(),
            messages=trace.count,
            health=dict(sup.health),
            channels={n: ch.stats for n, ch in channels.items()},
            events=list(sup.events),
            failsafe_reasons=list(sup.failsafe_reasons),
        )

    async def _shutdown(
        self, clock: Clock, order: list[str], tasks: dict[str, TaskHandle], dog_task: TaskHandle
    ) -> None:
        """Sources first; each later actor once its `block` inputs are drained, so nothing is lost."""
        dog_task.cancel()
        await clock.settle()
        with contextlib.suppress(asyncio.CancelledError):
            await dog_task.join()
        for name in order:
            actor, task = self.actors[name], tasks[name]
            block_inputs = [
                p.channel
                for p in actor.inputs.values()
                if p.channel is not None and p.channel.policy is Policy.BLOCK
            ]
            deadline = time.monotonic() + 10.0
            while not task.done() and time.monotonic() < deadline:
                await clock.settle()
                if not any(len(ch) for ch in block_inputs) and actor.safe_to_stop(clock.is_parked(task)):
                    break
                if not clock.advance_one():
                    break
            task.cancel()
            await clock.settle()
            with contextlib.suppress(asyncio.CancelledError):
                await task.join()
            for p in actor.inputs.values():
                if p.channel is not None:
                    p.channel.closed = True
            health = self.supervisor.health.get(name) if self.supervisor else None
            if health is not None and health.status in ("running", "restarting"):
                health.status = "stopped"
            await actor.teardown()
