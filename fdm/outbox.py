"""The fleet's streamed telemetry for one tick, framed for every link at once.

One concern: what fdm/vehicle.py's Vehicle.send_due streams on each of its links (the due
streams in stream order, each frame with the link's next sequence number), computed for all
links together: one schedule matrix over links, one payload table (each due type's rows for
the aircraft it is due on), one compiled framing pass (scenarios/wire.py frames_on_links)
over every link's frames in send order. The send order of a due pattern is cached: stream
rates repeat, so a flight has a few dozen. The bytes are those the per-vehicle path packs
through pymavlink, frame for frame.

Links are rows 2 k (GCS) and 2 k + 1 (agent) of aircraft k. Their StreamSchedule arrays are
views of this object's matrices (`schedule_rows`), so MAV_CMD_SET_MESSAGE_INTERVAL on a link
and the per-vehicle path act on the same schedule.

Interface:
    Outbox(sysids, compid)
        .schedule_rows(row) -> (interval_us, next_due_us)   # views, for a Link's schedule
        .seqs, .seq_slot(row)        # every link's next sequence number, for a Link's packing
        .streams(t_us, tel, messages) -> Frames        # advances the schedules and seqs
        .frames_of(msgid, payloads, rows) -> Frames    # one message per row (markers)
    Frames  .buf (all frames back to back, row by row), .row(r) -> (bytes, frame lengths)
    messages(msgid, aircraft) -> [message or None]: the per-vehicle builder of the types
        outside tm.VECTOR_STREAMED (None: not sent, as build() / MISSION_CURRENT give)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from fdm import telemetry as tm
from fdm.streams import DEFAULT_INTERVAL_US, STREAM_IDS, due_kernel
from scenarios import wire
from scenarios.wire import FrameKind

IntArray = npt.NDArray[np.int64]
U8Array = npt.NDArray[np.uint8]
Messages = Callable[[int, IntArray], Sequence[Any]]

_KINDS: dict[int, FrameKind] = {}


def kind(msgid: int) -> FrameKind:
    """The framing tables of a message type (built once per process)."""
    k = _KINDS.get(msgid)
    if k is None:
        k = _KINDS[msgid] = FrameKind(mavlink2.mavlink_map[msgid])
    return k


@dataclass
class Frames:
    """Frames for rows (links): ``buf`` holds them back to back, row after row."""

    buf: bytes
    offsets: list[int]  # row r's bytes: buf[offsets[r]:offsets[r + 1]]
    lengths: IntArray  # each frame's length, in send order
    first: list[int]  # row r's frames: lengths[first[r]:first[r + 1]]

    def row(self, r: int) -> tuple[bytes, IntArray]:
        return (self.buf[self.offsets[r]:self.offsets[r + 1]],
                self.lengths[self.first[r]:self.first[r + 1]])


class Outbox:
    def __init__(self, sysids: Sequence[int], compid: int) -> None:
        self.n = len(sysids)
        self.sysids = np.asarray(sysids, dtype=np.int64)
        self.compid = compid
        rows = 2 * self.n
        self.interval_us = np.tile(DEFAULT_INTERVAL_US, (rows, 1))
        self.next_due_us = np.zeros((rows, len(STREAM_IDS)), dtype=np.int64)
        # flat views of the two (the schedule rule runs on them in place), and its output
        self._flat = (self.interval_us.reshape(-1), self.next_due_us.reshape(-1))
        assert all(np.shares_memory(f, a) for f, a in
                   zip(self._flat, (self.interval_us, self.next_due_us), strict=True))
        self._due_out = np.empty(self.interval_us.size, dtype=np.int64)
        self._row_sysid = np.repeat(self.sysids, 2)
        self.seqs = np.zeros(rows, dtype=np.int64)  # each link's next sequence number
        self._column_cache: dict[bytes, _Columns] = {}
        self._order_cache: dict[tuple[bytes, tuple[bytes, ...]], _Order] = {}
        self._first_cache: dict[bytes, list[int]] = {}  # frames_of's rows: each link's first

    def schedule_rows(self, row: int) -> tuple[IntArray, IntArray]:
        return self.interval_us[row], self.next_due_us[row]

    def seq_slot(self, row: int) -> tuple[IntArray, int]:
        """Where link ``row`` keeps its next sequence number (a Link's seq_slot)."""
        return self.seqs, row

    def _due(self, t_us: int) -> IntArray:
        """StreamSchedule.due over every link at once: its rule (fdm.streams.due_kernel) on
        the links' streams flattened; the due (link, stream) cells' flat indices."""
        k = due_kernel(*self._flat, t_us, self._due_out)
        return self._due_out[:k]

    def _columns(self, due: IntArray) -> _Columns:
        """The streams due somewhere and the aircraft each is due on (cached per pattern:
        the rates repeat, so a flight has a few dozen)."""
        key = due.tobytes()
        got = self._column_cache.get(key)
        if got is None:
            flat = np.zeros(self.interval_us.size, dtype=np.bool_)
            flat[due] = True
            mask = flat.reshape(self.interval_us.shape)
            cols = np.flatnonzero(mask.any(axis=0))
            aircraft = [np.flatnonzero(mask[0::2, k] | mask[1::2, k]) for k in cols.tolist()]
            sizes = np.array([a.size for a in aircraft], dtype=np.int64)
            base = np.zeros(cols.size, dtype=np.int64)
            np.cumsum(sizes[:-1], out=base[1:])
            got = _Columns(key, mask[:, cols], [STREAM_IDS[k] for k in cols.tolist()], aircraft,
                           base.tolist(), int(sizes.sum()))
            _remember(self._column_cache, key, got)
        return got

    def _order(self, cc: _Columns, have: list[IntArray], vary: tuple[bytes, ...]) -> _Order:
        """The frames in send order (link by link, streams in order) for the aircraft each
        stream has a message of (``have``); cached with the pattern and ``vary`` (what the
        per-vehicle builders left out)."""
        key = (cc.key, vary)
        got = self._order_cache.get(key)
        if got is None:
            slots = np.full((self.n, len(have)), -1, dtype=np.int64)  # payload row
            for c, h in enumerate(have):
                slots[h, c] = cc.base[c] + np.arange(h.size)
            sent = cc.due & (np.repeat(slots, 2, axis=0) >= 0)
            row, col = np.nonzero(sent)
            first = np.zeros(2 * self.n + 1, dtype=np.int64)
            np.cumsum(sent.sum(axis=1), out=first[1:])
            kinds = [kind(m) for m in cc.msgids]
            got = _Order(
                src=np.ascontiguousarray(slots[row // 2, col]),
                link=np.ascontiguousarray(row),
                ids=np.array([kinds[c].msgid for c in col.tolist()], dtype=np.int64),
                extra=np.array([kinds[c].crc_extra for c in col.tolist()], dtype=np.int64),
                first=first.tolist(),
            )
            _remember(self._order_cache, key, got)
        return got

    def streams(self, t_us: int, tel: tm.FleetTelemetry, messages: Messages) -> Frames:
        """Every link's due streams at t_us, framed; the links' sequence numbers (``seqs``)
        are advanced past them."""
        cc = self._columns(self._due(t_us))
        width = max((kind(m).size for m in cc.msgids), default=1)
        table = np.zeros((cc.rows, width), dtype=np.uint8)  # every payload, stream by stream
        have: list[IntArray] = []
        vary: list[bytes] = []
        for msgid, aircraft, b in zip(cc.msgids, cc.aircraft, cc.base, strict=True):
            fk = kind(msgid)
            if msgid in tm.VECTOR_STREAMED:
                struct = fk.payloads(aircraft.size)
                tm.fleet_payloads(msgid, tel, aircraft, struct)
                table[b:b + aircraft.size, :fk.size] = struct.view(np.uint8).reshape(
                    aircraft.size, fk.size)
                have.append(aircraft)
                continue
            msgs = messages(msgid, aircraft)
            keep = [j for j, m in enumerate(msgs) if m is not None]
            p = fk.payload_bytes_of([msgs[j] for j in keep])
            if p.shape[1] > width:  # a subclass's pack() with more fields
                table = np.pad(table, ((0, 0), (0, p.shape[1] - width)))
                width = p.shape[1]
            table[b:b + len(keep), :p.shape[1]] = p
            h = aircraft[keep] if len(keep) < aircraft.size else aircraft
            have.append(h)
            vary.append(h.tobytes())
        order = self._order(cc, have, tuple(vary))
        buf, byte_at = wire.frames_on_links(order.ids, order.extra, table, order.src,
                                            order.link, self.seqs, self._row_sysid,
                                            self.compid)
        return _frames(buf, byte_at, order.first)

    def frames_of(self, msgid: int, payloads: npt.NDArray[np.void], rows: IntArray) -> Frames:
        """One frame of msgid per row of ``rows`` (increasing; payload row j for rows[j]),
        each with its row's sequence number, which is advanced."""
        key = rows.tobytes()
        first = self._first_cache.get(key)
        if first is None:  # link r's frame, if it has one, is frame first[r]
            at = np.zeros(2 * self.n + 1, dtype=np.int64)
            at[rows + 1] = 1
            first = np.cumsum(at).tolist()
            _remember(self._first_cache, key, first)
        buf, byte_at = kind(msgid).frames_on_links(
            payloads, np.ascontiguousarray(rows, dtype=np.int64), self.seqs, self._row_sysid,
            self.compid)
        return _frames(buf, byte_at, first)


@dataclass(frozen=True)
class _Columns:
    """A due pattern's streams: the (links, due streams) mask, each stream's aircraft and
    first row in the tick's payload table."""

    key: bytes
    due: npt.NDArray[np.bool_]
    msgids: list[int]
    aircraft: list[IntArray]
    base: list[int]
    rows: int


@dataclass(frozen=True)
class _Order:
    """Frames in send order: payload row, link, type; link r's are first[r]:first[r + 1]."""

    src: IntArray
    link: IntArray
    ids: IntArray
    extra: IntArray
    first: list[int]


MAX_CACHED = 512  # patterns remembered (stream rates repeat; a change of rate makes new ones)


def _remember(cache: dict[Any, Any], key: Any, value: Any) -> None:
    if len(cache) >= MAX_CACHED:
        cache.clear()
    cache[key] = value


def _frames(buf: U8Array, byte_at: IntArray, first: list[int]) -> Frames:
    """Frames back to back (frame j: buf[byte_at[j]:byte_at[j + 1]]); link r's are
    first[r]:first[r + 1]."""
    # one bytes object, sliced per row (plain bytes slices cost less than array ones)
    return Frames(buf.tobytes(), byte_at[first].tolist(), np.diff(byte_at), first)
