"""MAVLink 2 frames of one message type for many senders at once, as pymavlink packs them.

One concern: the wire format without a per-frame Python call. A FrameKind is built from a
pymavlink message class (its wire-order fields, struct format and CRC_EXTRA); it turns a
numpy structured array of payloads (one row per frame) and per-row sequence / system ids into
the frames' bytes: MAVLink 2 header, the payload with its trailing zero bytes truncated (at
least one byte kept, as pymavlink does), and the CRC-16/MCRF4XX (X.25) over header, payload
and CRC_EXTRA. Frames are never signed here (the fdm's outgoing frames are not; an agent
host frames only its unsigned links' setpoints so, agent.link.Setpoints).

The CRC is scenarios/mavwire.py's, column-wise over all rows (its receive side, the split
and decode of many frames, is this framing's inverse).

Interface:
    frames(msgid, crc_extra, payload_bytes (n, size), seq, sysid, compid)
        -> (frames uint8 (n, size + 12), left-aligned; lengths (n,))
    FrameKind(message_class)   .dtype (payload, wire order), .msgid, .crc_extra, .size
        .payloads(n) -> zeroed structured array to fill; .frames(payloads, seq, sysid, compid)
        .payload_bytes_of(messages) -> (n, size) bytes of pymavlink message objects' payloads
    join_rows(frames, lengths) -> the frames back to back
    x25(data: bytes) -> int    # the plain CRC, for tests
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from scenarios import mavwire

U8Array = npt.NDArray[np.uint8]
IntArray = npt.NDArray[np.int64]
StructArray = npt.NDArray[np.void]

MAGIC_V2 = mavwire.MAGIC_V2
HEADER_LEN = mavwire.HEADER_LEN
x25 = mavwire.x25
_RANK = np.arange(1, 256, dtype=np.uint8)  # payload byte k's length if it is the last
_ID_SHIFTS = np.array([0, 8, 16], dtype=np.int64)
_SCRATCH = mavlink2.MAVLink(None)  # packs a payload whose header is not used


def frames(msgid: npt.ArrayLike, crc_extra: npt.ArrayLike, payload: U8Array,
           seq: npt.ArrayLike, sysid: npt.ArrayLike, compid: int) -> tuple[U8Array, IntArray]:
    """MAVLink 2 frames, one per row of ``payload`` ((n, size) bytes, untruncated, zero
    padded): (frames, (n, size + 12) left-aligned, and each frame's length). msgid and
    crc_extra: one for all rows or one per row (frames of several types at once)."""
    n, size = payload.shape
    body = np.zeros((n, HEADER_LEN + size + 2), dtype=np.uint8)
    body[:, HEADER_LEN:HEADER_LEN + size] = payload
    # MAVLink 2 zero truncation: up to the last non-zero byte, at least one byte
    plen = np.maximum((payload != 0) * _RANK[:size], 1).max(axis=1).astype(np.int64)
    ids = np.asarray(msgid, dtype=np.int64)
    body[:, 0] = MAGIC_V2
    body[:, 1] = plen
    body[:, 4] = seq
    body[:, 5] = sysid
    body[:, 6] = compid
    body[:, 7:10] = (ids[..., None] >> _ID_SHIFTS) & 0xFF
    # bytes past each frame's end are its truncated zeros
    crc = mavwire.crcs(body[:, 1:HEADER_LEN + size], 9 + plen, crc_extra)
    rows = np.arange(n)
    at = HEADER_LEN + plen
    body[rows, at] = crc & 0xFF
    body[rows, at + 1] = crc >> 8
    return body, at + 2


class FrameKind:
    """One message type: its payload layout (wire order) and identity."""

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.msgid = int(cls.id)
        self.crc_extra = int(cls.crc_extra)
        self.dtype = mavwire.payload_dtype(cls)
        self.size = self.dtype.itemsize
        fmt = bytes(cls.native_format).decode()[1:]  # wire order, one char per field
        self._fields = [(name, n > 0) for name, n in
                        zip(cls.ordered_fieldnames, cls.array_lengths, strict=True)]
        # pymavlink's pack() encodes char fields (held as str) itself: use it for those
        self._struct_packs = "c" not in fmt

    def payloads(self, n: int) -> StructArray:
        return np.zeros(n, dtype=self.dtype)

    def frames(self, payload: StructArray, seq: npt.ArrayLike, sysid: npt.ArrayLike,
               compid: int) -> tuple[U8Array, IntArray]:
        raw = np.ascontiguousarray(payload).view(np.uint8).reshape(payload.shape[0], self.size)
        return frames(self.msgid, self.crc_extra, raw, seq, sysid, compid)

    def payload_bytes_of(self, messages: Sequence[Any]) -> U8Array:
        """The untruncated payloads of pymavlink message objects of this type as pack() has
        them, (n, size) bytes: the class's struct packing, or for a subclass with its own
        pack() (which may carry more fields) what that pack() puts in the frame."""
        rows: list[bytes] = []
        for m in messages:
            if type(m) is self.cls and self._struct_packs:
                values: list[Any] = []
                for name, is_array in self._fields:
                    v = getattr(m, name)
                    if is_array:
                        values.extend(v)
                    else:
                        values.append(v)
                rows.append(self.cls.unpacker.pack(*values))
            else:
                buf = m.pack(_SCRATCH)
                rows.append(buf[HEADER_LEN:HEADER_LEN + buf[1]])
        size = max((len(r) for r in rows), default=self.size)
        size = max(size, self.size)
        out = np.zeros((len(rows), size), dtype=np.uint8)
        for j, r in enumerate(rows):
            out[j, :len(r)] = np.frombuffer(r, dtype=np.uint8)
        return out


def join_rows(frames: U8Array, lengths: IntArray) -> U8Array:
    """The rows' frames back to back (each row's first `lengths` bytes), one flat array."""
    keep = np.arange(frames.shape[1]) < lengths[:, None]
    out: U8Array = frames[keep]
    return out
