"""The fleet's streamed telemetry for one tick, framed for every link at once.

One concern: what fdm/vehicle.py's Vehicle.send_due streams on each of its links (the due
streams in stream order, each frame with the link's next sequence number), computed for all
links together: one schedule matrix over links, one payload array per message type for the
aircraft it is due on, one framing call (scenarios/wire.py) per type. The bytes are those the
per-vehicle path packs through pymavlink, frame for frame.

Links are rows 2 k (GCS) and 2 k + 1 (agent) of aircraft k. Their StreamSchedule arrays are
views of this object's matrices (`schedule_rows`), so MAV_CMD_SET_MESSAGE_INTERVAL on a link
and the per-vehicle path act on the same schedule.

Interface:
    Outbox(sysids, compid)
        .schedule_rows(row) -> (interval_us, next_due_us)   # views, for a Link's schedule
        .streams(t_us, tel, seqs, messages) -> Frames        # advances the schedules
        .frames_of(msgid, payloads, rows, seqs) -> Frames    # one message per row (markers)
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

    def schedule_rows(self, row: int) -> tuple[IntArray, IntArray]:
        return self.interval_us[row], self.next_due_us[row]

    def _due(self, t_us: int) -> npt.NDArray[np.bool_]:
        """StreamSchedule.due over every link at once: its rule (fdm.streams.due_kernel) on
        the links' streams flattened, as a (links, streams) mask."""
        k = due_kernel(*self._flat, t_us, self._due_out)
        mask = np.zeros(self.interval_us.shape, dtype=np.bool_)
        mask.reshape(-1)[self._due_out[:k]] = True
        return mask

    def streams(self, t_us: int, tel: tm.FleetTelemetry, seqs: IntArray,
                messages: Messages) -> Frames:
        """Every link's due streams at t_us, framed; ``seqs`` (per row, the links' next
        sequence numbers) is advanced past them."""
        due = self._due(t_us)
        cols = np.flatnonzero(due.any(axis=0))  # stream indices due somewhere
        payloads: list[U8Array] = []
        slots = np.full((self.n, cols.size), -1, dtype=np.int64)  # payload row per aircraft
        for c, k in enumerate(cols.tolist()):
            msgid = STREAM_IDS[k]
            fk = kind(msgid)
            aircraft = np.flatnonzero(due[0::2, k] | due[1::2, k])
            if msgid in tm.VECTOR_STREAMED:
                struct = fk.payloads(aircraft.size)
                tm.fleet_payloads(msgid, tel, aircraft, struct)
                payloads.append(struct.view(np.uint8).reshape(aircraft.size, fk.size))
                have = aircraft
            else:
                msgs = messages(msgid, aircraft)
                keep = [j for j, m in enumerate(msgs) if m is not None]
                payloads.append(fk.payload_bytes_of([msgs[j] for j in keep]))
                have = aircraft[keep]
            slots[have, c] = np.arange(have.size)
        sent = due[:, cols] & (np.repeat(slots, 2, axis=0) >= 0)
        # the frames in send order (link by link, streams in order), each with its link's
        # next sequence numbers in turn
        row, col = np.nonzero(sent)
        rank = (np.cumsum(sent, axis=1) - 1)[row, col]
        count = sent.sum(axis=1)
        width = max((p.shape[1] for p in payloads), default=1)
        data = np.zeros((row.size, width), dtype=np.uint8)
        ids = np.empty(row.size, dtype=np.int64)
        extra = np.empty(row.size, dtype=np.int64)
        for c, k in enumerate(cols.tolist()):
            f = np.flatnonzero(col == c)
            p = payloads[c]
            data[f, :p.shape[1]] = p[slots[row[f] // 2, c]]
            fk = kind(STREAM_IDS[k])
            ids[f] = fk.msgid
            extra[f] = fk.crc_extra
        frames, lengths = wire.frames(ids, extra, data, (seqs[row] + rank) % 256,
                                      self._row_sysid[row], self.compid)
        seqs += count
        seqs %= 256
        return _frames(frames, lengths, count)

    def frames_of(self, msgid: int, payloads: npt.NDArray[np.void], rows: IntArray,
                  seqs: IntArray) -> Frames:
        """One frame of msgid per row of ``rows`` (increasing; payload row j for rows[j]),
        each with its row's sequence number, which is advanced."""
        fk = kind(msgid)
        frames, lengths = fk.frames(payloads, seqs[rows], self._row_sysid[rows], self.compid)
        seqs[rows] = (seqs[rows] + 1) % 256
        count = np.zeros(2 * self.n, dtype=np.int64)
        count[rows] = 1
        return _frames(frames, lengths, count)


def _frames(frames: U8Array, lengths: IntArray, count: IntArray) -> Frames:
    """Frames in send order, ``count[r]`` of them for row r."""
    first = np.zeros(count.size + 1, dtype=np.int64)
    np.cumsum(count, out=first[1:])
    byte_at = np.zeros(lengths.size + 1, dtype=np.int64)
    np.cumsum(lengths, out=byte_at[1:])
    # one bytes object, sliced per row (plain bytes slices cost less than array ones)
    return Frames(wire.join_rows(frames, lengths).tobytes(), byte_at[first].tolist(), lengths,
                  first.tolist())
