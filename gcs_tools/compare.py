"""`fsitl compare`: every method over N seeded perturbations of the start — the article's Table 3.

Each run is a lockstep ``fsitl run`` (so a run is reproducible from its seed) whose start
positions are the scenario's plus a seeded Gaussian offset; runs go in parallel, as many as
the cores allow. The table gives mean ± std over the runs of each metric of report.json, and
the collision rate (runs with at least one collision) with its 95 % Wilson interval.
Interface: ``compare(scenario, methods, runs, seed, out_dir, ...) -> CompareResult``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs_tools.run import METHOD_CHOICES, RunConfig, _positive, default_out_dir, fly
from scenarios import Scenario, ScenarioError, load_scenario
from scenarios.loader import DEFAULT_SCENARIO, parse_scenario


def perturbed(scenario: Scenario, seed: int, sigma_m: float) -> Scenario:
    """The scenario with each drone's start moved by N(0, sigma^2) per axis (seeded)."""
    rng = np.random.default_rng(seed)
    data = scenario.model_dump(mode="json", exclude_none=True)
    for drone in data["drones"]:
        dx, dy, dz = rng.normal(0.0, sigma_m, 3) if sigma_m > 0 else (0.0, 0.0, 0.0)
        drone["start"]["x_m"] += float(dx)
        drone["start"]["y_m"] += float(dy)
        drone["start"]["alt_m"] += float(dz)
    data["seed"] = seed
    return parse_scenario(data, source=f"perturbation seed {seed}")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (sane at 0 and n)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class MethodRow:
    method: str
    reports: list[dict[str, Any]] = field(default_factory=list)
    failed_runs: int = 0


@dataclass
class CompareResult:
    scenario: str
    runs: int
    seed: int
    rows: dict[str, MethodRow]
    table_md: str


def _mean_std(values: list[float]) -> str:
    if not values:
        return "n/a"
    arr = np.asarray(values, dtype=float)
    return f"{arr.mean():.3g} ± {arr.std(ddof=1) if arr.size > 1 else 0.0:.2g}"


def _per_drone_mean(report: dict[str, Any], key: str) -> float:
    per = report.get(key) or {}
    return float(np.mean(list(per.values()))) if per else float("nan")


def render_table(result_rows: dict[str, MethodRow], scenario: str, runs: int, seed: int,
                 sigma_m: float) -> str:
    head = (f"Scenario `{scenario}`, {runs} runs per method, seeds {seed}..{seed + runs - 1}, "
            f"start perturbation sigma {sigma_m:g} m, lockstep. Mean ± std over runs.\n\n")
    cols = ["method", "converged runs", "convergence time (s)", "control effort / drone",
            "propulsive energy / drone (J)", "collision rate [95 % CI]",
            "min separation (m)", "MAVLink msgs / agent / s"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in result_rows.values():
        reps = row.reports
        n = len(reps)
        conv = [r["convergence_time_s"] for r in reps if r["convergence_time_s"] is not None]
        collided = sum(1 for r in reps if r["collisions"] > 0)
        lo, hi = wilson_interval(collided, n)
        rate = f"{100 * collided / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]" if n else "n/a"
        msgs = [r["messages_per_s_per_agent"] for r in reps]
        cells = [
            row.method + (f" ({row.failed_runs} failed)" if row.failed_runs else ""),
            f"{len(conv)}/{n}",
            _mean_std(conv),
            _mean_std([_per_drone_mean(r, "control_effort") for r in reps]),
            _mean_std([_per_drone_mean(r, "propulsive_energy_j") for r in reps]),
            rate,
            _mean_std([r["min_separation_m"] for r in reps]),
            _mean_std([float(m) if not isinstance(m, dict) else float(np.mean(list(m.values())))
                       for m in msgs]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def compare(scenario: Scenario, methods: list[str], runs: int, seed: int, out_dir: Path,
            sigma_m: float = 0.3, jobs: int | None = None, duration_s: float | None = None,
            progress: bool = True) -> CompareResult:
    from gcs_tools.report import build_report

    jobs = jobs or max(1, (os.cpu_count() or 2))
    rows = {m: MethodRow(m) for m in methods}
    tasks = [(m, seed + i) for m in methods for i in range(runs)]

    def one(method: str, run_seed: int) -> tuple[str, dict[str, Any] | None]:
        scen = perturbed(scenario, run_seed, sigma_m)
        run_dir = out_dir / method / f"seed{run_seed}"
        res = fly(RunConfig(scenario=scen, out_dir=run_dir, method=method,
                            duration_s=duration_s, quiet=True, make_outputs=False))
        if not res.ok:
            return method, None
        report = build_report(res.tlog, scen, method, run_seed)
        (run_dir / "report.json").write_text(json.dumps(report, indent=2))
        return method, report

    from rich.progress import Progress

    with Progress(disable=not progress, transient=False) as bar, \
            ThreadPoolExecutor(max_workers=jobs) as pool:
        task = bar.add_task(f"{scenario.name}: {len(tasks)} runs", total=len(tasks))
        futures = [pool.submit(one, m, s) for m, s in tasks]
        for fut in as_completed(futures):
            method, report = fut.result()
            if report is None:
                rows[method].failed_runs += 1
            else:
                rows[method].reports.append(report)
            bar.advance(task)
    table = render_table(rows, scenario.name, runs, seed, sigma_m)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "table.md.tmp"
    tmp.write_text(table)
    tmp.replace(out_dir / "table.md")
    return CompareResult(scenario.name, runs, seed, rows, table)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario file or shipped name (default: paper_three_drones)")
    parser.add_argument("--runs", type=int, default=5, metavar="N", help="runs per method")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first seed")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR")
    parser.add_argument("--methods", default=",".join(METHOD_CHOICES),
                        help="comma-separated methods (default: all)")
    parser.add_argument("--sigma", type=float, default=0.3, metavar="M",
                        help="start perturbation standard deviation, metres (default 0.3)")
    parser.add_argument("--duration", type=_positive, default=None, metavar="S",
                        help="simulated seconds per run (default: the scenario's)")
    parser.add_argument("--jobs", type=int, default=None, help="runs in parallel (default: cores)")


def run(args: argparse.Namespace) -> int:
    name = args.scenario or DEFAULT_SCENARIO
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHOD_CHOICES]
    if bad or not methods:
        print(f"--methods: unknown {', '.join(bad) or '(none)'}; choose from "
              f"{', '.join(METHOD_CHOICES)}", file=sys.stderr)
        return 2
    if args.runs < 1:
        print(f"--runs must be >= 1, got {args.runs}", file=sys.stderr)
        return 2
    if args.sigma < 0:
        print(f"--sigma must be >= 0, got {args.sigma}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(name)
    except ScenarioError as err:
        for line in err.errors:
            print(f"{name}: {line}", file=sys.stderr)
        return 2
    out = args.out or default_out_dir(scenario).with_name(f"compare-{scenario.name}")
    result = compare(scenario, methods, args.runs, args.seed, out, sigma_m=args.sigma,
                     jobs=args.jobs, duration_s=args.duration)
    print(result.table_md)
    print(f"table: {out / 'table.md'}")
    failed = sum(r.failed_runs for r in result.rows.values())
    return 1 if failed else 0
