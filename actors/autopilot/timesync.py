"""The flight controller's time in companion time, from MAVLink TIMESYNC exchanges.

A request carries ``tc1 = 0, ts1 = our time (ns)``; the flight controller answers ``tc1 = its time (ns),
ts1 = our ts1``. With the answer arriving at our time ``t4``, the round trip is ``t4 - ts1`` and, if the
two legs took as long, the FC read its clock at our ``(ts1 + t4) / 2``: one sample of
``offset = companion - fc = (ts1 + t4) / 2 - tc1``, wrong by at most half the round trip.

`TimesyncFilter` rejects round trips over `max_rtt_ns` and, over a window of recent samples, averages
the offsets of the quickest quarter (the least asymmetric exchanges). PX4 also asks us (``tc1 = 0`` in
its request); we answer with our time so that PX4 can map our stamps too.

`TimesyncAutopilotLink` is the autopilot link with TIMESYNC: it runs the exchange at
`timesync_period_s`, answers PX4's requests, asks PX4 for HIGHRES_IMU at `imu_rate_hz`, and stamps
each IMU sample with its ``time_usec`` mapped to our clock (the arrival time until the first sample).
It also counts the commands still waiting for their acknowledgement, so that the daemon can wait for a
last disarm before it stops.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

from actors.autopilot.actor import AutopilotLink
from actors.autopilot.codec import MavlinkCodec
from actors.autopilot.protocol import AutopilotConfig, CompanionProtocol
from actors.messages import ImuSample
from runtime import s_to_ns

CMD_SET_MESSAGE_INTERVAL = 511
MSG_ID_HIGHRES_IMU = 105


class TimesyncFilter:
    """Offset companion - FC (ns) from TIMESYNC samples; None until the first accepted sample."""

    def __init__(self, window: int = 32, max_rtt_ns: int = 50_000_000) -> None:
        self._samples: deque[tuple[int, int]] = deque(maxlen=window)  # (rtt, offset)
        self.max_rtt_ns = int(max_rtt_ns)
        self.offset_ns: int | None = None
        self.accepted = 0
        self.rejected = 0

    def add(self, ts1_ns: int, tc1_ns: int, t4_ns: int) -> bool:
        """One answered request; False when it is refused (negative or too long a round trip)."""
        rtt = int(t4_ns) - int(ts1_ns)
        if rtt < 0 or rtt > self.max_rtt_ns:
            self.rejected += 1
            return False
        offset = (int(ts1_ns) + int(t4_ns)) // 2 - int(tc1_ns)
        self._samples.append((rtt, offset))
        quick = sorted(self._samples)[: max(1, len(self._samples) // 4)]
        self.offset_ns = int(round(sum(o for _, o in quick) / len(quick)))
        self.accepted += 1
        return True

    @property
    def rtt_ns(self) -> int | None:
        return min(r for r, _ in self._samples) if self._samples else None

    def to_companion_ns(self, fc_ns: int) -> int | None:
        return None if self.offset_ns is None else int(fc_ns) + self.offset_ns


class _KeepingCodec(MavlinkCodec):
    """A codec that also keeps the messages of the last `decode` (the protocol reads their raw fields)."""

    def __init__(self, system_id: int, component_id: int) -> None:
        super().__init__(system_id, component_id)
        self.last: list[Any] = []

    def decode(self, data: bytes, whole: bool = False) -> list[Any]:
        self.last = super().decode(data, whole)
        return self.last


class TimesyncProtocol(CompanionProtocol):
    """The companion protocol plus TIMESYNC, with HIGHRES_IMU restamped in companion time."""

    def __init__(self, config: AutopilotConfig, filt: TimesyncFilter | None = None) -> None:
        super().__init__(config)
        self.codec = _KeepingCodec(config.system_id, config.component_id)
        self.filter = filt or TimesyncFilter()
        self.send: Callable[[bytes], None] | None = None  # set by the actor: writes to the link
        self._pending: dict[int, int] = {}  # our ts1 -> sent (the answers we wait for)
        self.answered = 0  # requests from the FC we answered
        self.imu_mapped = 0
        self.imu_unmapped = 0

    def timesync_request(self, now_ns: int) -> bytes:
        self._pending[int(now_ns)] = int(now_ns)
        while len(self._pending) > 16:
            self._pending.pop(next(iter(self._pending)))
        return self.codec.encode(self.codec.mav.timesync_encode(0, int(now_ns)))

    def message_interval(self, msg_id: int, rate_hz: float) -> bytes:
        return self.command(CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / rate_hz)

    def receive(self, data: bytes, now_ns: int, whole: bool = False) -> list[Any]:
        out = super().receive(data, now_ns, whole)
        imu_stamps = []
        for msg in self.codec.last:
            kind = msg.get_type()
            if kind == "TIMESYNC":
                self._on_timesync(msg, now_ns)
            elif kind == "HIGHRES_IMU":
                imu_stamps.append(self.filter.to_companion_ns(int(msg.time_usec) * 1000))
        if not imu_stamps:
            return out
        stamps = iter(imu_stamps)
        restamped = []
        for m in out:
            if isinstance(m, ImuSample):
                t = next(stamps, None)
                if t is None:
                    self.imu_unmapped += 1
                else:
                    self.imu_mapped += 1
                    m = ImuSample(t, m.accel_mps2, m.gyro_rps)
            restamped.append(m)
        return restamped

    def _on_timesync(self, msg: Any, now_ns: int) -> None:
        if msg.get_srcComponent() != self.config.target_component:
            return
        if msg.tc1 == 0:  # the FC asks for our time
            if self.send is not None:
                self.send(self.codec.encode(self.codec.mav.timesync_encode(int(now_ns), int(msg.ts1))))
                self.answered += 1
        elif self._pending.pop(int(msg.ts1), None) is not None:
            self.filter.add(int(msg.ts1), int(msg.tc1), now_ns)


class TimesyncAutopilotLink(AutopilotLink):
    """`AutopilotLink` plus TIMESYNC, the FC's IMU in companion time (IMU source `flight_controller`)."""

    def __init__(
        self,
        name: str,
        config: AutopilotConfig | dict | None = None,
        link=None,
        timesync_period_s: float = 0.5,
        imu_rate_hz: float | None = None,
        max_rtt_s: float = 0.05,
    ) -> None:
        super().__init__(name, config, link)
        if timesync_period_s <= 0:
            raise ValueError(f"actor {name}: timesync_period_s must be positive, got {timesync_period_s}")
        self.proto = TimesyncProtocol(self.config, TimesyncFilter(max_rtt_ns=s_to_ns(max_rtt_s)))
        self.timesync_period_ns = s_to_ns(timesync_period_s)
        self.imu_rate_hz = imu_rate_hz
        self.commands_pending = 0  # COMMAND_LONGs sent and not yet accepted or given up
        self.command_results: list[tuple[str, bool]] = []  # (what, accepted), in order of completion

    async def setup(self) -> None:
        await super().setup()
        self.proto.send = self.link.write

    async def _command(self, what: str, frame: bytes, command_id: int) -> bool:
        self.commands_pending += 1
        try:
            ok = await super()._command(what, frame, command_id)
        finally:
            self.commands_pending -= 1
        self.command_results.append((what, ok))
        return ok

    async def run(self) -> None:
        task = self.clock.spawn(self._timesync_loop(), f"{self.name}:timesync")
        try:
            await super().run()
        finally:
            task.cancel()

    async def _timesync_loop(self) -> None:
        asked_rate = self.imu_rate_hz is None
        synced = False
        while True:
            self.link.write(self.proto.timesync_request(self.clock.now_ns()))
            if not asked_rate and self.proto.fc.link_ok:
                asked_rate = True
                frame = self.proto.message_interval(MSG_ID_HIGHRES_IMU, self.imu_rate_hz)
                self._tasks.append(
                    self.clock.spawn(
                        self._command("HIGHRES_IMU rate", frame, CMD_SET_MESSAGE_INTERVAL), "imu-rate"
                    )
                )
            if not synced and self.proto.filter.offset_ns is not None:
                synced = True
                f = self.proto.filter
                await self._event(
                    "timesync",
                    f"FC clock mapped: offset {f.offset_ns / 1e9:.6f} s, round trip {f.rtt_ns / 1e6:.2f} ms",
                )
            await self.clock.sleep(self.timesync_period_ns)
