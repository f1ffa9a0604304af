"""`fsitl compare`: every method over N seeded perturbations of the start — the article's Table 3.

Each run is a lockstep ``fsitl run`` child process (reproducible from its seed; on Ctrl-C
compare forwards SIGINT and each run stops its own fdm and agents) whose start positions are
the scenario's plus a seeded Gaussian offset (redrawn if a pair would start in collision).
Seed k gives the same starts to every method, so methods are compared on the same
perturbations. Runs go in parallel, as many as the cores allow. The table gives mean ± std
over the runs of the report.json metrics (docs/metrics.md) and the collision rate (runs with
at least one collision) with its 95 % Wilson interval; a second table gives formation keeping
after the first 10 s and the recovery after the leader's manoeuvres.

Interface: ``collision_distance_m()``, ``wilson_interval(k, n)``,
``render_table(rows, header)``, ``compare(scenario, methods, runs, seed, out_dir, ...) ->
CompareResult``; ``configure(parser)`` / ``run(args)``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs_tools import agent_summary
from gcs_tools.run import METHOD_CHOICES
from gcs_tools.rundir import REPORT_JSON, TLOG, atomic_write
from scenarios import Scenario, ScenarioError, load_scenario
from scenarios.links import (
    add_radio_arguments,
    non_negative_arg,
    positive_arg,
    positive_int_arg,
)
from scenarios.loader import DEFAULT_SCENARIO
from scenarios.variants import effective_scenario, perturbed, write_scenario

# Starts are kept this much farther apart than the collision distance: the recorded
# GLOBAL_POSITION_INT (1e-7 deg, ~1.1 cm) can put a pair that starts 1.501 m apart at
# 1.499 m in the tlog, which the report counts as a collision at t = 0 (3 of 1,000 paper runs
# did, the same 3 for every method, before this margin).
START_MARGIN_M = 0.05


def start_separation_m() -> float:
    """The least distance a perturbed start keeps between two drones."""
    return collision_distance_m() + START_MARGIN_M


def collision_distance_m() -> float:
    """Twice the airframe's collision radius: perturbed starts stay at least this far apart."""
    from fdm.airframe import DEFAULT_AIRFRAME

    return 2.0 * DEFAULT_AIRFRAME.collision_radius_m


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (sane at 0 and n, unlike Wald's)."""
    if n == 0:
        return (0.0, 1.0)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in 0..{n}, got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class MethodRow:
    method: str
    reports: list[dict[str, Any]] = field(default_factory=list)
    failed_seeds: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class CompareHeader:
    """What every figure must name: scenario, seeds, methods, run count (and how it was flown)."""

    scenario: str
    methods: tuple[str, ...]
    runs: int
    seed: int
    sigma_m: float
    duration_s: float
    loss: float = 0.0  # the radio every run flew (the scenario's, or --loss / --latency-ms)
    latency_ms: float = 0.0

    def line(self) -> str:
        seeds = f"{self.seed}" if self.runs == 1 else f"{self.seed}..{self.seed + self.runs - 1}"
        return (f"Scenario `{self.scenario}`; methods {', '.join(self.methods)}; "
                f"{self.runs} run{'s' if self.runs != 1 else ''} per method, seeds {seeds} "
                f"(start perturbed by N(0, {self.sigma_m:g} m) per axis, redrawn while a pair "
                f"starts closer than the {collision_distance_m():g} m collision distance + "
                f"{START_MARGIN_M:g} m; the "
                f"same starts for every method); lockstep, {self.duration_s:g} s simulated per "
                f"run; radio loss {self.loss:g}, latency {self.latency_ms:g} ms. "
                "Mean ± sample std over the runs.")


@dataclass
class CompareResult:
    header: CompareHeader
    rows: dict[str, MethodRow]
    table_md: str
    interrupted: bool = False

    @property
    def failed_runs(self) -> int:
        return sum(len(r.failed_seeds) for r in self.rows.values())


def _mean_std(values: Sequence[float | None], spec: str) -> str:
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if arr.size == 0:
        return "n/a"
    if arr.size == 1:
        return f"{arr[0]:{spec}} (n=1)"
    return f"{arr.mean():{spec}} ± {arr.std(ddof=1):{spec}}"


def _inside(reports: Sequence[dict[str, Any]]) -> str:
    """Runs whose obstacle clearance went negative (a drone inside a sphere), of those with one."""
    clear = [r["obstacle_clearance_m"] for r in reports
             if r.get("obstacle_clearance_m") is not None]
    return f"{sum(1 for c in clear if c < 0)}/{len(clear)}" if clear else "n/a"


def _per_drone_mean(report: dict[str, Any], key: str) -> float | None:
    per = report.get(key)
    if isinstance(per, dict):
        return float(np.mean(list(per.values()))) if per else None
    return None if per is None else float(per)


COLUMNS = ("method", "runs", "converged", "convergence time (s)",
           "control effort ∫‖u‖²dt / drone (s)", "propulsive energy / drone (J)",
           "collision rate [95 % CI]", "min separation (m)", "worst min separation (m)",
           "obstacle clearance (m)", "runs inside an obstacle",
           "leader deviation (m)", "follower deviation (m)", "msgs / agent / s",
           "radio states heard / agent / s", "avoidance CPU / agent / tick (µs)",
           "CBF infeasible periods / run")

FORMATION_COLUMNS = ("method", "runs", "formation error RMS (m)", "formation error max (m)",
                     "time out of formation (s)", "manoeuvres / run", "worst recovery (s)",
                     "runs not recovered", "within [r_min, r_max] [95 % CI]")

NOTES = """
- Definitions: docs/metrics.md. *converged*: runs whose convergence_time_s is not null
  (every formation pair within ±10 % of its desired distance to the end of the run); the
  convergence time is over those runs only.
- *collision rate*: share of runs with at least one collision (two airframes closer than
  twice the collision radius); 95 % Wilson score interval.
- *min separation*: each run's minimum 3-D distance over all pairs; *worst*: the minimum
  over the runs.
- *obstacle clearance*: each run's minimum distance from any drone to any obstacle surface
  (negative: inside); *runs inside an obstacle* counts the runs where it went negative.
- *leader / follower deviation*: mean distance from the nominal track (docs/metrics.md); the
  follower figure is the mean over the followers. The article's weights exist to keep the
  leader's smaller.
- *msgs / agent / s*: MAVLink messages each vehicle sent on the GCS link per simulated
  second (its telemetry), averaged over the vehicles.
- *radio states heard / agent / s*: the neighbour states the fdm's radio relays to each agent
  per simulated second under the method's topology (the article's "communication usage"):
  mean |N_i| x 20 Hz x (1 - loss). It follows from the topology by construction (`traditional`
  hears every drone), so it is stated, not measured.
- *avoidance CPU / agent / tick*: the CPU time (the agent thread's, not wall time) of the
  method's part of each control period (APF field; ORCA; APF + CBF-QP), mean over the
  agents of a run, then mean ± std over the runs; from each agent's exit summary in run.json.
  Measured with the other processes of the flight (and whatever else the machine runs) on
  the same cores, so it is an upper bound of what the method costs alone. Runs flown as a
  run stack (batch/stack.py; report.json "engine": "batch-stack") give each agent its
  share of the vectorized step over every agent of the stack: a fraction of a microsecond,
  not comparable with a method computed one agent at a time.
- *CBF infeasible periods*: control periods in which the CBF-QP had no solution and the
  least-violating one was flown, summed over the agents of a run ("n/a" for other methods).
- Formation table, all over formation pairs after the first 10 s of each run: *formation
  error* is each run's RMS / max of |d - desired|; *time out of formation* the time some pair
  was outside ±10 %; *within [r_min, r_max]* the share of runs in which no formation pair went
  below r_min or beyond r_max (95 % Wilson interval).
- *manoeuvres*: the leader's turns and climbs found in its recorded track; *worst recovery*
  is each run's longest time from a manoeuvre's end until every formation pair is back within
  ±10 % for good, over the runs that recovered from all of theirs; *runs not recovered*
  counts, of the runs with a manoeuvre, those where some manoeuvre never recovered.
"""


def _agent_mean(report: dict[str, Any], key: str) -> float | None:
    values = [float(a[key]) for a in report.get("agents", []) if key in a]
    return float(np.mean(values)) if values else None


def _agent_sum(report: dict[str, Any], key: str) -> float | None:
    values = [float(a[key]) for a in report.get("agents", []) if key in a]
    return float(np.sum(values)) if values else None


def _rate(k: int, n: int) -> str:
    if not n:
        return "n/a"
    lo, hi = wilson_interval(k, n)
    spec = ".1f" if n >= 100 else ".0f"  # 0 of 1,000 is [0, 0.4] %, not [0, 0] %
    return f"{100 * k / n:{spec}} % [{100 * lo:{spec}}, {100 * hi:{spec}}] %"


def _formation_cells(row: MethodRow) -> list[str]:
    reps = row.reports
    # .get: runs.json files written before these metrics existed lack the keys
    within = [r["formation_within_limits_after_10s"] for r in reps
              if r.get("formation_within_limits_after_10s") is not None]
    with_man = [r for r in reps if r.get("manoeuvres")]
    stuck = sum(1 for r in with_man if r.get("unrecovered_manoeuvres", 0) > 0)
    failed = f" ({len(row.failed_seeds)} failed)" if row.failed_seeds else ""
    return [
        row.method,
        f"{len(reps)}{failed}",
        _mean_std([r.get("formation_error_rms_m") for r in reps], ".3f"),
        _mean_std([r.get("formation_error_max_m") for r in reps], ".3f"),
        _mean_std([r.get("time_out_of_formation_s") for r in reps], ".1f"),
        _mean_std([float(len(r["manoeuvres"])) for r in reps if "manoeuvres" in r], ".1f"),
        _mean_std([r.get("worst_recovery_s") for r in with_man], ".1f"),
        f"{stuck}/{len(with_man)}" if with_man else "n/a",
        _rate(sum(1 for w in within if w), len(within)),
    ]


def radio_rate_per_agent(scenario: Scenario, method: str) -> float:
    """Neighbour states relayed per agent per simulated second under the method's topology."""
    from gcs_tools.run import scenario_for_method
    from scenarios.links import CONTROL_PERIOD_S

    flown = scenario_for_method(scenario, method)
    ids = flown.drone_ids
    mean_heard = sum(len(flown.neighbours(i)) for i in ids) / len(ids)
    return mean_heard / CONTROL_PERIOD_S * (1.0 - flown.radio.loss)


def render_table(rows: dict[str, MethodRow], header: CompareHeader,
                 interrupted: bool = False,
                 radio_rates: dict[str, float] | None = None) -> str:
    stop = ("\n\n**Interrupted**: only the runs that finished before Ctrl-C are in the table."
            if interrupted else "")
    lines = [f"# fsitl compare: {header.scenario}", "", header.line() + stop, "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for row in rows.values():
        reps = row.reports
        n = len(reps)
        conv = [r["convergence_time_s"] for r in reps if r["convergence_time_s"] is not None]
        collided = sum(1 for r in reps if r["collisions"] > 0)
        rate = _rate(collided, n)
        seps = [r["min_separation_m"] for r in reps if r["min_separation_m"] is not None]
        failed = f" ({len(row.failed_seeds)} failed)" if row.failed_seeds else ""
        cells = [
            row.method,
            f"{n}{failed}",
            f"{len(conv)}/{n}",
            _mean_std(conv, ".1f"),
            _mean_std([_per_drone_mean(r, "control_effort") for r in reps], ".2f"),
            _mean_std([_per_drone_mean(r, "propulsive_energy_j") for r in reps], ".0f"),
            rate,
            _mean_std(seps, ".3f"),
            f"{min(seps):.3f}" if seps else "n/a",
            _mean_std([r.get("obstacle_clearance_m") for r in reps], ".2f"),
            _inside(reps),
            _mean_std([r["leader_deviation_m"] for r in reps
                       if r["leader_deviation_m"] is not None], ".3f"),
            _mean_std([_per_drone_mean(r, "follower_deviation_m") for r in reps
                       if r["follower_deviation_m"]], ".3f"),
            _mean_std([_per_drone_mean(r, "messages_per_s_per_agent") for r in reps], ".1f"),
            f"{radio_rates[row.method]:.0f}" if radio_rates and row.method in radio_rates
            else "n/a",
            _mean_std(cpu := [_agent_mean(r, "avoidance_cpu_us_per_tick") for r in reps],
                      ".2f" if max((c for c in cpu if c is not None), default=0.0) < 10 else ".0f"),
            _mean_std([_agent_sum(r, "cbf_infeasible_ticks") for r in reps], ".1f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Formation keeping after the first 10 s, and recovery after manoeuvres", "",
              "| " + " | ".join(FORMATION_COLUMNS) + " |", "|" + "---|" * len(FORMATION_COLUMNS)]
    lines += ["| " + " | ".join(_formation_cells(row)) + " |" for row in rows.values()]
    failed_all = [(r.method, s) for r in rows.values() for s in r.failed_seeds]
    tail = ""
    if failed_all:
        tail = ("\nFailed runs (not in the table; see their run.log): "
                + ", ".join(f"{m} seed {s}" for m, s in failed_all) + "\n")
    return "\n".join(lines) + "\n" + NOTES + tail


class _Flights:
    """The running ``fsitl run`` children, so an interrupt can stop every one of them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._procs: set[subprocess.Popen[bytes]] = set()
        self.stopping = False

    def fly(self, scenario_path: Path, method: str, run_dir: Path, duration_s: float) -> int:
        cmd = [sys.executable, "-m", "gcs_tools", "run", str(scenario_path), "--out",
               str(run_dir), "--method", method, "--lockstep", "--duration", f"{duration_s!r}",
               "--no-report"]
        with open(run_dir / "run.log", "wb") as log:
            with self._lock:
                if self.stopping:
                    return 130
                # Own session: a terminal's Ctrl-C reaches only compare, which forwards exactly
                # one SIGINT (a second one would interrupt `fsitl run` while it cleans up).
                proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
                self._procs.add(proc)
            try:
                return proc.wait()
            finally:
                with self._lock:
                    self._procs.discard(proc)

    def interrupt(self) -> None:
        with self._lock:
            self.stopping = True
            procs = list(self._procs)
        for p in procs:  # `fsitl run` stops its fdm and agents on SIGINT, then exits 130
            if p.poll() is None:
                p.send_signal(signal.SIGINT)


def _fly_mavlink(tasks: Sequence[tuple[str, int]],
                 one: Callable[[str, int], dict[str, Any] | None], jobs: int, name: str,
                 progress: bool, flights: _Flights,
                 done: Callable[[str, int, dict[str, Any] | None], None]) -> None:
    """The MAVLink runs: ``fsitl run`` children from a thread pool; Ctrl-C stops them all
    (``flights.stopping`` says so afterwards)."""
    from rich.progress import Progress

    with Progress(disable=not progress, transient=False) as bar, \
            ThreadPoolExecutor(max_workers=jobs) as pool:
        task = bar.add_task(f"{name}: {len(tasks)} runs", total=len(tasks))
        futures: dict[Future[dict[str, Any] | None], tuple[str, int]] = {
            pool.submit(one, m, s): (m, s) for m, s in tasks}
        try:
            for fut in as_completed(futures):
                method, run_seed = futures[fut]
                try:
                    report = fut.result()
                except Exception as err:  # a broken log is a failed run, not a crash
                    print(f"{method} seed {run_seed}: {err}", file=sys.stderr)
                    report = None
                done(method, run_seed, report)
                bar.advance(task)
        except KeyboardInterrupt:
            for fut in futures:
                fut.cancel()
            flights.interrupt()


# `--engine auto` flies batch above this many runs in all (methods x runs): the batch flight
# is the MAVLink lockstep flight bit for bit (tests/batch/test_equivalence.py) at a fraction
# of its cost; small sweeps keep the MAVLink path, which also exercises the real links.
BATCH_ABOVE_RUNS = 8


def choose_engine(engine: str, total_runs: int) -> str:
    if engine != "auto":
        return engine
    return "batch" if total_runs > BATCH_ABOVE_RUNS else "mavlink"


def compare(scenario: Scenario, methods: Sequence[str], runs: int, seed: int, out_dir: Path,
            sigma_m: float = 0.3, jobs: int | None = None, duration_s: float | None = None,
            progress: bool = True,
            on_done: Callable[[str, int, dict[str, Any] | None], None] | None = None,
            engine: str = "mavlink", scheduler: str | None = None,
            ) -> CompareResult:
    """Fly every (method, seed) pair, write ``out_dir/table.md`` and ``out_dir/runs.json``.

    ``engine``: mavlink (``fsitl run`` children, lockstep) or batch (gcs_tools.sweep: a local
    process pool, or the Dask cluster at ``scheduler``; there the run directories stay on
    the workers' temp dirs and only the reports come back)."""
    from rich.progress import Progress

    from gcs_tools.report import build_report

    duration = float(duration_s if duration_s is not None else scenario.duration_s)
    jobs = jobs or max(1, os.cpu_count() or 2)
    header = CompareHeader(scenario.name, tuple(methods), runs, seed, sigma_m, duration,
                           scenario.radio.loss, scenario.radio.latency_ms)
    rows = {m: MethodRow(m) for m in methods}
    out_dir.mkdir(parents=True, exist_ok=True)
    flights = _Flights()
    # One perturbed scenario per seed, shared by every method.
    scen_paths: dict[int, tuple[Scenario, Path]] = {}
    for k in range(seed, seed + runs):
        scen = perturbed(scenario, k, sigma_m, start_separation_m())
        path = out_dir / f"scenario-seed{k}.yaml"
        write_scenario(scen, path)
        scen_paths[k] = (scen, path)

    def one(method: str, run_seed: int) -> dict[str, Any] | None:
        scen, path = scen_paths[run_seed]
        run_dir = out_dir / method / f"seed{run_seed}"
        run_dir.mkdir(parents=True, exist_ok=True)
        if flights.fly(path, method, run_dir, duration) != 0:
            return None
        report = build_report(run_dir / TLOG, scen, method, run_seed)
        report["agents"] = agent_summary.read(run_dir)  # CPU per tick, method counters
        atomic_write(run_dir / REPORT_JSON, json.dumps(report, indent=2) + "\n")
        return report

    tasks = [(m, s) for s in range(seed, seed + runs) for m in methods]
    interrupted = False

    def done(method: str, run_seed: int, report: dict[str, Any] | None) -> None:
        if report is None:
            rows[method].failed_seeds.append(run_seed)
        else:
            rows[method].reports.append(report)
        if on_done is not None:
            on_done(method, run_seed, report)

    if engine == "batch":
        from gcs_tools.sweep import RunTask, run_sweep

        texts = {k: path.read_text() for k, (_scen, path) in scen_paths.items()}
        sweep = [RunTask(m, k, texts[k], duration,
                         None if scheduler else str(out_dir / m / f"seed{k}"))
                 for m, k in tasks]
        with Progress(disable=not progress, transient=False) as bar:
            task = bar.add_task(f"{scenario.name}: {len(tasks)} batch runs", total=len(tasks))
            try:
                for method, run_seed, report in run_sweep(sweep, jobs, scheduler):
                    if report is not None and scheduler is None:
                        atomic_write(out_dir / method / f"seed{run_seed}" / "report.json",
                                     json.dumps(report, indent=2) + "\n")
                    done(method, run_seed, report)
                    bar.advance(task)
            except KeyboardInterrupt:
                interrupted = True
    else:
        _fly_mavlink(tasks, one, jobs, scenario.name, progress, flights, done)
        interrupted = flights.stopping
    for row in rows.values():  # completion order is arbitrary; the table is by seed
        row.reports.sort(key=lambda r: int(r["seed"]))
        row.failed_seeds.sort()
    table = render_table(rows, header, interrupted,
                         {m: radio_rate_per_agent(scenario, m) for m in methods})
    atomic_write(out_dir / "table.md", table)
    atomic_write(out_dir / "runs.json", json.dumps(
        {"header": header.__dict__ | {"methods": list(methods)},
         "runs": {m: r.reports for m, r in rows.items()},
         "failed": {m: r.failed_seeds for m, r in rows.items()}}, indent=2) + "\n")
    return CompareResult(header, rows, table, interrupted)




def _methods(text: str) -> list[str]:
    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHOD_CHOICES]
    if bad or not methods:
        raise argparse.ArgumentTypeError(
            f"unknown {', '.join(bad) or '(none given)'}; choose from {', '.join(METHOD_CHOICES)}")
    if len(set(methods)) != len(methods):
        raise argparse.ArgumentTypeError(f"a method is listed twice: {text!r}")
    return methods


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario file or shipped name (default: paper_three_drones)")
    parser.add_argument("--runs", type=positive_int_arg, default=5, metavar="N",
                        help="runs per method (default 5)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="first seed (runs use S..S+N-1)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output directory (default runs/compare-<scenario>-<UTC time>)")
    parser.add_argument("--methods", type=_methods, default=list(METHOD_CHOICES),
                        help="comma-separated methods (default: all)")
    parser.add_argument("--sigma", type=non_negative_arg, default=0.3, metavar="M",
                        help="start perturbation standard deviation, metres (default 0.3)")
    parser.add_argument("--duration", type=positive_arg, default=None, metavar="S",
                        help="simulated seconds per run (default: the scenario's)")
    parser.add_argument("--jobs", type=positive_int_arg, default=None, metavar="J",
                        help="runs in parallel (default: the number of cores)")
    parser.add_argument("--engine", choices=("auto", "mavlink", "batch"), default="auto",
                        help="mavlink: fsitl run children over UDP; batch: in-process flights "
                             "(bit-identical) on a process pool or --scheduler; auto (default): "
                             f"batch above {BATCH_ABOVE_RUNS} runs in all")
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        help="a Dask distributed scheduler to hand chunks of batch runs to")
    add_radio_arguments(parser)


def run(args: argparse.Namespace) -> int:
    # Ctrl-C interrupts a sweep (its runs stopped, the table of the finished ones written):
    # installed explicitly, since a shell's background job (CI's, nohup's) starts with SIGINT
    # ignored and Python then leaves it ignored, so a SIGINT would never reach the sweep
    signal.signal(signal.SIGINT, signal.default_int_handler)
    name = args.scenario or DEFAULT_SCENARIO
    try:
        scenario = effective_scenario(load_scenario(name), loss=args.loss,
                                      latency_ms=args.latency_ms)
    except ScenarioError as err:
        for line in err.errors:
            print(f"fsitl compare: {name}: {line}", file=sys.stderr)
        return 2
    if args.duration is not None and not math.isfinite(args.duration):
        print(f"fsitl compare: --duration must be finite, got {args.duration}", file=sys.stderr)
        return 2
    engine = choose_engine(args.engine, args.runs * len(args.methods))
    from scenarios.schema import mavlink_limit_error

    too_many = mavlink_limit_error(scenario.drone_ids)
    if too_many is not None and engine == "mavlink":
        print(f"fsitl compare: {name}: {too_many}", file=sys.stderr)
        return 2
    if args.scheduler is not None and engine != "batch":
        print("fsitl compare: --scheduler hands batch runs to Dask: use --engine batch",
              file=sys.stderr)
        return 2
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        print(f"fsitl compare: --scheduler {args.scheduler}: expected tcp://HOST:PORT",
              file=sys.stderr)
        return 2
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    out: Path = args.out or Path("runs") / f"compare-{scenario.name}-{stamp}"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-probe"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        print(f"fsitl compare: --out {out}: {err.strerror or err}", file=sys.stderr)
        return 2
    try:
        result = compare(scenario, args.methods, args.runs, args.seed, out, sigma_m=args.sigma,
                         jobs=args.jobs, duration_s=args.duration, engine=engine,
                         scheduler=args.scheduler)
    except ValueError as err:  # no collision-free perturbation: a bad --sigma for this scenario
        print(f"fsitl compare: --sigma {args.sigma:g}: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # e.g. no scheduler at that address
        print(f"fsitl compare: --scheduler {args.scheduler}: {err}", file=sys.stderr)
        return 2
    print(result.table_md)
    print(f"table: {out / 'table.md'}; per-run reports: {out / 'runs.json'}")
    if result.interrupted:
        print("fsitl compare: interrupted; the table holds the runs that finished",
              file=sys.stderr)
        return 130
    if result.failed_runs:
        print(f"fsitl compare: {result.failed_runs} run(s) failed (see their run.log)",
              file=sys.stderr)
        return 1
    return 0
