"""`fsitl report`: the metrics of one flight (docs/metrics.md) as Markdown or JSON.

Interface:
- ``compute(tlog_path, scenario, method, seed) -> Report`` / ``build_report(...) -> dict``
  (the JSON object, exactly the keys of ``metrics.Report``).
- ``render_markdown(report) -> str``.
- ``write_flight_outputs(tlog_path, scenario, out_dir, method, seed) -> Report``: report.json,
  report.md and the plots, each written to a temp file then renamed (``rundir.atomic_write``:
  readers never see a half-written file); ``write_outputs(flight, ctx, report, out_dir,
  arrays=None)`` does the same for a flight already loaded (``fsitl run`` parses its tlog
  once, and computes the report's ``metrics.flight_arrays`` once for report and plots).
- The run directory's layout (file names, the scenario and method beside a tlog) is
  ``gcs_tools.rundir``'s, shared with plot and compare.
- ``configure(parser)`` / ``run(args)``:
  ``fsitl report TLOG [--scenario S] [--method M] [--seed N] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from gcs_tools.metrics import (
    FlightArrays,
    MetricContext,
    Report,
    compute_report,
    context_for,
    flight_arrays,
)
from gcs_tools.rundir import REPORT_JSON, REPORT_MD, atomic_write, load_inputs, method_beside
from gcs_tools.tlog import FlightLog
from scenarios import Scenario


def compute(tlog_path: str | os.PathLike[str], scenario: Scenario | None,
            method: str = "unknown", seed: int = 0) -> Report:
    flight = FlightLog.load(tlog_path, scenario.home if scenario is not None else None)
    return compute_report(flight, context_for(scenario, flight), method, seed)


def build_report(tlog_path: str | os.PathLike[str], scenario: Scenario | None,
                 method: str = "unknown", seed: int = 0) -> dict[str, Any]:
    return compute(tlog_path, scenario, method, seed).to_json_dict()


def to_json(report: Report) -> str:
    return json.dumps(report.to_json_dict(), indent=2, allow_nan=False) + "\n"


def _num(x: float | None, unit: str = "", spec: str = ".3f") -> str:
    return "n/a" if x is None else f"{x:{spec}}{(' ' + unit) if unit else ''}"


def render_markdown(report: Report) -> str:
    r = report
    lines = [
        f"# Flight report: {r.scenario}",
        "",
        f"Method **{r.method}**, seed **{r.seed}**, gains **{r.gains or 'unknown'}**, "
        f"guidance **{r.guidance or 'unknown'}**, {r.duration_s:.1f} s of flight. "
        "Definitions: docs/metrics.md.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| convergence time | {_num(r.convergence_time_s, 's', '.2f') if r.convergence_time_s is not None else 'never'} |",  # noqa: E501
        f"| formation error after 10 s, RMS / max | {_num(r.formation_error_rms_m, 'm')} / "
        f"{_num(r.formation_error_max_m, 'm')} |",
        f"| time out of formation after 10 s | {_num(r.time_out_of_formation_s, 's', '.2f')} |",
        f"| formation pairs after 10 s, min / max | "
        f"{_num(r.min_formation_pair_after_10s_m, 'm')} / "
        f"{_num(r.max_formation_pair_after_10s_m, 'm')} |",
        f"| within [r_min, r_max] after 10 s | {_yes_no(r.formation_within_limits_after_10s)} |",
        f"| manoeuvres (leader) | {len(r.manoeuvres)} |",
        f"| worst recovery after a manoeuvre | {_worst_recovery(r)} |",
        f"| min separation | {_num(r.min_separation_m, 'm')} |",
        f"| time below r_min | {_num(r.time_below_rmin_s, 's', '.2f')} |",
        f"| collisions | {r.collisions} |",
        f"| leader deviation (mean) | {_num(r.leader_deviation_m, 'm')} |",
        f"| obstacle clearance (min) | {_num(r.obstacle_clearance_m, 'm')} |",
        "",
        "| drone | control effort | propulsive energy (J) | follower deviation (m) "
        "| messages/s |",
        "|---|---|---|---|---|",
    ]
    for s in sorted(r.control_effort, key=int):
        lines.append(
            f"| {s} | {r.control_effort[s]:.3f} | {r.propulsive_energy_j.get(s, 0.0):.1f} "
            f"| {_num(r.follower_deviation_m.get(s))} "
            f"| {r.messages_per_s_per_agent.get(s, 0.0):.1f} |"
        )
    if r.manoeuvres:
        lines += [
            "",
            "Manoeuvres of the leader (from its recorded track; recovery: from the end until "
            "every formation pair is back within ±10 % and stays there until the next one):",
            "",
            "| start (s) | end (s) | kind | heading change (deg) | altitude change (m) "
            "| recovery | max formation error (m) | min separation (m) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for m in r.manoeuvres:
            lines.append(
                f"| {m.start_s:.1f} | {m.end_s:.1f} | {m.kind} | {m.heading_change_deg:+.1f} "
                f"| {m.altitude_change_m:+.1f} "
                f"| {_num(m.recovery_s, 's', '.1f') if m.recovery_s is not None else 'never'} "
                f"| {_num(m.max_formation_error_m)} | {_num(m.min_separation_m)} |"
            )
    return "\n".join(lines) + "\n"


def _yes_no(x: bool | None) -> str:
    return "n/a" if x is None else ("yes" if x else "no")


def _worst_recovery(r: Report) -> str:
    if not r.manoeuvres:
        return "n/a (no manoeuvre)"
    if r.worst_recovery_s is None:
        return f"never ({r.unrecovered_manoeuvres} of {len(r.manoeuvres)} did not recover)"
    return _num(r.worst_recovery_s, "s", ".1f")


def write_outputs(flight: FlightLog, ctx: MetricContext, report: Report, out_dir: Path,
                  arrays: FlightArrays | None = None) -> None:
    """report.json, report.md and the plots of a flight already loaded and reported on
    (``arrays``: the report's ``flight_arrays``, which the plots then reuse)."""
    from gcs_tools.plot import write_plots  # matplotlib only when figures are wanted

    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / REPORT_JSON, to_json(report))
    atomic_write(out_dir / REPORT_MD, render_markdown(report))
    write_plots(flight, ctx, out_dir, report.method, report.seed, arrays)


def write_flight_outputs(tlog_path: str | os.PathLike[str], scenario: Scenario | None,
                         out_dir: str | os.PathLike[str], method: str = "unknown",
                         seed: int = 0) -> Report:
    flight = FlightLog.load(tlog_path, scenario.home if scenario is not None else None)
    ctx = context_for(scenario, flight)
    arrays = flight_arrays(flight, ctx)
    report = compute_report(flight, ctx, method, seed, arrays=arrays)
    write_outputs(flight, ctx, report, Path(out_dir), arrays)
    return report


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tlog", type=Path, metavar="TLOG")
    parser.add_argument("--scenario", default=None,
                        help="scenario file or shipped name (default: the scenario.yaml "
                             "beside the tlog if there is one, else every pair at 4 m, no "
                             "route, no obstacles)")
    parser.add_argument("--method", default=None,
                        help="method that flew (default: the run.json beside the tlog, else "
                             "unknown)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the run (default: the scenario's, else 0)")
    parser.add_argument("--json", action="store_true", help="JSON instead of Markdown")


def run(args: argparse.Namespace) -> int:
    loaded = load_inputs(args.tlog, args.scenario, "fsitl report")
    if isinstance(loaded, int):
        return loaded
    flight, scenario = loaded
    seed = args.seed if args.seed is not None else (scenario.seed if scenario else 0)
    method = args.method or method_beside(args.tlog)
    report = compute_report(flight, context_for(scenario, flight), method, seed)
    print(to_json(report) if args.json else render_markdown(report), end="")
    return 0
