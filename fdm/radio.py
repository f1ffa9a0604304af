"""The simulated radio: relays each vehicle's state to the agents that hear it.

One concern: seeded delivery faults (loss, latency, duplication, reordering) of packets on
directed edges. The fdm's radio relays neighbour states with it; fdm/linkfaults.py uses the
same model for each agent -> vehicle link. Each control period the fdm frames every
vehicle's GLOBAL_POSITION_INT once for the whole fleet (`relay_frames`: the bytes of
`packets_from_telemetry`, fdm.telemetry's one field conversion), hands them to
`Radio.submit_batch`, and sends to each agent link the frames of the edges `Radio.due_batches`
returns (index arrays over edges, one object per tick instead of one per edge).

Interface:
    radio_edges(scenario) -> list[tuple[int, int]]        # (i, j): i hears j
    radio_for(scenario, loss=None, latency_ms=None) -> Radio   # scenario `radio` + overrides
    packets_from_telemetry(sysids, tel: FleetTelemetry) -> dict[int, bytes]
        # reuses fdm.telemetry's GLOBAL_POSITION_INT builder (the vehicle's own fields)
    encode_global_positions(sysids, t_s, lat_deg, lon_deg, alt_msl_m, relative_alt_m,
                            velocity_ned_mps, heading_rad) -> dict[int, bytes]
        # the same conversion and builder from raw arrays (tests, tools)
    relay_frames(sysids, tel) -> RelayFrames     # the same packets as one array (fleet path)
    deliveries_by_destination(batches, index_of_sysid, n) -> Deliveries
        # due_batches() of relay_frames as each destination vehicle's frames (one pass)
    load_kernels()                               # its compiled pass, before a first tick
    Radio[P](edges, loss, latency_s, seed, duplicate=0.0, jitter_s=0.0)  # P: the packet type
        .submit(t_s, packets_by_sysid) -> None
        .due(t_s) -> list[tuple[int, bytes]]               # (to_sysid i, packet of j)
        .plain: no duplication nor jitter, then also:
        .submit_batch(t_s, sysids, payload); .due_batches(t_s) -> [Batch(to, from, payload)]
            # the same draws and deliveries as index arrays over edges, one object per tick
        .stats -> RadioStats(submitted, delivered, dropped)
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from fdm import telemetry as tm
from scenarios import wire
from scenarios.fastnp import count_nonzero
from scenarios.kernels import jit
from scenarios.links import VEHICLE_COMPID
from scenarios.schema import Scenario

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
P = TypeVar("P")

# Deliveries due "at" t_s are those stamped no later than t_s; the slack absorbs float error
# in sums of CONTROL_PERIOD_S so a 100 ms latency lands exactly two 50 ms periods later.
_TIME_SLACK_S = 1e-6


def radio_edges(scenario: Scenario) -> list[tuple[int, int]]:
    """Every directed edge (i, j) of the topology: agent i hears vehicle j."""
    return [(i, j) for i in scenario.drone_ids for j in scenario.neighbours(i)]


def radio_for(
    scenario: Scenario, loss: float | None = None, latency_ms: float | None = None
) -> Radio[bytes]:
    """The scenario's radio (its topology, `radio` section and seed), with CLI overrides."""
    return Radio(
        radio_edges(scenario),
        loss=scenario.radio.loss if loss is None else loss,
        latency_s=(scenario.radio.latency_ms if latency_ms is None else latency_ms) / 1000.0,
        seed=scenario.seed,
    )


class _Encoders:
    """Each relayed source's own sequence (one counter per sysid, shared by the pymavlink
    path and the fleet path of relay_frames)."""

    def __init__(self) -> None:
        self._by_sysid: dict[int, mavlink2.MAVLink] = {}
        self.seq = np.zeros(256, dtype=np.int64)  # by sysid

    def pack(self, sysid: int, msg: mavlink2.MAVLink_message) -> bytes:
        mav = self._by_sysid.get(sysid)
        if mav is None:
            mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=VEHICLE_COMPID)
            self._by_sysid[sysid] = mav
        mav.seq = int(self.seq[sysid])
        packet = bytes(msg.pack(mav))
        self.seq[sysid] = (mav.seq + 1) % 256  # pack() does not advance the sequence
        return packet

    def take(self, sysids: IntArray) -> IntArray:
        """The next sequence number of each of sysids (distinct), advanced."""
        out = self.seq[sysids].copy()
        self.seq[sysids] = (out + 1) % 256
        return out


_ENCODERS = _Encoders()
_GPI = wire.FrameKind(mavlink2.MAVLink_global_position_int_message)


def encode_global_positions(
    sysids: Sequence[int],
    t_s: float,
    lat_deg: FloatArray,
    lon_deg: FloatArray,
    alt_msl_m: FloatArray,
    relative_alt_m: FloatArray,
    velocity_ned_mps: FloatArray,
    heading_rad: FloatArray,
) -> dict[int, bytes]:
    """GLOBAL_POSITION_INT of every vehicle at sim time t_s, keyed by sysid (srcSystem).

    Arrays are over aircraft in the order of `sysids`; velocity_ned_mps is (N, 3). The units
    are converted by fdm.telemetry's one conversion, the message built by its one builder.
    """
    n = len(sysids)
    fields = tm.position_fields(
        np.asarray(lat_deg, dtype=np.float64), np.asarray(lon_deg, dtype=np.float64),
        np.asarray(alt_msl_m, dtype=np.float64), np.asarray(relative_alt_m, dtype=np.float64),
        np.asarray(velocity_ned_mps, dtype=np.float64).reshape(n, 3),
        np.asarray(heading_rad, dtype=np.float64),
    )  # fmt: skip
    time_boot_ms = round(t_s * 1000.0) & 0xFFFFFFFF
    return {
        int(sysid): _ENCODERS.pack(int(sysid), tm.global_position_int(time_boot_ms, fields, k))
        for k, sysid in enumerate(sysids)
    }


def packets_from_telemetry(sysids: Sequence[int], tel: tm.FleetTelemetry) -> dict[int, bytes]:
    """GLOBAL_POSITION_INT of every vehicle, built by the vehicle's own telemetry code.

    Same fields as the vehicle streams on its links, so an agent cannot tell a relayed
    neighbour state from a direct one; rows of `tel` are in the order of `sysids`.
    """
    t_ms = tel.time_boot_ms & 0xFFFFFFFF
    return {
        int(sysid): _ENCODERS.pack(int(sysid), tm.global_position_int(t_ms, tel, k))
        for k, sysid in enumerate(sysids)
    }


@dataclass(frozen=True)
class RelayFrames:
    """One tick's GLOBAL_POSITION_INT frame of every vehicle, back to back in fleet order."""

    buf: npt.NDArray[np.uint8]
    starts: IntArray  # vehicle k's frame: buf[starts[k]:starts[k] + lengths[k]]
    lengths: IntArray


def relay_frames(sysids: IntArray, tel: tm.FleetTelemetry) -> RelayFrames:
    """packets_from_telemetry's packets as one array: the same bytes (and the same per-source
    sequence numbers), framed for the whole fleet at once (scenarios/wire.py)."""
    kind = _GPI
    n = len(sysids)
    payloads = kind.payloads(n)
    tm.position_payloads(tel.time_boot_ms & 0xFFFFFFFF, tel, np.arange(n), payloads)
    # each frame's "link" is its source: the sequence counter of its sysid, advanced
    buf, byte_at = kind.frames_on_links(payloads, np.ascontiguousarray(sysids, dtype=np.int64),
                                        _ENCODERS.seq, _IDENTITY, VEHICLE_COMPID)
    return RelayFrames(buf, byte_at[:-1], np.diff(byte_at))


_IDENTITY = np.arange(_ENCODERS.seq.size, dtype=np.int64)  # sysid of sequence counter k


@dataclass(frozen=True)
class Deliveries:
    """A tick's relayed frames grouped by destination vehicle (fleet index k): its frames
    are data[byte_at[k]:byte_at[k + 1]], their lengths lengths[first[k]:first[k + 1]], in
    delivery order."""

    data: bytes
    byte_at: list[int]
    lengths: IntArray
    first: list[int]


def deliveries_by_destination(batches: Sequence[Batch], index_of_sysid: IntArray,
                              n: int) -> Deliveries:
    """due_batches() of relay_frames payloads (n sources each), as each destination's
    frames: one compiled pass (deliveries to or from no vehicle of the fleet are dropped)."""
    if len(batches) == 1:
        b = batches[0]
        frames: RelayFrames = b.payload
        to_sysid, from_sysid = b.to_sysid, b.from_sysid
        buf, starts, lengths = frames.buf, frames.starts, frames.lengths
        row_base = np.zeros(to_sysid.size, dtype=np.int64)
    else:
        to_sysid = np.concatenate([b.to_sysid for b in batches])
        from_sysid = np.concatenate([b.from_sysid for b in batches])
        row_base = np.repeat(n * np.arange(len(batches), dtype=np.int64),
                             [b.to_sysid.size for b in batches])
        bufs = [b.payload.buf for b in batches]
        base = np.cumsum([0] + [x.size for x in bufs[:-1]])
        buf = np.concatenate(bufs)
        starts = np.concatenate([b.payload.starts + o for b, o in
                                 zip(batches, base.tolist(), strict=True)])
        lengths = np.concatenate([b.payload.lengths for b in batches])
    m = to_sysid.size
    out = np.empty(m * int(lengths.max(initial=0)), dtype=np.uint8)
    byte_at = np.empty(n + 1, dtype=np.int64)
    first = np.empty(n + 1, dtype=np.int64)
    out_lengths = np.empty(m, dtype=np.int64)
    _by_destination_kernel(index_of_sysid, np.ascontiguousarray(to_sysid, dtype=np.int64),
                           np.ascontiguousarray(from_sysid, dtype=np.int64), row_base,
                           np.ascontiguousarray(starts, dtype=np.int64),
                           np.ascontiguousarray(lengths, dtype=np.int64),
                           np.ascontiguousarray(buf), out, byte_at, out_lengths, first)
    return Deliveries(out[:byte_at[n]].tobytes(), byte_at.tolist(),
                      out_lengths[:first[n]], first.tolist())


def load_kernels() -> None:
    """deliveries_by_destination's kernel, from numba's cache, before a first tick."""
    one = np.zeros(1, dtype=np.int64)
    _by_destination_kernel(one, one, one, one, one, one, np.zeros(1, dtype=np.uint8),
                           np.zeros(1, dtype=np.uint8), np.zeros(2, dtype=np.int64), one.copy(),
                           np.zeros(2, dtype=np.int64))


@jit
def _by_destination_kernel(index_of: IntArray, to_sysid: IntArray, from_sysid: IntArray,
                           row_base: IntArray, starts: IntArray, lengths: IntArray,
                           buf: npt.NDArray[np.uint8], out: npt.NDArray[np.uint8],
                           byte_at: IntArray, out_lengths: IntArray, first: IntArray) -> None:
    """A stable counting sort of the deliveries by destination, copying each frame."""
    n = byte_at.shape[0] - 1
    size = index_of.shape[0]
    m = to_sysid.shape[0]
    dest = np.full(m, -1, dtype=np.int64)  # each delivery's destination (-1: none), its row
    row = np.zeros(m, dtype=np.int64)
    count = np.zeros(n, dtype=np.int64)
    nbytes = np.zeros(n, dtype=np.int64)
    for j in range(m):
        t, f = to_sysid[j], from_sysid[j]
        if 0 <= t < size and 0 <= f < size and index_of[t] >= 0 and index_of[f] >= 0:
            dest[j] = index_of[t]
            row[j] = row_base[j] + index_of[f]
            count[dest[j]] += 1
            nbytes[dest[j]] += lengths[row[j]]
    first[0] = 0
    byte_at[0] = 0
    for k in range(n):
        first[k + 1] = first[k] + count[k]
        byte_at[k + 1] = byte_at[k] + nbytes[k]
    at_frame = first[:n].copy()
    at_byte = byte_at[:n].copy()
    for j in range(m):
        d = dest[j]
        if d >= 0:
            a, length = starts[row[j]], lengths[row[j]]
            out[at_byte[d]:at_byte[d] + length] = buf[a:a + length]
            out_lengths[at_frame[d]] = length
            at_frame[d] += 1
            at_byte[d] += length


@dataclass
class RadioStats:
    """Counters over edges: submitted + duplicated = delivered + dropped + still in flight."""

    submitted: int = 0
    delivered: int = 0
    dropped: int = 0
    duplicated: int = 0


@dataclass(frozen=True)
class _InFlight(Generic[P]):
    deliver_at_s: float
    to_sysid: int
    packet: P


@dataclass(frozen=True)
class _Batch:
    """One submit's deliveries on a radio without duplication or jitter, in edge order."""

    deliver_at_s: float
    to_sysid: IntArray
    from_sysid: IntArray
    source: Any  # submit(): each edge's packet; submit_batch(): the caller's payload


@dataclass(frozen=True)
class Batch:
    """What due_batches() hands back: edge k delivers source from_sysid[k]'s packet of
    ``payload`` (as submitted) to to_sysid[k], in submission then edge order."""

    to_sysid: IntArray
    from_sysid: IntArray
    payload: Any


@dataclass
class Radio(Generic[P]):
    """Relays vehicle j's packet to agent i for each edge (i, j), with loss and latency.

    The packet is opaque here (P): the fdm relays encoded MAVLink bytes; an engine without
    sockets may relay anything that stands for the source's state at submission.

    Loss draws come from numpy's default_rng(seed), one draw per edge per submit in edge
    order (drawn whether or not the packet is present), so a run is reproducible.
    Duplication (probability ``duplicate``: the packet is delivered twice) and reordering
    (each delivery delayed by a further uniform [0, jitter_s), so later packets may overtake)
    draw from a second generator, and only when enabled: a radio without them makes exactly
    the loss draws it always made.
    """

    edges: list[tuple[int, int]]
    loss: float
    latency_s: float
    seed: int | tuple[int, ...]
    stats: RadioStats = field(default_factory=RadioStats)
    duplicate: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss <= 1.0 or math.isnan(self.loss):
            raise ValueError(f"radio loss must be in [0, 1], got {self.loss}")
        if not self.latency_s >= 0.0 or math.isinf(self.latency_s):
            raise ValueError(f"radio latency must be finite and >= 0 s, got {self.latency_s}")
        if not 0.0 <= self.duplicate <= 1.0:
            raise ValueError(f"duplication probability must be in [0, 1], got {self.duplicate}")
        if not 0.0 <= self.jitter_s < math.inf:
            raise ValueError(f"jitter must be finite and >= 0 s, got {self.jitter_s}")
        self.edges = [(int(i), int(j)) for i, j in self.edges]
        self._to = np.array([i for i, _ in self.edges], dtype=np.int64)
        self._from = np.array([j for _, j in self.edges], dtype=np.int64)
        seed = list(self.seed) if isinstance(self.seed, tuple) else self.seed
        self._rng = np.random.default_rng(seed)
        self._extra_rng = np.random.default_rng(
            [*(seed if isinstance(seed, list) else [seed]), 0x0D0B])
        # constant latency: submission order is delivery order and a FIFO of one batch per
        # submit suffices; with jitter, a heap ordered by (delivery time, submission count)
        self._queue: deque[_Batch] = deque()
        self._queued = 0  # packets in the FIFO's batches
        self._heap: list[tuple[float, int, _InFlight[P]]] = []
        self._count = itertools.count()
        self._present_key = b""  # submit_batch: the senders of the cached edge mask
        self._present = np.zeros(len(self.edges), dtype=bool)

    @property
    def plain(self) -> bool:
        """No duplication nor jitter: submit_batch / due_batches may be used."""
        return self.duplicate == 0.0 and self.jitter_s == 0.0

    def _draw(self, t_s: float, present: npt.NDArray[np.bool_]) -> npt.NDArray[np.intp]:
        """This submit's loss draws and counts; the edges that deliver."""
        kept = self._rng.random(len(self.edges)) >= self.loss
        self.stats.submitted += count_nonzero(present)
        self.stats.dropped += count_nonzero(present & ~kept)
        return np.flatnonzero(present & kept)

    def _push(self, deliver_at_s: float, sent: npt.NDArray[np.intp], source: Any) -> None:
        self._queue.append(_Batch(deliver_at_s, self._to[sent], self._from[sent], source))
        self._queued += sent.size

    def submit(self, t_s: float, packets_by_sysid: Mapping[int, P]) -> None:
        """Queue this period's packets on every edge whose source sent one."""
        n_edges = len(self.edges)
        if n_edges == 0:
            return
        present = np.fromiter(
            (int(j) in packets_by_sysid for j in self._from), dtype=bool, count=n_edges
        )
        sent = self._draw(t_s, present)
        deliver_at_s = t_s + self.latency_s
        if self.plain:
            # the packets as submitted (looked up now, as the caller may reuse its mapping)
            self._push(deliver_at_s, sent, [packets_by_sysid[j] for j in self._from[sent].tolist()])
            return
        # one (duplicate, jitter, jitter) triple per edge per submit, like the loss draws
        extra = self._extra_rng.random((n_edges, 3))
        for k in sent:
            copies = 2 if extra[k, 0] < self.duplicate else 1
            self.stats.duplicated += copies - 1
            for c in range(copies):
                at = deliver_at_s + self.jitter_s * float(extra[k, 1 + c])
                item = _InFlight(at, int(self._to[k]), packets_by_sysid[int(self._from[k])])
                heapq.heappush(self._heap, (at, next(self._count), item))

    def submit_batch(self, t_s: float, sysids: IntArray, payload: Any) -> None:
        """submit() of one packet from each of ``sysids`` (the same draws, counts and
        deliveries), the packets standing together as ``payload``: due_batches() hands it
        back with the edges that deliver it. Only for a plain radio."""
        if not self.plain:
            raise ValueError("submit_batch: the radio duplicates or reorders")
        if not self.edges:
            return
        key = sysids.tobytes()
        if key != self._present_key:  # the same senders every tick: the mask once
            self._present_key, self._present = key, np.isin(self._from, sysids)
        sent = self._draw(t_s, self._present)
        self._push(t_s + self.latency_s, sent, payload)

    def due_batches(self, t_s: float) -> list[Batch]:
        """Pop every batch deliverable at t_s (a plain radio's), in submission order."""
        out: list[Batch] = []
        while self._queue and self._queue[0].deliver_at_s <= t_s + _TIME_SLACK_S:
            b = self._queue.popleft()
            self._queued -= b.to_sysid.size
            self.stats.delivered += b.to_sysid.size
            out.append(Batch(b.to_sysid, b.from_sysid, b.source))
        return out

    def due(self, t_s: float) -> list[tuple[int, P]]:
        """Pop every packet deliverable at t_s, as (to_sysid, packet), in submission order."""
        out: list[tuple[int, P]] = []
        while self._queue and self._queue[0].deliver_at_s <= t_s + _TIME_SLACK_S:
            b = self._queue.popleft()
            self._queued -= b.to_sysid.size
            out.extend(zip(b.to_sysid.tolist(), b.source, strict=True))
        while self._heap and self._heap[0][0] <= t_s + _TIME_SLACK_S:
            item = heapq.heappop(self._heap)[2]
            out.append((item.to_sysid, item.packet))
        self.stats.delivered += len(out)
        return out

    @property
    def in_flight(self) -> int:
        return self._queued + len(self._heap)
