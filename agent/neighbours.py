"""What an agent knows of its neighbours: the latest state heard of each, brought to its own time.

A relayed GLOBAL_POSITION_INT is as old as the radio's latency (more under loss); at 18 m/s a
200 ms old position sits 3.6 m behind the drone, which is the whole formation spacing budget.
So ``fresh`` propagates every state from its sample time (the message's time_boot_ms) to the
hearer's time: along a constant-turn-rate arc when the neighbour's turn rate is known from its
last two samples, else straight, and never further than ``max_extrapolation_s``.

No sample from the future: whatever the radio, a table takes no sample dated more than
``max_ahead_s`` past its hearer's clock (``clock_s``, the agent's own simulation time, 0
before it has one): one held, being the newest, would make every genuine sample older than
it "out of order" until its date. It is dropped and counted (``future``). In lockstep no
genuine state can be more than one tick ahead (a neighbour's tick k+1 needs our answer to
tick k): ``LOCKSTEP_AHEAD_S``; running free, the hearer's clock lags a neighbour's by its
own link and a pass: ``REALTIME_AHEAD_S`` bounds that with room.

Interface: ``NeighbourTable`` with ``update(sysid, t_s, pos, vel)`` (a state older than the one
held is ignored), ``update_many(sysids, t_s, pos, vel)`` (those updates at once) and
``fresh(now_s, timeout_s, allowed, max_extrapolation_s=...) -> NeighbourStates`` (states
older than ``timeout_s`` are dropped; ids ascending); ``turn_rates_radps`` and
``propagate_arc``, the table's arithmetic on plain arrays (the vectorized agents of
agent/vector.py share it), compiled (numba) row by row, bit for bit the numpy formulas they
replaced (tests/agent/test_neighbours.py). ``HostNeighbours(tables)``: an agent host's
tables as one set of columns (each table's arrays a view of its block), ``rows_from(sysid,
time_boot_ms, pos, vel)`` then ``queue(table, rows)`` ... ``flush()``: what each table's
``update_many`` of those rows would do, written for all tables at once (a table's own ``update``,
``update_many`` and ``fresh`` flush first).
"""

from __future__ import annotations

import math
from collections.abc import Sequence, Set
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from agent.methods import NeighbourStates
from scenarios.kernels import clip_keep, clip_to_bound, jit
from scenarios.links import CONTROL_PERIOD_S

FloatArray = NDArray[np.float64]

GRAVITY_MPS2 = 9.80665
# how far past the hearer's clock a sample may be dated (module doc): one control period,
# plus a millisecond for the rounding of time_boot_ms * 1e-3 sums
LOCKSTEP_AHEAD_S = CONTROL_PERIOD_S + 1e-3
REALTIME_AHEAD_S = 1.0
_EPS = float(np.finfo(np.float64).eps)  # np.sinc's stand-in for 0


@dataclass
class NeighbourTable:
    """Latest two samples of each neighbour, one row per sysid (ascending), in numpy arrays.

    Rows hold the newest sample (t, pos, vel) and the newest one before it in time (prev_t,
    prev_vel), from which ``fresh`` estimates the horizontal turn rate.
    """

    # Turn rates are bounded to a coordinated turn at this bank: g tan(bank) / V. A quantized
    # or glitched velocity pair cannot then bend the extrapolation more than a drone can turn.
    max_bank_rad: float = math.radians(40.0)
    # A turn rate is estimated only from two samples at most this far apart: over a longer gap
    # (losses) it would average manoeuvres it never saw; the state is then flown straight.
    turn_rate_window_s: float = 1.0
    # Below this ground speed the heading, hence its rate, is noise: fly straight.
    min_turn_speed_mps: float = 1.0
    # no sample from the future (module doc): the hearer's clock, the bound, the count
    clock_s: float = 0.0
    max_ahead_s: float = math.inf
    future: int = 0
    ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    t_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    pos_ned_m: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    vel_ned_mps: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    prev_t_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    prev_vel_ned_mps: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    _row: dict[int, int] = field(default_factory=dict, repr=False)
    _allowed_cache: tuple[NDArray[np.int64], frozenset[int], NDArray[np.bool_]] | None = field(
        default=None, repr=False)
    # the host whose arrays these are views of (HostNeighbours), and this table's place there
    _host: HostNeighbours | None = field(default=None, repr=False, compare=False)
    _host_index: int = field(default=-1, repr=False, compare=False)

    def update(self, sysid: int, t_s: float, pos: FloatArray, vel: FloatArray) -> None:
        """Hold the sample of ``sysid`` taken at ``t_s`` unless a newer one is held."""
        if self._host is not None:
            self._host.flush()  # the rows queued before this one come first
        if t_s > self.clock_s + self.max_ahead_s:
            self.future += 1
            return
        k = self._row.get(sysid)
        if k is None:
            k = self._insert(sysid)
        held_t = self.t_s[k]
        if t_s < held_t:
            return  # out of order: the radio may reorder or a lost-then-resent copy arrives
        if t_s > held_t:
            # a repeat of the held sample's time (equal t) must not become its own "previous":
            # the pair would have dt = 0 and say nothing about the turn rate
            self.prev_t_s[k] = held_t
            self.prev_vel_ned_mps[k] = self.vel_ned_mps[k]
        self.t_s[k] = t_s
        self.pos_ned_m[k] = pos
        self.vel_ned_mps[k] = vel

    def update_many(self, sysids: Sequence[int], t_s: FloatArray, pos: FloatArray,
                    vel: FloatArray) -> None:
        """``update`` of each row (sysid, t_s, pos, vel) in order, at once: the new ids
        inserted together, the rows written in one pass (an id twice: one by one)."""
        if self._host is not None:
            self._host.flush()  # the rows queued before these come first
        ahead = t_s > self.clock_s + self.max_ahead_s
        if ahead.any():
            self.future += int(ahead.sum())
            keep = ~ahead
            sysids = [s for s, k in zip(sysids, keep.tolist(), strict=True) if k]
            t_s, pos, vel = t_s[keep], pos[keep], vel[keep]
            if not sysids:
                return
        if len(set(sysids)) < len(sysids):
            for r, sysid in enumerate(sysids):
                self.update(sysid, float(t_s[r]), pos[r], vel[r])
            return
        self._hold(sysids)
        _write(self, np.array([self._row[s] for s in sysids], dtype=np.int64), t_s, pos, vel)

    def _hold(self, sysids: Sequence[int]) -> None:
        """Rows for those of ``sysids`` not held yet (an id twice: one row)."""
        new = list(dict.fromkeys(s for s in sysids if s not in self._row))
        if new:
            self._insert_many(new)

    def _insert_many(self, sysids: Sequence[int]) -> None:
        """New rows for ``sysids`` (not held), as many ``_insert`` calls leave them."""
        ids = np.sort(np.concatenate([self.ids, np.asarray(sysids, dtype=np.int64)]))
        old = np.searchsorted(ids, self.ids)

        def grown(values: FloatArray, fill: float) -> FloatArray:
            out = np.full((ids.size, *values.shape[1:]), fill)
            out[old] = values
            return out

        self.t_s = grown(self.t_s, -math.inf)
        self.pos_ned_m = grown(self.pos_ned_m, 0.0)
        self.vel_ned_mps = grown(self.vel_ned_mps, 0.0)
        self.prev_t_s = grown(self.prev_t_s, -math.inf)
        self.prev_vel_ned_mps = grown(self.prev_vel_ned_mps, 0.0)
        self.ids = ids
        self._row = {int(i): r for r, i in enumerate(self.ids)}
        if self._host is not None:
            self._host.regrown()

    def _insert(self, sysid: int) -> int:
        """A new row for ``sysid``, keeping rows sorted by id (rare: once per neighbour)."""
        k = int(np.searchsorted(self.ids, sysid))
        self.ids = np.insert(self.ids, k, sysid)
        self.t_s = np.insert(self.t_s, k, -math.inf)
        self.pos_ned_m = np.insert(self.pos_ned_m, k, 0.0, axis=0)
        self.vel_ned_mps = np.insert(self.vel_ned_mps, k, 0.0, axis=0)
        self.prev_t_s = np.insert(self.prev_t_s, k, -math.inf)
        self.prev_vel_ned_mps = np.insert(self.prev_vel_ned_mps, k, 0.0, axis=0)
        self._row = {int(i): r for r, i in enumerate(self.ids)}
        if self._host is not None:
            self._host.regrown()
        return k

    def turn_rate_radps(self) -> FloatArray:
        """Horizontal turn rate d(heading)/dt of every row (0 where unknown), bounded."""
        return turn_rates_radps(self.t_s, self.prev_t_s, self.vel_ned_mps, self.prev_vel_ned_mps,
                                max_bank_rad=self.max_bank_rad,
                                window_s=self.turn_rate_window_s,
                                min_speed_mps=self.min_turn_speed_mps)

    def fresh(self, now_s: float, timeout_s: float, allowed: Set[int], *,
              max_extrapolation_s: float) -> NeighbourStates:
        """States of the ``allowed`` neighbours heard within ``timeout_s``, at ``now_s``.

        Each is moved by its age (now_s - t, clipped to +-max_extrapolation_s; negative when
        the sample is newer than the hearer's clock) along its arc, and its velocity turned
        by the same angle.
        """
        if self._host is not None:
            self._host.flush()
        m = len(self.ids)
        if not m:
            return NeighbourStates.empty()
        pos, vel, rows = np.empty((m, 3)), np.empty((m, 3)), np.empty(m, dtype=np.int64)
        kept = _fresh_kernel(now_s, timeout_s, max_extrapolation_s, self._allowed(allowed),
                             self.t_s, self.prev_t_s, self.pos_ned_m, self.vel_ned_mps,
                             self.prev_vel_ned_mps,
                             GRAVITY_MPS2 * math.tan(self.max_bank_rad),
                             self.turn_rate_window_s, self.min_turn_speed_mps, pos, vel, rows)
        if not kept:
            return NeighbourStates.empty()
        if kept == m:
            return NeighbourStates(self.ids.copy(), pos, vel)
        return NeighbourStates(self.ids[rows[:kept]], pos[:kept], vel[:kept])

    def _allowed(self, allowed: Set[int]) -> NDArray[np.bool_]:
        """Which rows ``allowed`` holds; a frozenset's answer is kept until the rows change
        (an agent asks with the same one every tick)."""
        cached = self._allowed_cache
        if cached is not None and cached[0] is self.ids and cached[1] is allowed:
            return cached[2]
        mask = np.fromiter((int(i) in allowed for i in self.ids), dtype=bool,
                           count=len(self.ids))
        if isinstance(allowed, frozenset):
            self._allowed_cache = (self.ids, allowed, mask)
        return mask


class _Samples(Protocol):
    """The sample columns NeighbourTable and HostNeighbours both have."""

    t_s: FloatArray
    pos_ned_m: FloatArray
    vel_ned_mps: FloatArray
    prev_t_s: FloatArray
    prev_vel_ned_mps: FloatArray


def _write(tab: _Samples, k: NDArray[np.int64], t_s: FloatArray, pos: FloatArray,
           vel: FloatArray) -> None:
    """``update`` of rows k (no row twice) of ``tab`` with samples (t_s, pos, vel), at once."""
    held = tab.t_s[k]
    newer = t_s > held  # as update: an equal time is no "previous" sample
    kn = k[newer]
    tab.prev_t_s[kn] = held[newer]
    tab.prev_vel_ned_mps[kn] = tab.vel_ned_mps[kn]
    keep = t_s >= held  # an older one is ignored
    kk = k[keep]
    tab.t_s[kk] = t_s[keep]
    tab.pos_ned_m[kk] = pos[keep]
    tab.vel_ned_mps[kk] = vel[keep]


_COLUMNS = ("ids", "t_s", "pos_ned_m", "vel_ned_mps", "prev_t_s", "prev_vel_ned_mps")
_KEY = 1 << 32  # (table, sysid) -> table * _KEY + sysid: sorted as the tables' rows are


class HostNeighbours:
    """An agent host's neighbour tables as one set of columns: each table's arrays are views
    of its block (tables in order, each table's rows as it holds them), so that a host pass
    writes every agent's heard rows at once (``queue`` then ``flush``) and the host's batch
    gathers its edges from one array (agent/vector.py controllers_setpoints).

    Rows queued for a table (``queue``: rows of the samples ``rows_from`` gave) wait until
    ``flush``, which its own ``update`` and ``fresh``
    call first, as must anything else that reads a table (the host flushes before a tick);
    a table queued twice before a flush flushes first, so each table's rows keep their
    order. ``layout`` counts the re-layouts (a table grew: new ids), which move blocks.
    """

    def __init__(self, tables: Sequence[NeighbourTable]) -> None:
        self.tables = list(tables)
        self.layout = 0
        self.start = np.zeros(len(self.tables) + 1, dtype=np.int64)  # block bounds
        self.ids = np.zeros(0, dtype=np.int64)
        self.t_s = np.zeros(0)
        self.pos_ned_m = np.zeros((0, 3))
        self.vel_ned_mps = np.zeros((0, 3))
        self.prev_t_s = np.zeros(0)
        self.prev_vel_ned_mps = np.zeros((0, 3))
        self._keys = np.zeros(0, dtype=np.int64)
        self._pending: list[tuple[int, Sequence[int]]] = []
        no_rows = np.zeros(0, dtype=np.int64)
        self._source: tuple[NDArray[np.int64], NDArray[Any], FloatArray, FloatArray] = (
            no_rows, no_rows, np.zeros((0, 3)), np.zeros((0, 3)))
        self._queued: set[int] = set()
        self._growing = False
        # agent/vector.py's edge index of a set of tables (by index), valid for one layout
        self.edge_index: dict[tuple[int, ...], Any] = {}
        for a, table in enumerate(self.tables):
            if table._host is not None:
                raise ValueError("a neighbour table belongs to one host")
            table._host, table._host_index = self, a
        self.regrown()

    def regrown(self) -> None:
        """Lay the tables out again after one replaced its arrays (new ids)."""
        if self._growing:
            return
        self.layout += 1
        self.edge_index.clear()
        sizes = np.array([len(t.ids) for t in self.tables], dtype=np.int64)
        self.start = np.concatenate([np.zeros(1, dtype=np.int64), np.cumsum(sizes)])
        for name in _COLUMNS:
            setattr(self, name, np.concatenate([getattr(t, name) for t in self.tables]))
        bounds = self.start.tolist()
        for a, table in enumerate(self.tables):
            for name in _COLUMNS:
                setattr(table, name, getattr(self, name)[bounds[a]:bounds[a + 1]])
        self._keys = np.repeat(np.arange(len(self.tables), dtype=np.int64), sizes) * _KEY \
            + self.ids

    def detach(self) -> None:
        """Write what is queued and give the tables back (their arrays stay as they are)."""
        self.flush()
        for table in self.tables:
            table._host, table._host_index = None, -1

    def rows_from(self, sysid: NDArray[np.int64], time_boot_ms: NDArray[Any], pos: FloatArray,
                  vel: FloatArray) -> None:
        """The samples (by row: sender, time_boot_ms, NED position and velocity) that
        ``queue`` names from now on: a host pass's GLOBAL_POSITION_INTs (what was queued
        from the previous ones is written first)."""
        self.flush()
        self._source = (sysid, time_boot_ms, pos, vel)

    def queue(self, table: NeighbourTable, rows: Sequence[int]) -> None:
        """``table.update_many`` of the source's ``rows`` (t_s = time_boot_ms * 1e-3), at the
        next flush."""
        a = table._host_index
        if a in self._queued:
            self.flush()
        self._queued.add(a)
        self._pending.append((a, rows))

    def flush(self) -> None:
        """Write the queued rows: what each table's update_many would, for all at once."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        self._queued.clear()
        tables = self.tables
        sysid_all, ms_all, pos_all, vel_all = self._source
        rows = np.fromiter((r for _, rs in pending for r in rs), dtype=np.int64)
        t_s = ms_all[rows].astype(np.float64) * 1e-3
        sizes = [len(rs) for _, rs in pending]
        # no sample from the future (module doc), by each table's own clock
        newest = np.repeat(np.array([tables[a].clock_s + tables[a].max_ahead_s
                                     for a, _ in pending]), sizes)
        ahead = t_s > newest
        if ahead.any():
            kept: list[tuple[int, Sequence[int]]] = []
            r = 0
            for (a, rs), n in zip(pending, sizes, strict=True):
                drop = ahead[r:r + n]
                tables[a].future += int(drop.sum())
                if not drop.all():
                    kept.append((a, [x for x, d in zip(rs, drop.tolist(), strict=True)
                                     if not d]))
                r += n
            if not kept:
                return
            pending = kept
            rows, t_s = rows[~ahead], t_s[~ahead]
            sizes = [len(rs) for _, rs in pending]
        pos, vel = pos_all[rows], vel_all[rows]
        sysid = sysid_all[rows]
        if len(pending) == 1:
            tables[pending[0][0]].update_many(sysid.tolist(), t_s, pos, vel)
            return
        keys = np.repeat(np.array([a for a, _ in pending], dtype=np.int64), sizes) * _KEY + sysid
        at = np.minimum(np.searchsorted(self._keys, keys), max(self._keys.size - 1, 0))
        if not self._keys.size or not bool((self._keys[at] == keys).all()):
            self._growing = True  # new ids: every table grows, then one layout
            try:
                r = 0
                for (a, _), n in zip(pending, sizes, strict=True):
                    tables[a]._hold(sysid[r:r + n].tolist())
                    r += n
            finally:
                self._growing = False
            self.regrown()
            at = np.searchsorted(self._keys, keys)
        if np.unique(at).size < at.size:  # an id twice in a table's rows: in order, one by one
            r = 0
            for (a, _), n in zip(pending, sizes, strict=True):
                tables[a].update_many(sysid[r:r + n].tolist(), t_s[r:r + n], pos[r:r + n],
                                      vel[r:r + n])
                r += n
            return
        _write(self, at, t_s, pos, vel)


def turn_rates_radps(t_s: FloatArray, prev_t_s: FloatArray, vel_ned_mps: FloatArray,
                     prev_vel_ned_mps: FloatArray, *, max_bank_rad: float, window_s: float,
                     min_speed_mps: float) -> FloatArray:
    """Horizontal turn rates (M,) from each row's last two samples (see NeighbourTable)."""
    out = np.empty(len(t_s))
    _turn_rates_kernel(t_s, prev_t_s, vel_ned_mps, prev_vel_ned_mps,
                       GRAVITY_MPS2 * math.tan(max_bank_rad), window_s, min_speed_mps, out)
    return out


@jit
def _turn_rate_element(dt: float, v0n: float, v0e: float, v1n: float, v1e: float,
                       g_tan_bank: float, window_s: float, min_speed_mps: float) -> float:
    """One row, the bits of the numpy formula it replaced (tests/agent/test_neighbours.py):
    the signed angle v0 -> v1 by atan2(cross, dot), wrap-free and exact for any turn < pi,
    over the samples' dt, bounded by the coordinated turn g tan(bank) / V; 0 where unknown
    (one sample: dt inf or NaN; too far apart; too slow for a heading)."""
    speed = math.hypot(v1n, v1e)
    if (dt > 0.0 and dt <= window_s and speed >= min_speed_mps
            and math.hypot(v0n, v0e) >= min_speed_mps):
        cross = v0n * v1e - v0e * v1n
        dot = 0.0 + (v0n * v1n + v0e * v1e)  # einsum's sum starts at +0.0
        return clip_to_bound(math.atan2(cross, dot) / dt, -(g_tan_bank / speed),
                             g_tan_bank / speed)
    return 0.0  # np.clip(0, -0.0, 0.0) of the unknown rows


@jit
def _turn_rates_kernel(t_s: FloatArray, prev_t_s: FloatArray, vel: FloatArray,
                       prev_vel: FloatArray, g_tan_bank: float, window_s: float,
                       min_speed_mps: float, out: FloatArray) -> None:
    for i in range(t_s.shape[0]):
        out[i] = _turn_rate_element(t_s[i] - prev_t_s[i], prev_vel[i, 0], prev_vel[i, 1],
                                    vel[i, 0], vel[i, 1], g_tan_bank, window_s, min_speed_mps)


@jit
def _fresh_kernel(now_s: float, timeout_s: float, max_extrapolation_s: float,
                  allowed: NDArray[np.bool_], t_s: FloatArray, prev_t_s: FloatArray,
                  pos: FloatArray, vel: FloatArray, prev_vel: FloatArray, g_tan_bank: float,
                  window_s: float, min_speed_mps: float, out_pos: FloatArray,
                  out_vel: FloatArray, out_rows: NDArray[np.int64]) -> int:
    """NeighbourTable.fresh's rows in one pass: the kept rows' states at now_s in the first
    ``kept`` rows of out_pos / out_vel, their table rows in out_rows; returns ``kept``."""
    kept = 0
    for i in range(t_s.shape[0]):
        age = now_s - t_s[i]
        if not (age <= timeout_s and allowed[i]):
            continue
        omega = _turn_rate_element(t_s[i] - prev_t_s[i], prev_vel[i, 0], prev_vel[i, 1],
                                   vel[i, 0], vel[i, 1], g_tan_bank, window_s, min_speed_mps)
        _propagate_element(pos, vel, i, omega,
                           clip_keep(age, -max_extrapolation_s, max_extrapolation_s),
                           out_pos, out_vel, kept)
        out_rows[kept] = i
        kept += 1
    return kept


def propagate_arc(pos_ned_m: FloatArray, vel_ned_mps: FloatArray, turn_rate_radps: FloatArray,
                  dt_s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Positions and velocities (M, 3) after dt_s (M,) of flight at constant turn rate (M,).

    Horizontally a circular arc (a straight line at rate 0), vertically constant climb rate.
    Heading is atan2(east, north), so a positive rate turns north towards east (right turn).
    """
    m = len(dt_s)
    pos, vel = np.empty((m, 3)), np.empty((m, 3))
    _propagate_kernel(pos_ned_m, vel_ned_mps, turn_rate_radps, dt_s, pos, vel)
    return pos, vel


@jit
def _sinc(x: float) -> float:
    """np.sinc: sin(pi x) / (pi x), with eps for pi x == 0."""
    y = math.pi * x
    if y == 0.0:
        y = _EPS
    return math.sin(y) / y


@jit
def _propagate_element(pos: FloatArray, vel: FloatArray, i: int, omega: float, d: float,
                       out_pos: FloatArray, out_vel: FloatArray, o: int) -> None:
    """Row i flown d seconds at rate omega into row o, the numpy formula's bits:
    sin(theta)/omega and (1 - cos(theta))/omega written with sinc (sin(pi x)/(pi x)) so they
    stay exact as omega -> 0 instead of dividing 0 by 0."""
    theta = omega * d
    cos_t, sin_t = math.cos(theta), math.sin(theta)
    s = d * _sinc(theta / math.pi)
    sc = _sinc(theta / (2.0 * math.pi))
    c = d * (theta / 2.0) * (sc * sc)
    vn, ve, vd = vel[i, 0], vel[i, 1], vel[i, 2]
    out_pos[o, 0] = pos[i, 0] + (vn * s - ve * c)
    out_pos[o, 1] = pos[i, 1] + (vn * c + ve * s)
    out_pos[o, 2] = pos[i, 2] + vd * d
    out_vel[o, 0] = vn * cos_t - ve * sin_t
    out_vel[o, 1] = vn * sin_t + ve * cos_t
    out_vel[o, 2] = vd


@jit
def _propagate_kernel(pos: FloatArray, vel: FloatArray, omega: FloatArray, dt: FloatArray,
                      out_pos: FloatArray, out_vel: FloatArray) -> None:
    for i in range(dt.shape[0]):
        _propagate_element(pos, vel, i, omega[i], dt[i], out_pos, out_vel, i)
