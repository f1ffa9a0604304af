"""MAVLink 2 frames column-wise: the X.25 CRC for many frames at once, and the receive side's
split of many datagrams into frames and decode of one message type's frames.

One concern: the wire format without a per-frame Python call, shared by every port that reads
MAVLink in bulk (the fdm's vehicle links, an agent host's links) and by scenarios/wire.py's framing.

The CRC is linear over GF(2) in its input bytes, so a frame's CRC register before CRC_EXTRA is
the XOR of one table entry per byte (indexed by the byte's distance from the frame's end and
its value) and of the initial value's share, which depends only on the length: a few array
operations over all rows whatever the payload length, instead of a loop over bytes.

Receiving: ``split`` frames many datagrams at once by the same rule as
scenarios/datagrams.py ``split_frames`` (a datagram is whole frames from its first byte, each
framed by its own length bytes; what does not frame is one bad piece), one round of array
operations per frame position rather than a Python step per frame. ``Decoder(cls).decode``
then picks, among those frames, the common case of one message type, unsigned MAVLink 2
(incompat_flags 0) with a good CRC and a payload no longer than the type's, and unpacks
their payloads (zero-extended, as pymavlink does) into one structured array. Every other
frame is the caller's to give to pymavlink (scenarios/datagrams.py DatagramParser's rule),
which keeps hostile input, signed frames and rare types on the one reference path; the
values decoded here are pymavlink's (tests/scenarios/test_mavwire.py).

Interface:
    x25(data, crc=0xFFFF) -> int                  # the plain CRC, for tests
    crcs(rows (n, 9 + size) uint8, crced (n,), crc_extra) -> (n,) CRC of each frame: rows
        hold each frame's bytes after the magic byte (header, payload), zero past crced
    payload_dtype(cls) -> numpy dtype of the message's payload, wire order
    split(datagrams) -> Split: .buf (the datagrams back to back), .start / .length /
        .datagram of every frame in order, .bad (n,) pieces that did not frame per datagram
        (as DatagramParser counts them: a rest, or an empty datagram), .frame_bytes(k),
        .head / .msgid (each frame's header bytes and MAVLink 2 message id, computed once)
    Decoder(cls)  .decode(split) -> (frame indices, payloads structured array, sysid,
        compid) of the frames it takes; .msgid, .dtype
        .messages(split) -> (frame indices, pymavlink message objects as decode builds them)
    U32Reader(name, mavlink_map)  .read(split) -> per frame the uint32 field ``name`` as
        pymavlink's decode gives it (NO_FIELD where it gives none: a type without it, an
        unknown type, a bad CRC; UNDECIDED for MAVLink 1 frames, pymavlink's to decode)
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import numpy.typing as npt

U8Array = npt.NDArray[np.uint8]
IntArray = npt.NDArray[np.int64]
StructArray = npt.NDArray[np.void]

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN = 10  # magic, len, incompat, compat, seq, sysid, compid, msgid (3)
V1_OVERHEAD = 8  # stx, len, seq, sys, comp, msgid, crc(2)
V2_OVERHEAD = 12  # stx, len, incompat, compat, seq, sys, comp, msgid(3), crc(2)
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
_PER_FRAME = ("_header", "_msgbuf", "_payload", "_crc", "_signed")
_FORMAT = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4",
           "Q": "<u8", "q": "<i8", "f": "<f4", "d": "<f8"}


def _g(x: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """One X.25 byte step from a zero register: pymavlink's accumulate, linear in x."""
    t = (x ^ (x << 4)) & 0xFF
    return ((t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF


G = _g(np.arange(256, dtype=np.int64))  # register after one byte b from 0
_ALL = np.arange(1 << 16, dtype=np.int64)
_ZERO_STEP = (_ALL >> 8) ^ G[_ALL & 0xFF]  # the register after one zero byte, for any register


def x25(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        crc = (crc >> 8) ^ int(G[(b ^ crc) & 0xFF])
    return crc


SPAN = 9 + 255  # CRC'd bytes before CRC_EXTRA at most: header without magic, payload
# _WEIGHT[q, b]: the CRC register's share of byte b followed by q more bytes (linear: from 0)
_WEIGHT = np.empty((SPAN, 256), dtype=np.int64)
_WEIGHT[0] = G
for _q in range(1, SPAN):
    _WEIGHT[_q] = _ZERO_STEP[_WEIGHT[_q - 1]]
_INIT = np.empty(SPAN + 1, dtype=np.int64)  # the 0xFFFF start's share after L bytes
_INIT[0] = 0xFFFF
for _q in range(1, SPAN + 1):
    _INIT[_q] = _ZERO_STEP[_INIT[_q - 1]]
# _DIST[L, p]: byte p's distance from the end of L CRC'd bytes (0 past the end)
_DIST = np.maximum(np.arange(SPAN + 1)[:, None] - 1 - np.arange(SPAN)[None, :], 0)


def crcs(rows: U8Array, crced: IntArray, crc_extra: npt.ArrayLike) -> IntArray:
    """Each row's CRC-16/MCRF4XX with CRC_EXTRA: ``rows`` (n, w) are the bytes after the
    magic byte, ``crced`` of them under the CRC, zero beyond (zeros past the end add
    nothing whatever their weight)."""
    terms = _WEIGHT[_DIST[crced, :rows.shape[1]], rows]
    reg = np.bitwise_xor.reduce(terms, axis=1) ^ _INIT[crced]
    out: IntArray = (reg >> 8) ^ G[(reg ^ crc_extra) & 0xFF]
    return out


def payload_dtype(cls: Any) -> np.dtype[Any]:
    """A pymavlink message class's payload as a numpy structured dtype, in wire order."""
    fmt = bytes(cls.native_format).decode()[1:]  # wire order, one char per field
    fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
    for name, ch, n in zip(cls.ordered_fieldnames, fmt, cls.array_lengths, strict=True):
        if ch == "c":  # char[n]: one bytes value, NUL padded
            fields.append((name, f"S{max(n, 1)}"))
        else:
            fields.append((name, _FORMAT[ch], (n,)) if n else (name, _FORMAT[ch]))
    dtype = np.dtype(fields)
    if dtype.itemsize != cls.unpacker.size:
        raise ValueError(f"{cls.msgname}: payload layout differs from pymavlink's")
    return dtype


@dataclass(frozen=True)
class Split:
    """The frames of many datagrams, in order (datagram by datagram, then position)."""

    buf: U8Array  # the datagrams back to back, then HEADER_LEN zero bytes (reads past the end)
    start: IntArray  # each frame's first byte in buf
    length: IntArray
    datagram: IntArray  # which datagram each frame is from
    bad: IntArray  # per datagram: 1 if a piece did not frame (or it was empty), else 0

    def frame_bytes(self, k: int) -> bytes:
        s = self._starts[k]
        return self._raw[s:s + self._lengths[k]]

    @cached_property
    def _raw(self) -> bytes:
        return self.buf.tobytes()

    @cached_property
    def _starts(self) -> list[int]:
        out: list[int] = self.start.tolist()
        return out

    @cached_property
    def _lengths(self) -> list[int]:
        out: list[int] = self.length.tolist()
        return out

    def of_type(self, msgid: int) -> IntArray:
        """The indices (ascending) of the frames whose MAVLink 2 message id is msgid."""
        ids, order = self._by_msgid
        lo, hi = np.searchsorted(ids, [msgid, msgid + 1]).tolist()
        out: IntArray = order[lo:hi]
        return out

    @cached_property
    def _by_msgid(self) -> tuple[IntArray, IntArray]:
        order = np.argsort(self.msgid, kind="stable")  # within one id: frame order
        return self.msgid[order], order

    @cached_property
    def head(self) -> U8Array:
        """Each frame's first HEADER_LEN bytes (a MAVLink 2 header), computed once."""
        out: U8Array = self.buf[np.minimum(self.start[:, None] + np.arange(HEADER_LEN),
                                           self.buf.size - 1)]
        return out

    @cached_property
    def msgid(self) -> IntArray:
        """Each frame's message id read as MAVLink 2's (meaningless for MAVLink 1)."""
        h = self.head.astype(np.int64)
        out: IntArray = h[:, 7] | (h[:, 8] << 8) | (h[:, 9] << 16)
        return out


def split(datagrams: Sequence[bytes]) -> Split:
    """Every datagram's frames, as scenarios/datagrams.py split_frames finds them."""
    n = len(datagrams)
    sizes = np.fromiter((len(d) for d in datagrams), dtype=np.int64, count=n)
    ends = np.cumsum(sizes)
    buf = np.frombuffer(b"".join(datagrams) + bytes(HEADER_LEN), dtype=np.uint8)
    off = ends - sizes
    bad = (sizes == 0).astype(np.int64)
    starts: list[IntArray] = []
    lengths: list[IntArray] = []
    which: list[IntArray] = []
    live = np.flatnonzero(sizes > 0)
    while live.size:  # one round per frame position: datagrams hold a few frames each
        o = off[live]
        left = ends[live] - o
        stx = buf[o]
        v2 = stx == MAGIC_V2
        length = np.where(v2, buf[o + 1].astype(np.int64) + V2_OVERHEAD
                          + SIGNATURE_LEN * (buf[o + 2] & IFLAG_SIGNED),
                          buf[o + 1].astype(np.int64) + V1_OVERHEAD)
        good = (left >= 3) & (v2 | (stx == MAGIC_V1)) & (length <= left)
        bad[live[~good]] = 1
        live, o, length = live[good], o[good], length[good]
        starts.append(o)
        lengths.append(length)
        which.append(live)
        off[live] = o + length
        live = live[off[live] < ends[live]]
    if not starts:
        empty = np.zeros(0, dtype=np.int64)
        return Split(buf, empty, empty, empty, bad)
    start = np.concatenate(starts)
    order = np.argsort(start, kind="stable")  # datagram order, then position in it
    return Split(buf, start[order], np.concatenate(lengths)[order],
                 np.concatenate(which)[order], bad)


class Decoder:
    """The frames of one message type that need no pymavlink: decoded column-wise."""

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.msgid = int(cls.id)
        self.crc_extra = int(cls.crc_extra)
        self.dtype = payload_dtype(cls)
        self.size = self.dtype.itemsize
        self._cols = np.arange(9 + self.size, dtype=np.int64)
        self._plain = not any(cls.array_lengths) and "c" not in bytes(cls.native_format).decode()
        self._template: dict[str, Any] | None = None
        self._header = sys.modules[cls.__module__].MAVLink_header  # the dialect's own class

    def decode(self, frames: Split) -> tuple[IntArray, StructArray, IntArray, IntArray]:
        """(indices into frames, their payloads, sysids, compids) of this type's unsigned
        MAVLink 2 frames with a good CRC; every other frame is left out."""
        take, rows, _ = self._take(frames)
        payload = np.ascontiguousarray(rows[:, 9:]).view(self.dtype).reshape(-1)
        return (take, payload, rows[:, 4].astype(np.int64), rows[:, 5].astype(np.int64))

    def messages(self, frames: Split) -> tuple[IntArray, list[Any]]:
        """(indices into frames, pymavlink messages) of the frames ``decode`` takes: each the
        object pymavlink's decode builds for it, attribute for attribute, without its
        per-frame unpacking and CRC. Types of plain layout only (no array or char field)."""
        if not self._plain:
            raise ValueError(f"{self.cls.msgname}: arrays or chars, not built column-wise")
        take, rows, crc = self._take(frames)
        if self._template is None:  # what the class's constructor sets besides its fields
            blank = vars(self.cls(*([0] * len(self.cls.fieldnames))))
            self._template = {k: v for k, v in blank.items()
                              if k not in self.cls.fieldnames and k not in _PER_FRAME}
        template, names, cls = self._template, self.dtype.names, self.cls
        assert names is not None
        header = rows[:, :6].tolist()  # len, incompat, compat, seq, sysid, compid
        values = np.ascontiguousarray(rows[:, 9:]).view(self.dtype).reshape(-1).tolist()
        out: list[Any] = []
        for k, head, value, c in zip(take.tolist(), header, values, crc.tolist(), strict=True):
            msg = cls.__new__(cls)
            d = msg.__dict__
            d.update(template)
            d.update(zip(names, value, strict=True))
            buf = bytearray(frames.frame_bytes(k))
            d["_header"] = self._header(self.msgid, head[1], head[2], head[0], head[3], head[4],
                                   head[5])
            d["_msgbuf"] = buf
            d["_payload"] = buf[6:-2]  # as pymavlink slices it
            d["_crc"] = c
            d["_signed"] = False
            out.append(msg)
        return take, out

    def _take(self, frames: Split) -> tuple[IntArray, U8Array, IntArray]:
        buf, start = frames.buf, frames.start
        take = frames.of_type(self.msgid)
        if not take.size:
            return take, np.zeros((0, 9 + self.size), dtype=np.uint8), take
        plen = frames.length[take] - V2_OVERHEAD
        head = frames.head[take]
        # a signed frame's length differs by the signature; incompat 0 also excludes it
        keep = ((head[:, 0] == MAGIC_V2) & (head[:, 2] == 0) & (plen >= 0) & (plen <= self.size)
                & (plen == head[:, 1].astype(np.int64)))
        take, plen = take[keep], plen[keep]
        s = start[take]
        crced = 9 + plen
        # bytes after the magic byte: header and payload, zero past each frame's end
        inside = self._cols < crced[:, None]
        rows = np.where(inside, buf[np.minimum(s[:, None] + 1 + self._cols, buf.size - 1)], 0)
        rows = rows.astype(np.uint8)
        at = s + 1 + crced  # the CRC's low byte
        got = buf[at].astype(np.int64) | (buf[at + 1].astype(np.int64) << 8)
        ok = crcs(rows, crced, self.crc_extra) == got
        return take[ok], rows[ok], got[ok]


NO_FIELD = -1
UNDECIDED = -2


class U32Reader:
    """One uint32 field (e.g. time_boot_ms) of every message type of a dialect that has it,
    read from MAVLink 2 frames, signed or not, where pymavlink's decode would give it: a
    known type with the field and a good CRC (decode checks no signature without a key)."""

    def __init__(self, name: str, mavlink_map: Mapping[int, Any]) -> None:
        ids, offsets, extras = [], [], []
        self._undecided: list[int] = []  # types whose layout is not plain: pymavlink's
        for msgid, cls in mavlink_map.items():
            if name not in cls.ordered_fieldnames:
                continue
            try:
                dtype = payload_dtype(cls)
            except (ValueError, KeyError):
                self._undecided.append(int(msgid))
                continue
            if dtype.fields is None or dtype.fields[name][0] != np.dtype("<u4"):
                self._undecided.append(int(msgid))
                continue
            ids.append(int(msgid))
            offsets.append(int(dtype.fields[name][1]))
            extras.append(int(cls.crc_extra))
        order = np.argsort(ids)
        self._ids = np.asarray(ids, dtype=np.int64)[order]
        self._offsets = np.asarray(offsets, dtype=np.int64)[order]
        self._extras = np.asarray(extras, dtype=np.int64)[order]

    def read(self, frames: Split) -> IntArray:
        buf, start = frames.buf, frames.start
        out = np.full(start.size, NO_FIELD, dtype=np.int64)
        if not start.size:
            return out
        head = frames.head.astype(np.int64)
        v2 = head[:, 0] == MAGIC_V2
        out[~v2] = UNDECIDED
        msgid = frames.msgid
        out[v2 & np.isin(msgid, self._undecided)] = UNDECIDED
        at = np.minimum(np.searchsorted(self._ids, msgid), max(self._ids.size - 1, 0))
        cand = np.flatnonzero(v2 & (self._ids.size > 0) & (self._ids[at] == msgid)) \
            if self._ids.size else np.zeros(0, dtype=np.int64)
        if not cand.size:
            return out
        s = start[cand]
        plen = head[cand, 1]
        kind = at[cand]
        cols = np.arange(9 + int(plen.max()))
        crced = 9 + plen
        rows = np.where(cols < crced[:, None], buf[np.minimum(s[:, None] + 1 + cols, buf.size - 1)],
                        0).astype(np.uint8)
        crc_at = s + 1 + crced
        got = buf[crc_at].astype(np.int64) | (buf[crc_at + 1].astype(np.int64) << 8)
        ok = crcs(rows, crced, self._extras[kind]) == got
        # the field's four bytes, zero past the payload (MAVLink 2 truncation)
        off = 9 + self._offsets[kind][:, None] + np.arange(4)
        byte = np.where(off < crced[:, None], rows[np.arange(cand.size)[:, None],
                                                   np.minimum(off, rows.shape[1] - 1)], 0)
        value = (byte.astype(np.int64) << np.array([0, 8, 16, 24])).sum(axis=1)
        out[cand] = np.where(ok, value, NO_FIELD)
        return out
