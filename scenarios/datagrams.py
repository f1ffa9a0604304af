"""One UDP datagram -> the MAVLink messages in it, whatever the bytes: the receive rule every
port shares (vehicle links, agents, GCS tools, the MQTT bridge).

A MAVLink peer's datagram starts with a frame and never splits one, so: a datagram that does
not start with a magic byte is dropped unparsed (cheap under a flood); a frame cut short at
the end is dropped, and the parser reset so it cannot swallow the next datagram's first
frame; bytes that do not decode (pymavlink's BAD_DATA, or any exception it raises on hostile
input) are dropped. Each such drop is counted; nothing raises.

Interface:
    DatagramParser()  .parse(data) -> (messages, dropped: int)   .dropped (running total)
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

_MAGIC = (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2)


class DatagramParser:
    def __init__(self) -> None:
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True  # bad bytes become BAD_DATA messages, not exceptions
        self.dropped = 0

    def parse(self, data: bytes) -> tuple[list[Any], int]:
        """The messages of one datagram, and how many bad pieces were dropped from it."""
        if not data or data[0] not in _MAGIC:
            self.dropped += 1
            return [], 1
        bad = 0
        try:
            parsed = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises assorted errors on hostile input
            bad += 1
            parsed = []
        if self._mav.buf_len() > 0:
            bad += 1
            self._reset()
        msgs = [m for m in parsed if m.get_type() != "BAD_DATA"]
        bad += len(parsed) - len(msgs)
        self.dropped += bad
        return msgs, bad

    def _reset(self) -> None:
        p = self._mav
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink2.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
