"""Telemetry stream schedules: which streamed messages are due on a link at time t.

One concern: the per-link rate table of MAV_CMD_SET_MESSAGE_INTERVAL and the due times it
gives. fdm/vehicle.py's Link keeps one per socket; an engine without sockets (batch/) keeps
one per link kind for the whole fleet when every vehicle's link is configured alike.

Interface:
    STREAM_IDS, DEFAULT_INTERVAL_US, STREAM_INDEX
    StreamSchedule(rows=None)  .interval_us / .next_due_us (arrays over STREAM_IDS)
        .due(t_us) -> [stream index]   # advances the schedule
        .set_interval(msgid, interval_us, t_us) -> bool
        .interval_of(msgid) -> int
    load_kernels()                     # due()'s compiled kernel, loaded before a first tick
    due_kernel(interval_us, next_due_us, t_us, out) -> count   # the rule, on flat rows
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from fdm import telemetry as tm
from scenarios.kernels import jit

STREAM_IDS: tuple[int, ...] = tuple(m for m, _ in tm.STREAMED)
DEFAULT_INTERVAL_US = np.array(
    [round(1e6 / hz) if hz > 0 else -1 for _, hz in tm.STREAMED], dtype=np.int64
)
STREAM_INDEX = {m: k for k, m in enumerate(STREAM_IDS)}


IntArray = npt.NDArray[np.int64]


@jit
def due_kernel(interval_us: IntArray, next_due_us: IntArray, t_us: int, out: IntArray) -> int:
    """StreamSchedule.due's rule (and fdm.outbox's, over every link's streams flattened):
    the due streams' indices into out (ascending), how many; their schedule advanced."""
    k = 0
    for i in range(interval_us.shape[0]):
        if interval_us[i] > 0 and next_due_us[i] <= t_us:
            nxt = next_due_us[i] + interval_us[i]
            # after a long gap (or a new, faster rate) restart from now rather than bursting
            next_due_us[i] = t_us + interval_us[i] if nxt <= t_us else nxt
            out[k] = i
            k += 1
    return k


def load_kernels() -> None:
    """Load due()'s kernel (from numba's cache: a few ms) before a first tick needs it."""
    idle = np.zeros(1, dtype=np.int64)
    due_kernel(idle, idle.copy(), 0, np.empty(1, dtype=np.int64))


class StreamSchedule:
    def __init__(self, rows: tuple[IntArray, IntArray] | None = None) -> None:
        """rows: (interval_us, next_due_us) arrays to keep the schedule in (e.g. one row of
        fdm/outbox.py's fleet matrices), reset to the defaults; None: own arrays."""
        if rows is None:
            self.interval_us = DEFAULT_INTERVAL_US.copy()
            self.next_due_us = np.zeros(len(STREAM_IDS), dtype=np.int64)
        else:
            self.interval_us, self.next_due_us = rows
            self.interval_us[:] = DEFAULT_INTERVAL_US
            self.next_due_us[:] = 0
        self._due_out = np.empty(len(STREAM_IDS), dtype=np.int64)

    def due(self, t_us: int) -> list[int]:
        """Stream indices due at t_us; advances their schedule (one compiled pass: a link
        asks every tick, and numpy's calls cost ~20 us on 14 streams)."""
        out = self._due_out
        k = due_kernel(self.interval_us, self.next_due_us, t_us, out)
        return out[:k].tolist() if k else []

    def set_interval(self, msgid: int, interval_us: float, t_us: int) -> bool:
        k = STREAM_INDEX.get(msgid)
        if k is None:
            return False
        if interval_us == 0:
            self.interval_us[k] = DEFAULT_INTERVAL_US[k]
        elif interval_us < 0:
            self.interval_us[k] = -1
        else:
            self.interval_us[k] = max(1, round(interval_us))
        self.next_due_us[k] = t_us
        return True

    def interval_of(self, msgid: int) -> int:
        k = STREAM_INDEX.get(msgid)
        return -1 if k is None else int(self.interval_us[k])
