"""Supervision: restart policies per actor, watchdogs on streams, and the failsafe hook."""

from __future__ import annotations

import asyncio
import inspect
import logging
import traceback
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from runtime.actor import Actor
from runtime.channel import Channel
from runtime.clock import Clock, s_to_ns

log = logging.getLogger("canopy.runtime")


class Restart(str, Enum):
    NEVER = "never"  # a failed actor stays down; the rest of the graph goes on
    ON_FAILURE = "on_failure"  # restart with exponential back-off, up to a cap, then failsafe
    ESCALATE = "escalate"  # any failure calls the failsafe at once


@dataclass(frozen=True)
class RestartPolicy:
    kind: Restart = Restart.NEVER
    max_restarts: int = 5
    backoff_initial_s: float = 0.05
    backoff_factor: float = 2.0
    backoff_max_s: float = 2.0

    def backoff_s(self, restarts_so_far: int) -> float:
        return min(self.backoff_max_s, self.backoff_initial_s * self.backoff_factor**restarts_so_far)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str) -> RestartPolicy:
        known = {"kind", "max_restarts", "backoff_initial_s", "backoff_factor", "backoff_max_s"}
        extra = set(data) - known
        if extra:
            raise ValueError(f"{where}: unknown restart keys {sorted(extra)}; expected {sorted(known)}")
        kind = data.get("kind", "never")
        try:
            kind = Restart(kind)
        except ValueError:
            raise ValueError(
                f"{where}.kind: unknown restart policy {kind!r}; expected never, on_failure or escalate"
            ) from None
        return cls(kind=kind, **{k: v for k, v in data.items() if k != "kind"})


@dataclass
class ActorHealth:
    status: str = "created"  # created, running, restarting, failed, finished, stopped
    restarts: int = 0
    last_error: str = ""


@dataclass
class SupervisorEvent:
    stamp_ns: int
    source: str
    kind: str  # "failure", "restart", "failsafe", "stale", "fresh"
    text: str


@dataclass
class Watchdog:
    channel: Channel
    deadline_ns: int
    failsafe: bool = True
    stale: bool = False
    startup_ns: int = 0  # more time before the stream's first message


FailsafeHook = Callable[[str], Awaitable[None] | None]


@dataclass
class Supervisor:
    clock: Clock
    policies: dict[str, RestartPolicy] = field(default_factory=dict)
    health: dict[str, ActorHealth] = field(default_factory=dict)
    events: list[SupervisorEvent] = field(default_factory=list)
    watchdogs: list[Watchdog] = field(default_factory=list)
    failsafe_hooks: list[FailsafeHook] = field(default_factory=list)
    failsafe_reasons: list[str] = field(default_factory=list)
    # Until every actor has been set up once, sources wait and no stream is judged stale: a model
    # loading or a kernel compiling must neither starve the graph's first messages nor read as a fault.
    setting_up: set[str] = field(default_factory=set)
    sources: set[str] = field(default_factory=set)
    _up_waiters: list[Any] = field(default_factory=list)

    def expect(self, actors, sources) -> None:
        """The actors to be set up before the graph is up, and those (no inputs) that wait for it."""
        self.setting_up, self.sources = set(actors), set(sources)

    async def graph_up(self) -> None:
        """Return once every expected actor has been set up (its first setup returned or failed)."""
        if self.setting_up:
            fut = self.clock.new_future()
            self._up_waiters.append(fut)
            await fut

    def _set_up(self, name: str) -> None:
        if name in self.setting_up:
            self.setting_up.discard(name)
            if not self.setting_up:
                for fut in self._up_waiters:
                    self.clock.wake(fut)
                self._up_waiters.clear()

    def _event(self, source: str, kind: str, text: str) -> None:
        self.events.append(SupervisorEvent(self.clock.now_ns(), source, kind, text))
        log.info("%s %s: %s", source, kind, text)

    def on_failsafe(self, hook: FailsafeHook) -> None:
        self.failsafe_hooks.append(hook)

    async def failsafe(self, reason: str) -> None:
        """Call every failsafe hook (the vehicle graph wires "hover, then land" here)."""
        self.failsafe_reasons.append(reason)
        self._event("supervisor", "failsafe", reason)
        for hook in self.failsafe_hooks:
            result = hook(reason)
            if inspect.isawaitable(result):
                await result

    def watch(
        self, channel: Channel, deadline_s: float, failsafe: bool = True, startup_s: float = 0.0
    ) -> Watchdog:
        dog = Watchdog(channel, s_to_ns(deadline_s), failsafe, startup_ns=s_to_ns(startup_s))
        self.watchdogs.append(dog)
        return dog

    async def supervise(self, actor: Actor) -> None:
        """Run one actor under its restart policy until it finishes, fails for good or is stopped."""
        policy = self.policies.get(actor.name, RestartPolicy())
        health = self.health.setdefault(actor.name, ActorHealth())
        while True:
            health.status = "running"
            try:
                try:
                    await actor.setup()
                finally:
                    self._set_up(actor.name)
                if actor.name in self.sources:
                    await self.graph_up()
                await actor.run()
                health.status = "finished"
                return
            except asyncio.CancelledError:
                health.status = "stopped"
                raise
            except Exception as exc:  # noqa: BLE001 - any failure is handled by policy
                health.last_error = f"{type(exc).__name__}: {exc}"
                self._event(actor.name, "failure", health.last_error)
                log.debug("%s failed:\n%s", actor.name, traceback.format_exc())
                if policy.kind is Restart.NEVER:
                    health.status = "failed"
                    return
                if policy.kind is Restart.ESCALATE or health.restarts >= policy.max_restarts:
                    health.status = "failed"
                    why = "escalated" if policy.kind is Restart.ESCALATE else "passed its restart cap"
                    await self.failsafe(f"{actor.name} {why} ({health.last_error})")
                    return
                health.status = "restarting"
                delay = policy.backoff_s(health.restarts)
                health.restarts += 1
                self._event(actor.name, "restart", f"restart {health.restarts} in {delay:.3f} s")
                await self.clock.sleep(s_to_ns(delay))

    async def run_watchdogs(self, started_ns: int) -> None:
        """Check every watched stream at a quarter of the tightest deadline, from when the graph is up."""
        if not self.watchdogs:
            return
        await self.graph_up()
        started_ns = max(started_ns, self.clock.now_ns())
        period = max(1, min(d.deadline_ns for d in self.watchdogs) // 4)
        while True:
            await self.clock.sleep(period)
            now = self.clock.now_ns()
            for dog in self.watchdogs:
                last = dog.channel.last_put_ns
                age = now - last if last is not None else now - started_ns - dog.startup_ns
                if age > dog.deadline_ns and not dog.stale:
                    dog.stale = True
                    text = (
                        f"no message for {age / 1e9:.3f} s (deadline {dog.deadline_ns / 1e9:.3f} s)"
                        if last is not None
                        else f"no message {(now - started_ns) / 1e9:.3f} s after start (allowed "
                        f"{(dog.startup_ns + dog.deadline_ns) / 1e9:.3f} s)"
                    )
                    self._event(dog.channel.name, "stale", text)
                    if dog.failsafe:
                        await self.failsafe(f"stream {dog.channel.name} is stale: {text}")
                elif age <= dog.deadline_ns and dog.stale:
                    dog.stale = False
                    self._event(dog.channel.name, "fresh", "stream is back")
