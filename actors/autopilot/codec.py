"""MAVLink 2 framing with pymavlink: encode messages, parse a byte stream or datagrams, count what was bad."""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink


@dataclass
class CodecStats:
    frames_in: int = 0
    frames_out: int = 0
    bad_frames: int = 0  # CRC errors, truncation, garbage between frames
    unknown_frames: int = 0  # valid framing, a message id this dialect does not know


def parse_frames(parser: mavlink.MAVLink, data: bytes) -> tuple[list, int]:
    """Every message `parser` completes with `data` (bad-data records included), and how many frames
    raised while being decoded. A frame that raises has already been consumed, so the rest of the
    buffer is still parsed: one malformed frame cannot hide the good ones after it."""
    out, raised, chunk = [], 0, data
    while True:
        left = parser.buf_len() + len(chunk)
        try:
            msg = parser.parse_char(chunk)
        except Exception:  # noqa: BLE001 - pymavlink raises on some malformed input even when robust
            raised += 1
            if parser.buf_len() >= left:  # nothing consumed: stop rather than spin
                return out, raised
            chunk = b""
            continue
        chunk = b""
        if msg is None:
            return out, raised
        out.append(msg)


def new_parser(system_id: int = 0, component_id: int = 0) -> mavlink.MAVLink:
    """A pymavlink parser (robust: bad frames become bad-data records instead of exceptions)."""
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


class MavlinkCodec:
    """One end of a MAVLink conversation; `mav` offers every `*_encode` builder of the common dialect."""

    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = new_parser(system_id, component_id)
        self.stats = CodecStats()

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        self.stats.frames_out += 1
        return msg.pack(self.mav)

    def decode(self, data: bytes, whole: bool = False) -> list[mavlink.MAVLink_message]:
        """Every complete message in `data` (and in what was left over before); bad frames are counted.

        `whole`: `data` is one whole datagram, parsed afresh and alone, so a frame cut short or with a
        corrupt length cannot swallow the frames of the next datagram."""
        parser = new_parser() if whole else self.mav
        parsed, raised = parse_frames(parser, data)
        self.stats.bad_frames += raised
        out = []
        for msg in parsed:
            if isinstance(msg, mavlink.MAVLink_unknown):
                self.stats.unknown_frames += 1
            elif isinstance(msg, mavlink.MAVLink_bad_data):
                self.stats.bad_frames += 1
            else:
                self.stats.frames_in += 1
                out.append(msg)
        if whole and parser.buf_len():
            self.stats.bad_frames += 1  # a frame cut short by the datagram's end
        return out
