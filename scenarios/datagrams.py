"""One UDP datagram -> the MAVLink messages in it, whatever the bytes: the receive rule every
port shares (vehicle links, agents, GCS tools, the MQTT bridge).

A MAVLink peer's datagram is whole frames, one after the other from its first byte (UDP never
splits one). So the datagram is framed by the frames' own length bytes (``frame_length``), in
O(frames) rather than pymavlink's byte-by-byte resynchronisation, which costs up to a
millisecond on a few hundred random bytes behind a magic byte and would let a flood stall the
receiver. What does not frame (no magic byte where a frame must start, a frame cut short) is
dropped as one piece; each frame is then decoded on its own (checksum, known message), and
one that fails is dropped. Each drop is counted; nothing raises.

Interface:
    frame_length(buf, offset=0) -> int | None      # length of the frame starting there
    split_frames(data) -> (frames, rest)           # whole frames, and bytes that do not frame
    DatagramParser()  .parse(data) -> (messages, dropped: int)   .dropped (running total)
                      .decode(frame) -> message | None   # one frame (scenarios/mavwire.py's
                                                         # callers: the frames it leaves)
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

_V1_OVERHEAD = 8  # stx, len, seq, sys, comp, msgid, crc(2)
_V2_OVERHEAD = 12  # stx, len, incompat, compat, seq, sys, comp, msgid(3), crc(2)


def frame_length(buf: bytes | bytearray | memoryview, offset: int = 0) -> int | None:
    """Length of the MAVLink frame starting at ``offset``; None if no frame starts there
    or its header is incomplete."""
    if len(buf) - offset < 3:
        return None
    stx = buf[offset]
    if stx == mavlink2.PROTOCOL_MARKER_V2:
        signed = buf[offset + 2] & mavlink2.MAVLINK_IFLAG_SIGNED
        return buf[offset + 1] + _V2_OVERHEAD + (
            mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    if stx == mavlink2.PROTOCOL_MARKER_V1:
        return buf[offset + 1] + _V1_OVERHEAD
    return None


def split_frames(data: bytes) -> tuple[list[bytes], bytes]:
    """The whole frames at the start of a datagram, and what is left that does not frame."""
    out: list[bytes] = []
    offset = 0
    while offset < len(data):
        n = frame_length(data, offset)
        if n is None or offset + n > len(data):
            return out, data[offset:]
        out.append(data[offset:offset + n])
        offset += n
    return out, b""


class DatagramParser:
    def __init__(self) -> None:
        self._mav = mavlink2.MAVLink(None)
        self.dropped = 0

    def parse(self, data: bytes) -> tuple[list[Any], int]:
        """The messages of one datagram, and how many bad pieces were dropped from it."""
        frames, rest = split_frames(data)
        bad = 1 if rest or not data else 0
        msgs = []
        for frame in frames:
            msg = self.decode(frame)
            if msg is None:
                bad += 1
            else:
                msgs.append(msg)
        self.dropped += bad
        return msgs, bad

    def decode(self, frame: bytes) -> Any | None:
        """One whole frame as pymavlink decodes it (checksum, known message); None if it
        does not. Not counted: the caller counts what it drops."""
        try:
            return self._mav.decode(bytearray(frame))
        except Exception:  # pymavlink raises assorted errors on hostile input
            return None
