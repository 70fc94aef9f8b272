"""The simulated flight controller's parameters: a few real PX4 names, with PX4's meaning and limits.

The table is what the MAVLink parameter protocol serves (PARAM_VALUE with MAV_PARAM_TYPE_REAL32, a
fixed index per name); the flight controller reads its values where PX4 uses them, so a PARAM_SET
takes effect at once. A value is refused unless it is finite, inside its limits and, for an action
parameter, one this simulator flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ParamSpec:
    name: str  # at most 16 characters (MAVLink's param_id)
    default: float
    low: float
    high: float
    doc: str
    choices: tuple[float, ...] = ()  # an enumeration's accepted values; empty for a continuous one


# COM_OBL_RC_ACT values this simulator flies. PX4's list also has 2 manual, 3 return, 6 terminate and
# 7 disarm: there are no sticks and no return mode here, and terminate or disarm would drop the vehicle.
OBL_POSITION, OBL_ALTITUDE, OBL_LAND, OBL_HOLD = 0.0, 1.0, 4.0, 5.0


def px4_specs(
    offboard_loss_timeout_s: float,
    offboard_loss_action: float,
    max_xy_speed_mps: float,
    low_battery_fraction: float,
    takeoff_altitude_m: float,
) -> tuple[ParamSpec, ...]:
    return (
        ParamSpec("COM_OF_LOSS_T", offboard_loss_timeout_s, 0.0, 60.0, "offboard setpoint loss timeout (s)"),
        ParamSpec(
            "COM_OBL_RC_ACT",
            offboard_loss_action,
            0.0,
            7.0,
            "action on offboard loss: 0 position, 1 altitude, 5 hold (hold, then land), 4 land",
            (OBL_POSITION, OBL_ALTITUDE, OBL_LAND, OBL_HOLD),
        ),
        ParamSpec(
            "MPC_XY_VEL_MAX", max_xy_speed_mps, 0.0, 20.0, "horizontal speed limit in hold and land (m/s)"
        ),
        # PX4 allows 0.12 .. 0.5; the lower limit here is wider so the simulator's default of 0.1 fits
        ParamSpec(
            "BAT_LOW_THR", low_battery_fraction, 0.05, 0.5, "low battery: warn, refuse to arm (fraction)"
        ),
        ParamSpec("MIS_TAKEOFF_ALT", takeoff_altitude_m, 0.0, 80.0, "takeoff altitude above home (m)"),
    )


class ParamTable:
    """Values by name, in a fixed order (the protocol's param_index), kept as the 32-bit floats the
    protocol carries, so what the simulator uses is what a ground station reads."""

    def __init__(self, specs: tuple[ParamSpec, ...]) -> None:
        self.specs = specs
        self._index = {s.name: i for i, s in enumerate(specs)}
        self._values = [_real32(s.default) for s in specs]
        for s in specs:
            if len(s.name) > 16:
                raise ValueError(f"parameter {s.name!r}: MAVLink names have at most 16 characters")
            why = self.check(s.name, s.default)
            if why:
                raise ValueError(f"parameter {s.name}: default {why}")

    def __len__(self) -> int:
        return len(self.specs)

    def __getitem__(self, name: str) -> float:
        return self._values[self._index[name]]

    def index(self, name: str) -> int | None:
        return self._index.get(name)

    def name(self, index: int) -> str | None:
        return self.specs[index].name if 0 <= index < len(self.specs) else None

    def check(self, name: str, value: float) -> str:
        """Why `value` is refused for `name`, or "" when it is accepted."""
        spec = self.specs[self._index[name]]
        if not math.isfinite(value):
            return f"{value} is not finite"
        if not spec.low <= value <= spec.high:
            return f"{value:g} is outside {spec.low:g}..{spec.high:g}"
        if spec.choices and value not in spec.choices:
            return f"{value:g} is not one of {', '.join(f'{c:g}' for c in spec.choices)}"
        return ""

    def set(self, name: str, value: float) -> str:
        """Set `name` to `value` unless refused; returns why it was refused ("" when set)."""
        why = self.check(name, value)
        if not why:
            self._values[self._index[name]] = _real32(value)
        return why


def _real32(value: float) -> float:
    return float(np.float32(value))
