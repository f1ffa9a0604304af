"""MAVLink 2 frames of one message type for many senders at once, as pymavlink packs them.

One concern: the wire format without a per-frame Python call. A FrameKind is built from a
pymavlink message class (its wire-order fields, struct format and CRC_EXTRA); it turns a
numpy structured array of payloads (one row per frame) and per-row sequence / system ids into
the frames' bytes: MAVLink 2 header, the payload with its trailing zero bytes truncated (at
least one byte kept, as pymavlink does), and the CRC-16/MCRF4XX (X.25) over header, payload
and CRC_EXTRA. Frames are never signed here (the fdm's outgoing frames are not; an agent
host frames only its unsigned links' setpoints so, agent.link.Setpoints).

The framing and its CRC run as one compiled pass over the rows (numba: at a few frames a
tick, the numpy form's dozen array calls cost more than the bytes); the CRC table is
scenarios/mavwire.py's, whose receive side, the split and decode of many frames, is this
framing's inverse.

Interface:
    frames(msgid, crc_extra, payload_bytes (n, size), seq, sysid, compid)
        -> (frames uint8 (n, size + 12), left-aligned; lengths (n,))
    FrameKind(message_class)   .dtype (payload, wire order), .msgid, .crc_extra, .size
        .payloads(n) -> zeroed structured array to fill; .frames(payloads, seq, sysid, compid)
        .frames_on_links(payloads, link, link_seq, link_sysid, compid)   # this type only
        .payload_bytes_of(messages) -> (n, size) bytes of pymavlink message objects' payloads
    load_kernels()             # the compiled framings, loaded before a first tick needs them
    frames_on_links(ids, extra, payloads, src, link, link_seq, link_sysid, compid)
        -> (frames back to back, byte_at)   # many types and links in one pass, each frame
                                            # with its link's next sequence number
    x25(data: bytes) -> int    # the plain CRC, for tests
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from scenarios import mavwire
from scenarios.kernels import jit

U8Array = npt.NDArray[np.uint8]
IntArray = npt.NDArray[np.int64]
StructArray = npt.NDArray[np.void]

MAGIC_V2 = mavwire.MAGIC_V2
HEADER_LEN = mavwire.HEADER_LEN
x25 = mavwire.x25
_SCRATCH = mavlink2.MAVLink(None)  # packs a payload whose header is not used


def frames(msgid: npt.ArrayLike, crc_extra: npt.ArrayLike, payload: U8Array,
           seq: npt.ArrayLike, sysid: npt.ArrayLike, compid: int) -> tuple[U8Array, IntArray]:
    """MAVLink 2 frames, one per row of ``payload`` ((n, size) bytes, untruncated, zero
    padded): (frames, (n, size + 12) left-aligned, and each frame's length). msgid and
    crc_extra: one for all rows or one per row (frames of several types at once)."""
    n, size = payload.shape
    body = np.zeros((n, HEADER_LEN + size + 2), dtype=np.uint8)
    ends = np.empty(n, dtype=np.int64)

    def kernel_ready(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
        # contiguous and writeable: the one signature compiled (a read-only or strided
        # array would make numba compile another, ~1 s, inside a tick)
        return a if a.flags.c_contiguous and a.flags.writeable else np.array(a)

    def rows(x: npt.ArrayLike) -> IntArray:
        a = np.asarray(x, dtype=np.int64)
        if a.ndim == 0:  # one for all rows (np.full costs a third of np.broadcast_to)
            return np.full(n, a, dtype=np.int64)
        return kernel_ready(a if a.shape == (n,) else np.broadcast_to(a, (n,)))

    _frames_kernel(rows(msgid), rows(crc_extra), kernel_ready(np.asarray(payload, np.uint8)),
                   rows(seq), rows(sysid), int(compid), _CRC_TABLE, body, ends)
    return body, ends


_CRC_TABLE = np.ascontiguousarray(mavwire.G, dtype=np.int64)


@jit
def _frame_row(msgid: int, extra: int, payload: U8Array, r: int, seq: int, sysid: int,
               compid: int, table: IntArray, out: U8Array, at: int) -> int:
    """Frame payload row r into out[at:]: header, the whole payload (its bytes past the
    truncation are zero), MAVLink 2 zero truncation (up to the last non-zero byte, at least
    one), then the X.25 CRC of header (without magic) and kept payload, and CRC_EXTRA.
    Returns where the frame ends."""
    size = payload.shape[1]
    plen = 1
    for k in range(size - 1, 0, -1):
        if payload[r, k] != 0:
            plen = k + 1
            break
    out[at] = MAGIC_V2
    out[at + 1] = plen
    out[at + 2] = 0
    out[at + 3] = 0
    out[at + 4] = seq & 0xFF
    out[at + 5] = sysid & 0xFF
    out[at + 6] = compid & 0xFF
    out[at + 7] = msgid & 0xFF
    out[at + 8] = (msgid >> 8) & 0xFF
    out[at + 9] = (msgid >> 16) & 0xFF
    for k in range(plen):
        out[at + HEADER_LEN + k] = payload[r, k]
    crc = 0xFFFF
    for k in range(1, HEADER_LEN + plen):
        crc = (crc >> 8) ^ table[(out[at + k] ^ crc) & 0xFF]
    crc = (crc >> 8) ^ table[(extra ^ crc) & 0xFF]
    end = at + HEADER_LEN + plen
    out[end] = crc & 0xFF
    out[end + 1] = crc >> 8
    return end + 2


@jit
def _frames_kernel(ids: IntArray, extra: IntArray, payload: U8Array, seq: IntArray,
                   sysid: IntArray, compid: int, table: IntArray, body: U8Array,
                   ends: IntArray) -> None:
    """frames' rows, each left-aligned in its row of body (zeroed: bytes past a frame
    stay 0)."""
    for r in range(payload.shape[0]):
        ends[r] = _frame_row(ids[r], extra[r], payload, r, seq[r], sysid[r], compid, table,
                             body[r], 0)


@jit
def _on_links_kernel(ids: IntArray, extra: IntArray, table_rows: U8Array, src: IntArray,
                     link: IntArray, link_seq: IntArray, link_sysid: IntArray, compid: int,
                     table: IntArray, out: U8Array, byte_at: IntArray) -> None:
    """frames_on_links' frames, back to back in out; link_seq advanced in place."""
    byte_at[0] = 0
    for j in range(src.shape[0]):
        lk = link[j]
        seq = link_seq[lk]
        link_seq[lk] = (seq + 1) & 0xFF
        byte_at[j + 1] = _frame_row(ids[j], extra[j], table_rows, src[j], seq,
                                    link_sysid[lk], compid, table, out, byte_at[j])


def frames_on_links(ids: IntArray, extra: IntArray, payloads: U8Array, src: IntArray,
                    link: IntArray, link_seq: IntArray, link_sysid: IntArray,
                    compid: int) -> tuple[U8Array, IntArray]:
    """Frames back to back in one buffer, in order: frame j of message ids[j] (crc_extra
    extra[j]) carries payload row src[j] of ``payloads`` ((rows, size) bytes, zero padded)
    and is sent on link[j], with that link's next sequence number (``link_seq``, advanced in
    place) and system id (``link_sysid``). Returns (buffer, byte_at): frame j is
    buffer[byte_at[j]:byte_at[j + 1]]. The int64 arrays must be contiguous (one compiled
    signature); ``payloads`` is copied if it is not."""
    n = src.shape[0]
    out = np.empty(n * (HEADER_LEN + payloads.shape[1] + 2), dtype=np.uint8)
    byte_at = np.empty(n + 1, dtype=np.int64)
    if not (payloads.flags.c_contiguous and payloads.flags.writeable):
        payloads = np.array(payloads)
    _on_links_kernel(ids, extra, payloads, src, link, link_seq, link_sysid, int(compid),
                     _CRC_TABLE, out, byte_at)
    return out[:byte_at[n]], byte_at


def load_kernels() -> None:
    """Both framings' kernels, from numba's cache (or compiled), before a first tick."""
    one = np.zeros(1, dtype=np.int64)
    frames(0, 0, np.zeros((1, 1), dtype=np.uint8), 0, 1, 1)
    frames_on_links(one, one, np.zeros((1, 1), dtype=np.uint8), one, one, one.copy(), one, 1)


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
        self._one_type: dict[int, tuple[IntArray, IntArray, IntArray]] = {}

    def payloads(self, n: int) -> StructArray:
        return np.zeros(n, dtype=self.dtype)

    def frames(self, payload: StructArray, seq: npt.ArrayLike, sysid: npt.ArrayLike,
               compid: int) -> tuple[U8Array, IntArray]:
        raw = np.ascontiguousarray(payload).view(np.uint8).reshape(payload.shape[0], self.size)
        return frames(self.msgid, self.crc_extra, raw, seq, sysid, compid)

    def frames_on_links(self, payload: StructArray, link: IntArray, link_seq: IntArray,
                        link_sysid: IntArray, compid: int) -> tuple[U8Array, IntArray]:
        """frames_on_links of this type only: payload row j framed on link[j], in order."""
        n = payload.shape[0]
        order = self._one_type.get(n)
        if order is None:  # the per-frame type, CRC_EXTRA and row, once per count
            order = self._one_type[n] = (np.full(n, self.msgid, dtype=np.int64),
                                         np.full(n, self.crc_extra, dtype=np.int64),
                                         np.arange(n, dtype=np.int64))
        raw = np.ascontiguousarray(payload).view(np.uint8).reshape(n, self.size)
        return frames_on_links(*order[:2], raw, order[2], link, link_seq, link_sysid, compid)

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
