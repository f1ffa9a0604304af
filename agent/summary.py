"""An agent's exit summary: control periods computed, their CPU time, the method's counters.

Interface: ``TickTimes`` (accumulated by the agent), ``summary_line(sysid, method, times,
stats)`` (one stderr line, ``agent-summary {json}``) and ``parse_summary_lines(text)`` (the
records found in a log, for ``fsitl run``'s run.json).

Times are the agent thread's CPU time (``time.thread_time``), not wall time: on a shared
machine wall time would count whatever else the core ran in between.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

PREFIX = "agent-summary "


@dataclass
class TickTimes:
    ticks: int = 0
    compute_cpu_s: float = 0.0  # the whole control period: neighbours, guidance, method
    avoidance_cpu_s: float = 0.0  # the method's part alone


def summary_line(sysid: int, method: str, times: TickTimes, stats: dict[str, float]) -> str:
    per_tick = 1e6 / times.ticks if times.ticks else 0.0
    record: dict[str, Any] = {
        "sysid": sysid, "method": method, "ticks": times.ticks,
        "compute_cpu_us_per_tick": round(times.compute_cpu_s * per_tick, 2),
        "avoidance_cpu_us_per_tick": round(times.avoidance_cpu_s * per_tick, 2),
    } | stats
    return PREFIX + json.dumps(record, sort_keys=True)


def parse_summary_lines(text: str) -> list[dict[str, Any]]:
    """The summary records in ``text`` (other lines ignored; a torn line is skipped)."""
    out: list[dict[str, Any]] = []
    for line in text.splitlines():
        if line.startswith(PREFIX):
            try:
                record = json.loads(line[len(PREFIX):])
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict):
                out.append(record)
    return out
