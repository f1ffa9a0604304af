"""The run directory, the one place its layout is written down: what `fsitl run` leaves in
DIR and what report, plot and compare read back from it.

Interface: the file names (``TLOG``, ``SCENARIO_BESIDE_TLOG``, ``RUN_INFO_BESIDE_TLOG``,
``REPORT_JSON``, ``REPORT_MD``); ``atomic_write(path, text)``; ``scenario_beside(tlog)``,
``method_beside(tlog)``; ``load_inputs(tlog, scenario_arg, prog)`` (the flight and its
scenario for a tool, or exit code 2 after saying what is wrong).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from gcs_tools.tlog import FlightLog
from scenarios import Scenario, ScenarioError, load_scenario

TLOG = "flight.tlog"  # the GCS link, recorded with simulation timestamps
REPORT_JSON = "report.json"
REPORT_MD = "report.md"


def atomic_write(path: Path, text: str) -> None:
    """Write to a temp name, then rename: a reader never sees a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


SCENARIO_BESIDE_TLOG = "scenario.yaml"  # what `fsitl run` writes next to flight.tlog


def scenario_beside(tlog: Path) -> Path | None:
    """The ``scenario.yaml`` that sits next to a tlog (as ``fsitl run`` writes it), if any."""
    candidate = tlog.parent / SCENARIO_BESIDE_TLOG
    return candidate if candidate.is_file() else None


RUN_INFO_BESIDE_TLOG = "run.json"  # what `fsitl run` flew: method, output, clock, seed


def method_beside(tlog: Path) -> str:
    """The method named in the ``run.json`` beside a tlog (as ``fsitl run`` writes it), else
    ``"unknown"``: the tlog itself does not say which method flew."""
    try:
        info = json.loads((tlog.parent / RUN_INFO_BESIDE_TLOG).read_text())
    except (OSError, ValueError):
        return "unknown"
    method = info.get("method") if isinstance(info, dict) else None
    return method if isinstance(method, str) else "unknown"


def load_inputs(tlog: Path, scenario_arg: str | None, prog: str) -> tuple[
        FlightLog, Scenario | None] | int:
    """Shared by plot and report: the flight and scenario, or an exit code 2 after printing
    what is wrong. Without ``scenario_arg`` the scenario.yaml beside the tlog is used (and
    the choice said on stderr), since that is the scenario the flight was flown with."""
    scenario: Scenario | None = None
    if scenario_arg is None and tlog.is_file() and (beside := scenario_beside(tlog)):
        scenario_arg = str(beside)
        print(f"{prog}: using scenario {beside} (found beside the tlog; --scenario overrides)",
              file=sys.stderr)
    if scenario_arg is not None:
        try:
            scenario = load_scenario(scenario_arg)
        except ScenarioError as err:
            for line in err.errors:
                print(f"{prog}: {scenario_arg}: {line}", file=sys.stderr)
            return 2
    if not tlog.is_file():
        print(f"{prog}: {tlog}: no such file", file=sys.stderr)
        return 2
    flight = FlightLog.load(tlog, scenario.home if scenario is not None else None)
    if not flight.vehicles:
        print(f"{prog}: {tlog}: no vehicle positions (GLOBAL_POSITION_INT) in this log",
              file=sys.stderr)
        return 2
    return flight, scenario
