"""The agents' exit summaries of a flight, gathered from their logs into run.json.

Interface: ``gather(out_dir) -> list[dict]`` (one record per agent, by sysid, from
``out_dir/logs/agent*.log``), ``record(out_dir, records=None)`` (adds them, or the records
given, to ``out_dir/run.json`` as ``agents``) and ``read(run_dir)`` (the records of a
finished run, [] when there are none).
What a record holds: ``agent.summary``. With the MQTT radio, each agent host's radio counts
(``agent.mqtt_radio`` ``radio-summary`` lines: states heard, dropped unsigned, bad tag,
replayed, future, invalid...) go to run.json too, as ``radio_hosts``, and their sums as
``radio_drops``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from agent.summary import RADIO_PREFIX, parse_summary_lines

RADIO_DROPS = ("oversized", "unsigned", "bad_tag", "invalid", "wrong_topic", "replayed",
               "future")


def gather(out_dir: Path) -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = []
    for log in sorted((out_dir / "logs").glob("agent*.log")):
        records += parse_summary_lines(log.read_text(errors="replace"))
    return sorted(records, key=lambda r: int(r.get("sysid", 0)))


def gather_radio(out_dir: Path) -> list[dict[str, Any]]:
    """Each agent host's radio summary (none with the fdm's radio)."""
    hosts: list[dict[str, Any]] = []
    for log in sorted((out_dir / "logs").glob("agent*.log")):
        hosts += parse_summary_lines(log.read_text(errors="replace"), RADIO_PREFIX)
    return hosts


def record(out_dir: Path, records: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Add the agents' summaries to run.json (written at the start of the flight): the
    ``records`` given (the batch engine's controllers), else those in the agents' logs."""
    if records is None:
        records = gather(out_dir)
    path = out_dir / "run.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        data = {}
    data["agents"] = records
    hosts = gather_radio(out_dir)
    if hosts:
        data["radio_hosts"] = hosts
        data["radio_drops"] = {k: sum(int(h.get(k, 0)) for h in hosts) for k in RADIO_DROPS}
        data["radio_drops"]["neighbour_future"] = sum(
            int(r.get("neighbour_future", 0)) for r in records)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)
    return records


def read(run_dir: Path) -> list[dict[str, Any]]:
    try:
        agents = json.loads((run_dir / "run.json").read_text()).get("agents", [])
    except (OSError, json.JSONDecodeError, AttributeError):
        return []
    return agents if isinstance(agents, list) else []
