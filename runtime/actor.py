"""Actors: named units with typed ports and one small lifecycle (setup, run, teardown).

An actor declares its ports as class attributes::

    class Filter(Actor):
        imu = Input(ImuSample)
        odom = Output(Odometry)

        async def on_imu(self, msg: ImuSample) -> None:
            await self.odom.send(...)

A reactive actor (no `rate_hz`) gets each input message, oldest first, in `on_<port>`.
A periodic actor sets `rate_hz` and implements `tick()`, reading inputs without waiting.
"""

from __future__ import annotations

import math
from typing import Any, Generic, TypeVar

import numpy as np

from runtime.channel import Channel, Inbox, Policy
from runtime.clock import Clock, s_to_ns

T = TypeVar("T")


class Input(Generic[T]):
    """Declares an input port of one message type."""

    def __init__(self, msg_type: type[T], doc: str = "") -> None:
        self.msg_type = msg_type
        self.doc = doc
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name


class Output(Generic[T]):
    """Declares an output port of one message type."""

    def __init__(self, msg_type: type[T], doc: str = "") -> None:
        self.msg_type = msg_type
        self.doc = doc
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name


class InputPort(Generic[T]):
    def __init__(self, actor: Actor, name: str, msg_type: type[T]) -> None:
        self.actor = actor
        self.name = name
        self.msg_type = msg_type
        self.channel: Channel[T] | None = None

    @property
    def qualname(self) -> str:
        return f"{self.actor.name}.{self.name}"

    @property
    def connected(self) -> bool:
        return self.channel is not None

    async def get(self) -> T:
        if self.channel is None:
            raise RuntimeError(f"input {self.qualname} is not connected")
        return await self.channel.get()

    def get_nowait(self) -> T | None:
        return None if self.channel is None else self.channel.get_nowait()

    def drain(self) -> list[T]:
        return [] if self.channel is None else self.channel.drain()

    def latest(self) -> T | None:
        """The newest queued message (older ones are consumed), or None."""
        items = self.drain()
        return items[-1] if items else None


class OutputPort(Generic[T]):
    def __init__(self, actor: Actor, name: str, msg_type: type[T]) -> None:
        self.actor = actor
        self.name = name
        self.msg_type = msg_type
        self.channels: list[Channel[T]] = []

    @property
    def qualname(self) -> str:
        return f"{self.actor.name}.{self.name}"

    async def send(self, msg: T) -> None:
        for ch in self.channels:
            if ch.closed:
                ch.stats.dropped += 1
            else:
                await ch.put(msg)


class Actor:
    """Base class of every actor. Subclasses declare ports and override `tick` or `on_<port>`."""

    rate_hz: float | None = None

    def __init__(self, name: str, rate_hz: float | None = None) -> None:
        self.name = name
        if rate_hz is not None:
            # a period under 1 ns would never let the clock advance
            if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1e9):
                raise ValueError(f"actor {name}: rate_hz must be a finite number in (0, 1e9], got {rate_hz}")
            self.rate_hz = float(rate_hz)
        self.clock: Clock | None = None
        self.rng: np.random.Generator | None = None
        self.inbox: Inbox | None = None
        self.waiting = False  # parked between ticks or for input: safe to stop
        self._in_hand: tuple[str, Any] | None = None  # taken from a channel, not yet handled
        self.inputs: dict[str, InputPort] = {}
        self.outputs: dict[str, OutputPort] = {}
        for cls in reversed(type(self).__mro__):
            for attr, spec in vars(cls).items():
                if isinstance(spec, Input):
                    self.inputs[attr] = InputPort(self, attr, spec.msg_type)
                elif isinstance(spec, Output):
                    self.outputs[attr] = OutputPort(self, attr, spec.msg_type)
        for attr, port in {**self.inputs, **self.outputs}.items():
            setattr(self, attr, port)

    # -- wiring (the graph calls these) ---------------------------------------------------
    def bind(self, clock: Clock, rng: np.random.Generator) -> None:
        self.clock = clock
        self.rng = rng
        self.inbox = Inbox(clock)

    def attach_input(self, port: str, capacity: int, policy: Policy | str) -> Channel:
        inp = self.inputs[port]
        if inp.channel is None:
            assert self.clock is not None and self.inbox is not None
            inp.channel = Channel(inp.qualname, inp.msg_type, self.clock, capacity, policy)
            inp.channel.inbox = self.inbox
        return inp.channel

    # -- lifecycle -------------------------------------------------------------------------
    async def setup(self) -> None:
        """Open devices and files; called before `run` and again after each restart."""

    async def teardown(self) -> None:
        """Release what `setup` took; called once when the graph stops."""

    async def tick(self) -> None:
        raise TypeError(f"{type(self).__name__} sets rate_hz but has no tick()")

    async def handle(self, port: str, msg: Any) -> None:
        handler = getattr(self, f"on_{port}", None)
        if handler is None:
            raise TypeError(f"{type(self).__name__} receives on {port!r} but has no on_{port}()")
        await handler(msg)

    async def next_message(self) -> tuple[str, Any]:
        """The oldest message across this actor's inputs, waiting if there is none.

        A message whose handler raised is handed out again first, so a restart loses nothing.
        """
        assert self.inbox is not None
        if self._in_hand is not None:
            return self._in_hand
        while True:
            best, best_seq = None, None
            for name, port in self.inputs.items():
                seq = port.channel.head_seq() if port.channel is not None else None
                if seq is not None and (best_seq is None or seq < best_seq):
                    best, best_seq = name, seq
            if best is not None:
                return best, self.inputs[best].get_nowait()
            self.waiting = True
            try:
                await self.inbox.wait()
            finally:
                self.waiting = False

    def safe_to_stop(self, parked: bool) -> bool:
        """No message in hand, and waiting between ticks or for input (or parked, for a custom run)."""
        return self._in_hand is None and (self.waiting or parked)

    async def run(self) -> None:
        """Tick at `rate_hz`, or react to inputs; override for anything else."""
        assert self.clock is not None
        if self.rate_hz:
            period = s_to_ns(1.0 / self.rate_hz)
            next_ns = self.clock.now_ns()
            while True:
                await self.tick()
                next_ns += period
                self.waiting = True
                try:
                    await self.clock.sleep_until(next_ns)
                finally:
                    self.waiting = False
        elif self.inputs:
            while True:
                self._in_hand = await self.next_message()
                await self.handle(*self._in_hand)
                self._in_hand = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"
