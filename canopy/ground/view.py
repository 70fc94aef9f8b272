"""What the ground station knows of each vehicle, folded from its MQTT topics.

Per vehicle: status (online/offline), latest state (mode, armed, position, speed, battery), health
(actors running or failed, channel drops), the live count preview (``final: false``) and the final
count (``final: true``) kept apart, the last event, and the acknowledgements of commands.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rich.markup import escape

ACK_HISTORY = 20


@dataclass
class Vehicle:
    vehicle_id: str
    status: str = "?"
    state: dict[str, Any] | None = None
    health: dict[str, Any] | None = None
    count: dict[str, Any] | None = None  # the latest count message, live or final
    live_count: dict[str, Any] | None = None
    final_count: dict[str, Any] | None = None
    last_event: dict[str, Any] | None = None
    events: int = 0
    acks: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=ACK_HISTORY))
    last_seen: float = 0.0

    @property
    def last_ack(self) -> dict[str, Any] | None:
        return self.acks[-1] if self.acks else None

    def as_json(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "state": self.state,
            "health": self.health,
            "count": self.count,
            "live_count": self.live_count,
            "final_count": self.final_count,
            "last_event": self.last_event,
            "events": self.events,
            "last_ack": self.last_ack,
            "acks": list(self.acks),
        }


@dataclass
class GroundView:
    only: set[str] | None = None
    vehicles: dict[str, Vehicle] = field(default_factory=dict)
    bad_messages: int = 0

    def update(self, topic: str, payload: bytes) -> str | None:
        """Fold one MQTT message in; the topic's kind (``state``, ``cmd/ack``, ...), or None if it was
        not a vehicle's message or did not parse."""
        parts = topic.split("/")
        if len(parts) < 3 or parts[0] != "canopy":
            return None
        vid, kind = parts[1], "/".join(parts[2:])
        if self.only is not None and vid not in self.only:
            return None
        if kind == "cmd":
            return None  # commands going out (ours or another station's): not vehicle data
        v = self.vehicles.setdefault(vid, Vehicle(vid))
        v.last_seen = time.monotonic()
        if kind == "status":
            v.status = payload.decode("utf-8", "replace")[:16]
            return kind
        try:
            body = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError):
            self.bad_messages += 1
            return None
        if not isinstance(body, dict):
            self.bad_messages += 1
            return None
        if kind == "state":
            v.state = body
        elif kind == "health":
            v.health = body
        elif kind == "count":
            v.count = body
            if body.get("final") is True:
                v.final_count = body
            else:
                v.live_count = body
        elif kind == "events":
            v.last_event, v.events = body, v.events + 1
        elif kind == "cmd/ack":
            v.acks.append(body)
        else:
            return None
        return kind

    def table(self):
        from rich.table import Table

        t = Table(title=f"canopy ground: {len(self.vehicles)} vehicle(s)", expand=False)
        for col in COLUMNS:
            t.add_column(col)
        for vid in sorted(self.vehicles):
            t.add_row(*self.row(self.vehicles[vid]))
        return t

    @staticmethod
    def row(v: Vehicle) -> list[str]:
        """The vehicle's table row, in rich markup, in the order of `COLUMNS`."""
        s = v.state or {}
        status = {"online": "[green]online[/]", "offline": "[red]offline[/]"}.get(v.status, escape(v.status))
        pos = s.get("position_m")
        position = ", ".join(f"{x:.1f}" for x in pos) if _numbers(pos, 3) else "-"
        vel = s.get("velocity_mps")
        speed = f"{math.sqrt(sum(x * x for x in vel)):.2f}" if _numbers(vel, 3) else "-"
        batt = s.get("battery_v")
        rem = s.get("battery_remaining")
        battery = f"{batt:.1f} V" if _numbers([batt], 1) else "-"
        if _numbers([rem], 1):
            battery += f" {100 * rem:.0f}%"
        armed = {True: "yes", False: "no"}.get(s["armed"]) if isinstance(s.get("armed"), bool) else "-"
        return [
            escape(v.vehicle_id),
            status,
            escape(str(s.get("mode") or "-")),
            armed,
            position,
            speed,
            battery,
            escape(count_text(v)),
            _health(v.health),
            escape(ack_text(v.last_ack)),  # reasons and events are the vehicle's text, not markup
            escape(_event(v.last_event)),
        ]

    def as_json(self) -> dict[str, Any]:
        return {vid: v.as_json() for vid, v in sorted(self.vehicles.items())}


COLUMNS = (
    "vehicle",
    "status",
    "mode",
    "armed",
    "position m",
    "speed m/s",
    "battery",
    "count",
    "health",
    "last ack",
    "last event",
)


def count_text(v: Vehicle) -> str:
    """``42 final`` once the final count is in (with the last preview beside it), else ``12 live``."""
    final, live = v.final_count or {}, v.live_count or {}
    if "count" in final:
        text = f"{final['count']} final"
        if "count" in live:
            text += f" (live {live['count']})"
        return text
    if "count" in live:
        return f"{live['count']} live"
    return "-"


def per_tree_text(c: dict[str, Any] | None) -> str:
    per_tree = (c or {}).get("per_tree")
    if not isinstance(per_tree, dict) or not per_tree:
        return "-"
    return ", ".join(f"{tree}: {n}" for tree, n in sorted(per_tree.items()))


def ack_text(ack: dict[str, Any] | None) -> str:
    """``land accepted`` or ``land refused: <the vehicle's reason>``."""
    if not ack:
        return "-"
    action = ack.get("action") or "command"
    if ack.get("accepted") is True:
        return f"{action} accepted"
    return f"{action} refused: {ack.get('reason', '?')}"


def _numbers(x: Any, n: int) -> bool:
    """A list of `n` finite numbers (anyone may publish on a vehicle's topics: never trust a shape)."""
    if not (isinstance(x, list) and len(x) == n):
        return False
    try:
        return all(isinstance(v, int | float) and math.isfinite(v) for v in x)
    except OverflowError:  # an integer too large for a float
        return False


def _health(h: dict[str, Any] | None) -> str:
    if not h:
        return "-"
    actors = h.get("actors")
    actors = actors if isinstance(actors, dict) else {}
    channels = h.get("channels")
    channels = channels if isinstance(channels, dict) else {}
    bad = [
        n for n, a in actors.items() if isinstance(a, dict) and a.get("status") in ("failed", "restarting")
    ]
    drops = sum(
        c["dropped"] for c in channels.values() if isinstance(c, dict) and type(c.get("dropped")) is int
    )
    text = f"{len(actors) - len(bad)}/{len(actors)} ok" if actors else "no actors"
    if bad:
        text += f" [red]failed: {escape(', '.join(sorted(bad)[:3]))}[/]"
    text += f", {drops} drops"
    if h.get("failsafe"):
        text += " [red]FAILSAFE[/]"
    return text


def _event(e: dict[str, Any] | None) -> str:
    if not e:
        return "-"
    text = f"{e.get('level', '')} {e.get('source', '')}: {e.get('text', '')}"
    return text[:60]
