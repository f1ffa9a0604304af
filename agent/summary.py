"""An agent's exit summary: control periods computed, their CPU time, the method's counters.

Interface: ``TickTimes`` (accumulated by the agent), ``summary_record(sysid, method, times,
stats)`` (a dict), ``summary_line(...)`` (it as one stderr line, ``agent-summary {json}``) and
``parse_summary_lines(text)`` (the records found in a log, for ``fsitl run``'s run.json).

Times are the agent thread's CPU time (``time.thread_time``), not wall time: on a shared
machine wall time would count whatever else the core ran in between.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

PREFIX = "agent-summary "
RADIO_PREFIX = "radio-summary "  # an MQTT radio host's counts (agent/mqtt_radio.py)


@dataclass
class TickTimes:
    ticks: int = 0
    compute_cpu_s: float = 0.0  # the whole control period: neighbours, guidance, method
    avoidance_cpu_s: float = 0.0  # the method's part alone


def summary_record(sysid: int, method: str, times: TickTimes,
                   stats: dict[str, float]) -> dict[str, Any]:
    """The summary as a record (what ``parse_summary_lines`` gives back)."""
    per_tick = 1e6 / times.ticks if times.ticks else 0.0
    return {
        "sysid": sysid, "method": method, "ticks": times.ticks,
        "compute_cpu_us_per_tick": round(times.compute_cpu_s * per_tick, 2),
        "avoidance_cpu_us_per_tick": round(times.avoidance_cpu_s * per_tick, 2),
    } | stats


def summary_line(sysid: int, method: str, times: TickTimes, stats: dict[str, float]) -> str:
    return PREFIX + json.dumps(summary_record(sysid, method, times, stats), sort_keys=True)


def parse_summary_lines(text: str, prefix: str = PREFIX) -> list[dict[str, Any]]:
    """The summary records in ``text`` (other lines ignored; a torn line is skipped);
    ``prefix``: the lines' (the MQTT radio's host summary has its own)."""
    out: list[dict[str, Any]] = []
    for line in text.splitlines():
        if line.startswith(prefix):
            try:
                record = json.loads(line[len(prefix):])
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict):
                out.append(record)
    return out
