"""Hostile MAVLink for tests: well-formed frames with NaN, infinities and out-of-range values in any
field of any message, corrupted frames and garbage, all from a seeded numpy generator.

The field layout comes from pymavlink's own message classes, so every field of every message the
flight controller accepts is drawn, not only the ones a hand-written list remembers.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

# what the simulated flight controller acts on (its _on_<name> handlers)
ACCEPTED = (
    "HEARTBEAT",
    "TIMESYNC",
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "PARAM_SET",
    "MISSION_REQUEST_LIST",
    "STATUSTEXT",
    "SET_ATTITUDE_TARGET",
    "COMMAND_LONG",
    "COMMAND_INT",
)
BAD_FLOATS = (math.nan, -math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -1e30, 1e30)
PLAIN_FLOATS = (0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 6.0, 21196.0, -1.0, 1e6, 242.0, 33.0)
COMMANDS = (21, 22, 176, 400, 511, 512, 520, 0, 65535)
PARAM_NAMES = (b"COM_OF_LOSS_T", b"COM_OBL_RC_ACT", b"MPC_XY_VEL_MAX", b"BAT_LOW_THR", b"MIS_TAKEOFF_ALT")
_INT_RANGES = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def message_class(name: str):
    return getattr(mavlink, f"MAVLink_{name.lower()}_message")


class HostileSource:
    """Frames from one (system, component); `finite_share` of the float fields are drawn plain, the
    rest NaN, infinite or absurd (`finite_share` 0: every float field is hostile)."""

    def __init__(self, rng: np.random.Generator, finite_share: float = 0.5, system=255, component=190):
        self.rng = rng
        self.finite_share = finite_share
        self.mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        self._block: list[float] = []

    def _u(self) -> float:
        """The next uniform draw in [0, 1) (drawn from the generator a block at a time: scalar draws
        would make a storm of ten thousand frames take seconds)."""
        if not self._block:
            self._block = self.rng.random(4096).tolist()
        return self._block.pop()

    def _pick(self, seq):
        return seq[int(self._u() * len(seq))]

    def _between(self, lo: int, hi: int) -> int:
        return min(hi, lo + int(self._u() * (hi - lo + 1)))

    def _float(self) -> float:
        if self._u() < self.finite_share:
            return float(self._pick(PLAIN_FLOATS)) if self._u() < 0.6 else (self._u() - 0.5) * 40.0
        return float(self._pick(BAD_FLOATS))

    def _int(self, name: str, ctype: str) -> int:
        lo, hi = _INT_RANGES[ctype]
        if name in ("target_system", "target_component"):
            return self._pick([0, 1, 1, 1, 1, self._between(lo, hi)])
        if name == "command":
            return self._pick(COMMANDS)
        if name == "type_mask" and self._u() < 0.7:
            return self._pick([0, 128, 64, 7, 135, 199, 255])
        return self._pick([lo, hi, 0, 1, self._between(lo, hi)])

    def _bytes(self, n: int) -> bytes:
        return self.rng.bytes(n)

    def message(self, name: str):
        cls = message_class(name)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        args = []
        for field, ctype in zip(cls.fieldnames, cls.fieldtypes):
            n = lengths[field]
            if ctype == "char":
                if field == "param_id" and self._u() < 0.6:
                    args.append(self._pick(PARAM_NAMES))
                else:
                    args.append(self._bytes(self._between(0, n)))
            elif ctype in ("float", "double"):
                args.append([self._float() for _ in range(n)] if n else self._float())
            elif n:
                args.append([self._int(field, ctype) for _ in range(n)])
            else:
                args.append(self._int(field, ctype))
        return cls(*args)

    def frame(self, name: str | None = None) -> bytes:
        name = name or self._pick(ACCEPTED)
        return self.message(name).pack(self.mav)

    def corrupt(self, frame: bytes) -> bytes:
        """A frame spoiled in one of the ways a link spoils them, or plain garbage."""
        b = bytearray(frame)
        kind = self._between(0, 5)
        if kind == 0:  # flipped bits anywhere
            for _ in range(self._between(1, 3)):
                b[self._between(0, len(b) - 1)] ^= 1 << self._between(0, 7)
        elif kind == 1:  # a length byte that claims more (or less) than is there
            b[1] = self._between(0, 255)
        elif kind == 2:  # cut short
            b = b[: self._between(1, len(b) - 1)]
        elif kind == 3:  # garbage before a frame start
            b = bytearray(self._bytes(self._between(1, 40))) + b
        elif kind == 4:  # incompat flags: signed or unknown
            b[2] = self._between(1, 255)
        else:  # noise alone
            return self._bytes(self._between(1, 300))
        return bytes(b)

    def storm(self, n: int, corrupt_share: float = 0.25) -> list[bytes]:
        """`n` hostile frames: every accepted message in turn, some of them corrupted."""
        out = []
        for i in range(n):
            f = self.frame(ACCEPTED[i % len(ACCEPTED)])
            out.append(self.corrupt(f) if self._u() < corrupt_share else f)
        return out
