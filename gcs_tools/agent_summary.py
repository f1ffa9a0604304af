"""The agents' exit summaries of a flight, gathered from their logs into run.json.

Interface: ``gather(out_dir) -> list[dict]`` (one record per agent, by sysid, from
``out_dir/logs/agent*.log``), ``record(out_dir)`` (adds them to ``out_dir/run.json`` as
``agents``) and ``read(run_dir)`` (the records of a finished run, [] when there are none).
What a record holds: ``agent.summary``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from agent.summary import parse_summary_lines


def gather(out_dir: Path) -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = []
    for log in sorted((out_dir / "logs").glob("agent*.log")):
        records += parse_summary_lines(log.read_text(errors="replace"))
    return sorted(records, key=lambda r: int(r.get("sysid", 0)))


def record(out_dir: Path) -> list[dict[str, Any]]:
    """Add the agents' summaries to run.json (written at the start of the flight)."""
    records = gather(out_dir)
    path = out_dir / "run.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        data = {}
    data["agents"] = records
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
