"""The telemetry actor: flight state out to the ground station, validated commands in.

Topics under ``canopy/<vehicle_id>/``:

| topic      | what                                          | QoS | retained |
|------------|-----------------------------------------------|-----|----------|
| `state`    | pose, velocity, battery, mode at `state_hz`   | 0   | no       |
| `status`   | ``online`` / ``offline`` (also the last will) | 1   | yes      |
| `events`   | every `Event` received or raised here         | 1   | no       |
| `health`   | actor status and channel drops at `health_hz` | 0   | no       |
| `count`    | preview in flight (QoS 0), final one (QoS 1)  | 0/1 | yes      |
| `cmd`      | commands in (see `commands.py`)               | 1   |          |
| `cmd/ack`  | the verdict on each command                   | 1   | no       |

The `count` payload is one JSON object: ``stamp_ns`` (when it was made), ``count`` (fruit),
``per_tree`` (tree id as a string -> fruit; every mission tree listed, ``"-1"`` for fruit on no tree)
and ``final``. ``final: false`` is the preview during flight (fruit tracks confirmed so far, each on the
trunk nearest the ray through its box), about once a second; ``final: true`` is the post-flight count
from the flight's own log, with ``log`` (the MCAP file) and ``count_json`` (the count's file, beside it).
Both are retained, so a ground station that connects later still sees the latest.

The actor never awaits the network: it puts JSON into the bounded `OutgoingBuffer` and the
`MqttLink` task sends it. Accepted commands go out on `command` at the next tick (at most
1/`rate_hz` later); refused ones become a warning `Event` on `events_out` and never leave here.
"""

from __future__ import annotations

import json
import math
import re
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from actors.messages import Command, Event, FlightControllerState, FruitCount, Odometry
from actors.telemetry.buffer import Outgoing, OutgoingBuffer
from actors.telemetry.commands import CommandValidator, Verdict
from actors.telemetry.mqtt import LinkConfig, MqttLink
from runtime import Actor, Graph, Input, Output, s_to_ns

_VEHICLE_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def _clean(value: Any) -> Any:
    """JSON-safe: arrays to lists, non-finite floats to null."""
    if isinstance(value, np.ndarray):
        return [_clean(v) for v in value.tolist()]
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _json(obj: Any) -> bytes:
    return json.dumps(_clean(obj), separators=(",", ":"), allow_nan=False).encode()


class Telemetry(Actor):
    odometry = Input(Odometry, "wire with policy latest")
    fc_state = Input(FlightControllerState, "wire with policy latest")
    events = Input(Event, "wire with drop_oldest and room (events are kept)")
    count = Input(FruitCount, "live and final counts")
    command = Output(Command, "validated operator commands, to the autopilot side")
    events_out = Output(Event, "link changes and refused commands")

    def __init__(
        self,
        name: str,
        vehicle_id: str,
        link: LinkConfig | dict,
        command_token: str = "",
        rate_hz: float = 10.0,
        state_hz: float = 5.0,
        health_hz: float = 1.0,
        health: Callable[[], dict] | None = None,
        state_capacity: int = 20,
        reliable_capacity: int = 1000,
    ) -> None:
        super().__init__(name, rate_hz=rate_hz)
        if isinstance(link, dict):  # from a graph file: a table of LinkConfig fields
            known = set(LinkConfig.__dataclass_fields__)
            if extra := sorted(set(link) - known):
                raise ValueError(
                    f"telemetry {name}: unknown link key(s) {extra}; expected some of {sorted(known)}"
                )
            link = LinkConfig(**link)
        if not _VEHICLE_ID.match(vehicle_id):
            raise ValueError(f"telemetry vehicle_id {vehicle_id!r}: expected 1 to 64 of A-Z a-z 0-9 _ -")
        if not (0 < state_hz <= rate_hz and 0 < health_hz <= rate_hz):
            raise ValueError("telemetry: expected 0 < state_hz, health_hz <= rate_hz")
        self.vehicle_id = vehicle_id
        self.base = f"canopy/{vehicle_id}"
        self.link_config = link
        self.validator = CommandValidator(vehicle_id, command_token)
        self.state_period = s_to_ns(1.0 / state_hz)
        self.health_period = s_to_ns(1.0 / health_hz)
        self.health_source = health
        self.buffer = OutgoingBuffer(state_capacity, reliable_capacity)
        self.link: MqttLink | None = None
        self._accepted: deque[Verdict] = deque()
        self._local_events: deque[Event] = deque()
        self._odom: Odometry | None = None
        self._fc: FlightControllerState | None = None
        self._next_state: int | None = None
        self._next_health: int | None = None
        self.published_states = 0
        self.refused = 0

    # -- lifecycle -------------------------------------------------------------------------
    async def setup(self) -> None:
        if self.link is None:  # a restart keeps the link and its buffer
            self.link = MqttLink(
                self.link_config, self.vehicle_id, self.buffer, self._on_command, self._on_link
            )
        self.link.start()

    async def teardown(self) -> None:
        if self.link is not None:
            await self.link.stop()

    # -- from the link task (same event loop; never awaits) ---------------------------------------
    def _now(self) -> int:
        return self.clock.now_ns() if self.clock is not None else 0

    def _on_command(self, payload: bytes) -> None:
        verdict = self.validator.check(payload)
        self._put(f"{self.base}/cmd/ack", verdict.ack(self.vehicle_id), qos=1)
        if verdict.accepted:
            self._accepted.append(verdict)
        else:
            self.refused += 1
            self._local_events.append(
                Event(
                    self._now(),
                    self.name,
                    "command_refused",
                    f"refused a command: {verdict.reason}",
                    "warning",
                )
            )

    def _on_link(self, up: bool, text: str) -> None:
        kind, level = ("link_up", "info") if up else ("link_down", "warning")
        self._local_events.append(Event(self._now(), self.name, kind, text, level))

    def _put(self, topic: str, obj: Any, qos: int = 0, retain: bool = False) -> None:
        self.buffer.put(Outgoing(topic, _json(obj), qos, retain))

    # -- the tick ----------------------------------------------------------------------------
    async def tick(self) -> None:
        now = self._now()
        self._odom = self.odometry.latest() or self._odom
        self._fc = self.fc_state.latest() or self._fc
        for ev in self.events.drain():
            self._put(f"{self.base}/events", self._event_json(ev), qos=1)
        for c in self.count.drain():
            body = {"stamp_ns": c.stamp_ns, "count": c.count, "per_tree": c.per_tree, "final": c.final}
            if c.final:
                body.update(log=c.log, count_json=c.count_json)
            self._put(f"{self.base}/count", body, qos=1 if c.final else 0, retain=True)
        if self._next_state is None or now >= self._next_state:
            self._next_state = now + self.state_period
            self._put(f"{self.base}/state", self._state_json(now))
            self.published_states += 1
        if self._next_health is None or now >= self._next_health:
            self._next_health = now + self.health_period
            self._put(f"{self.base}/health", self._health_json(now))
        while self._local_events:
            ev = self._local_events.popleft()
            self._put(f"{self.base}/events", self._event_json(ev), qos=1)
            await self.events_out.send(ev)
        while self._accepted:
            v = self._accepted.popleft()
            await self.command.send(Command(now, v.action, source="ground", request_id=v.request_id))

    def _event_json(self, ev: Event) -> dict:
        return {
            "stamp_ns": ev.stamp_ns,
            "source": ev.source,
            "kind": ev.kind,
            "text": ev.text,
            "level": ev.level,
        }

    def _state_json(self, now: int) -> dict:
        o, fc = self._odom, self._fc
        return {
            "vehicle_id": self.vehicle_id,
            "stamp_ns": now,
            "pose_stamp_ns": o.stamp_ns if o else None,
            "position_m": o.position_m if o else None,
            "orientation_wxyz": o.orientation_wxyz if o else None,
            "velocity_mps": o.velocity_mps if o else None,
            "mode": fc.mode if fc else None,
            "armed": fc.armed if fc else None,
            "battery_v": fc.battery_v if fc else None,
            "battery_remaining": fc.battery_remaining if fc else None,
            "fc_link_ok": fc.link_ok if fc else None,
        }

    def _health_json(self, now: int) -> dict:
        body: dict[str, Any] = {"vehicle_id": self.vehicle_id, "stamp_ns": now}
        if self.health_source is not None:
            try:
                body.update(self.health_source())
            except Exception as exc:  # noqa: BLE001 - health must never take telemetry down
                body["error"] = f"health source failed: {type(exc).__name__}: {exc}"
        link = self.link.stats() if self.link is not None else {}
        body["telemetry"] = {**link, "refused_commands": self.refused}
        return body


def connect_telemetry(
    graph: Graph,
    telemetry: str,
    odometry: str | None = None,
    fc_state: str | None = None,
    events: list[str] = (),
    count: str | None = None,
    command_to: str | None = None,
) -> None:
    """Wire a telemetry actor with the policies it expects ("actor.port" for each stream).

    Odometry and FC state: `latest` (only the newest matters); events: `drop_oldest` with room for
    256 (telemetry drains them every tick); counts: `drop_oldest` x16; commands out: `block`.
    """
    if odometry:
        graph.connect(odometry, f"{telemetry}.odometry", policy="latest")
    if fc_state:
        graph.connect(fc_state, f"{telemetry}.fc_state", policy="latest")
    for src in events:
        graph.connect(src, f"{telemetry}.events", policy="drop_oldest", capacity=256)
    if count:
        graph.connect(count, f"{telemetry}.count", policy="drop_oldest", capacity=16)
    if command_to:
        graph.connect(f"{telemetry}.command", command_to, policy="block", capacity=8)
