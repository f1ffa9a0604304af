"""`fsitl bench`: the speed and memory targets, measured (never asserted in unit tests).

Benchmarks the hot paths that decide how far fsitl scales: the vectorized physics + inner
loops step over N aircraft, the batch APF field over N agents (dense numpy and cKDTree
paths), MAVLink telemetry encoding, and the memory of a large fleet. Each line states its
target; ``--check`` exits 1 when a target is missed.

``--closed-loop`` instead flies whole scenarios over MAVLink in lockstep (`fsitl run`'s
processes: the fdm, the agent hosts, the tlog relay): the paper scenario for N = 3 and
generated grids (scenario files written to a temporary directory) for larger N, and reports
the fdm loop's real-time factor (from its own end-of-run line, so start-up is excluded), the
whole run's, and the peak memory of all the run's processes per vehicle. The machine (CPU,
cores, load average) is named with the figures, since they are only comparable on one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import sys
import tempfile
import threading
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from scenarios import Scenario


@dataclass
class BenchResult:
    name: str
    value: float
    unit: str
    target: float
    higher_is_better: bool

    @property
    def ok(self) -> bool:
        return self.value >= self.target if self.higher_is_better else self.value <= self.target


def _best_of(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _grid(n: int, spacing_m: float) -> np.ndarray:
    side = int(np.ceil(np.sqrt(n)))
    idx = np.arange(n)
    return np.stack([(idx // side) * spacing_m, (idx % side) * spacing_m,
                     np.full(n, -100.0)], axis=1).astype(np.float64)


def bench_physics(n: int, sim_s: float = 1.0) -> BenchResult:
    """Real-time factor of the physics + inner loops for n aircraft (one core)."""
    from fdm.airframe import DEFAULT_AIRFRAME
    from fdm.loops import TABLE2_GAINS, Commands, InnerLoops
    from fdm.model import initial_state, step
    from scenarios.links import PHYSICS_DT_S

    af = DEFAULT_AIRFRAME
    state0 = initial_state(_grid(n, 4.0), np.zeros(n), np.full(n, af.airspeed_cruise_mps), af)
    loops = InnerLoops(n, TABLE2_GAINS.copy(), af)
    cmd = Commands.hold(state0, af.airspeed_cruise_mps)
    steps = round(sim_s / PHYSICS_DT_S)

    targets = loops.targets(cmd)  # as fdm.core: once per control period, here once

    def run() -> None:
        s = state0
        for _ in range(steps):
            s = step(s, loops.update(s, cmd, PHYSICS_DT_S, targets), af, PHYSICS_DT_S)

    wall = _best_of(run, 3)
    return BenchResult(f"physics+loops, {n} aircraft", sim_s / wall, "x real time",
                       target=10.0 if n <= 1000 else 1.0, higher_is_better=True)


def bench_field(n: int) -> BenchResult:
    """Wall time of one batch field evaluation for n agents on a 4 m lattice."""
    from agent.field import PairFieldParams, batch_pair_corrections, k_balance

    params = PairFieldParams(r_min_m=2.0, r_max_m=10.0, b=1.0, c=1.0,
                             max_separation_speed_mps=5.0)
    pos = _grid(n, 4.0) + np.random.default_rng(0).normal(0, 0.3, (n, 3))
    weights = np.ones((n, n)) - np.eye(n)
    k = np.full((n, n), k_balance(4.0, params))
    wall = _best_of(lambda: batch_pair_corrections(pos, weights, k, params), 3)
    return BenchResult(f"batch APF field, {n} agents", wall * 1e3, "ms per evaluation",
                       target=50.0 if n <= 1000 else 500.0, higher_is_better=False)


def bench_encode(count: int = 20000) -> BenchResult:
    """GLOBAL_POSITION_INT packets encoded per second (the fdm's per-vehicle cost)."""
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def run() -> None:
        for i in range(count):
            mav.global_position_int_encode(i, 300000000, 1200000000, 500000, 500000,
                                           1800, 0, 0, 9000).pack(mav)

    wall = _best_of(run, 2)
    return BenchResult("MAVLink encode GLOBAL_POSITION_INT", count / wall, "msgs/s",
                       target=50000.0, higher_is_better=True)


def bench_memory(n: int) -> BenchResult:
    """Peak Python memory of a fleet's state, loops and one step, per aircraft."""
    from fdm.airframe import DEFAULT_AIRFRAME
    from fdm.loops import TABLE2_GAINS, Commands, InnerLoops
    from fdm.model import initial_state, step

    af = DEFAULT_AIRFRAME
    tracemalloc.start()
    state = initial_state(_grid(n, 4.0), np.zeros(n), np.full(n, af.airspeed_cruise_mps), af)
    loops = InnerLoops(n, TABLE2_GAINS.copy(), af)
    state = step(state, loops.update(state, Commands.hold(state, af.airspeed_cruise_mps), 0.01),
                 af, 0.01)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return BenchResult(f"memory, {n} aircraft", peak / n, "bytes per aircraft",
                       target=4096.0, higher_is_better=False)


GRID_SPACING_M = 4.0
GRID_HEARING_M = 10.0  # r_max: beyond it the pair field is zero, so the radio need not relay


def grid_scenario(n: int, duration_s: float) -> Scenario:
    """n drones on a 4 m grid (rows across the track), the leader at the front on its route
    north, swarm_50's settings; i hears j within r_max, every follower hears the leader."""
    from scenarios import load_scenario

    template = load_scenario("swarm_50")
    side = math.ceil(math.sqrt(n))
    k = np.arange(n)
    x = -(k // side) * GRID_SPACING_M
    y = (k % side - (side - 1) / 2.0) * GRID_SPACING_M
    alt = 300.0
    ids = [int(i) + 1 for i in k]
    drones = [{"id": s, "role": "leader" if s == 1 else "follower",
               "start": {"x_m": float(x[s - 1]), "y_m": float(y[s - 1]), "alt_m": alt}}
              for s in ids]
    d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    edges = [[i + 1, j + 1] for i in range(n) for j in range(n)
             if i != j and (d[i, j] <= GRID_HEARING_M + 1e-9 or j == 0)]
    slots = {str(s): {"x_m": float(x[s - 1] - x[0]), "y_m": float(y[s - 1] - y[0]),
                      "alt_m": 0.0} for s in ids}
    data = template.model_dump(mode="json", exclude_none=True)
    data.update(
        name=f"grid_{n}", description=f"{n} drones on a {GRID_SPACING_M:g} m grid (bench)",
        duration_s=duration_s, drones=drones, topology={"edges": edges},
        formation={"slots": slots},
        route=[{"x_m": float(x[0]), "y_m": float(y[0]), "alt_m": alt},
               {"x_m": float(x[0]) + 20.0 * duration_s + 1000.0, "y_m": float(y[0]),
                "alt_m": alt}],
    )
    return type(template).model_validate(data)


def machine_name() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f
                        if line.startswith("model name")), cpu)
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"load average {load:.1f} at start")


def _descendants_rss_kib(root: int) -> int:
    """Summed VmRSS of every descendant process of root (Linux /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/status") as f:
                fields = dict(line.split(":", 1) for line in f if ":" in line)
        except OSError:
            continue
        pid = int(entry)
        children.setdefault(int(fields.get("PPid", "0").strip()), []).append(pid)
        rss[pid] = int(fields.get("VmRSS", "0 kB").split()[0])
    total, todo = 0, list(children.get(root, []))
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo += children.get(pid, [])
    return total


_FDM_LINE = re.compile(r"simulated in ([0-9.]+) s wall .* ([0-9.]+)x real time")


@dataclass
class ClosedLoopResult:
    n: int
    scenario: str
    sim_s: float
    fdm_loop_wall_s: float  # the fdm's loop, start-up excluded
    run_wall_s: float  # the whole `fsitl run` flight: processes started to fdm exit
    peak_rss_mib: float  # all of the run's processes together
    ok: bool
    failed: str = ""  # the processes that failed, when not ok

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.fdm_loop_wall_s if self.fdm_loop_wall_s > 0 else 0.0

    @property
    def kib_per_vehicle(self) -> float:
        return self.peak_rss_mib * 1024.0 / self.n


# The paper scenario flies long enough that its start (agents engaging, the leader's mission
# download: ~0.3 s of wall) is a few per cent of the figure, not a third of a 20 s flight's;
# a grid's 20 s is already seconds to minutes of wall.
PAPER_FLIGHT_S = 300.0
GRID_FLIGHT_S = 20.0


def bench_closed_loop(n: int, duration_s: float, workdir: Path) -> ClosedLoopResult:
    """One lockstep flight over MAVLink: the paper scenario for n = 3, else a grid."""
    from gcs_tools.run import RunConfig, fly, usable_cores
    from scenarios import load_scenario
    from scenarios.variants import write_scenario

    if n == 3:
        base = load_scenario("paper_three_drones")
        scenario = base.model_copy(update={"duration_s": duration_s})
    else:
        scenario = grid_scenario(n, duration_s)
    out = workdir / scenario.name
    out.mkdir(parents=True, exist_ok=True)
    write_scenario(scenario, out / "generated.yaml")  # the scenario file flown, kept with it
    peak = 0
    done = threading.Event()

    def watch() -> None:
        nonlocal peak
        while not done.wait(0.5):
            peak = max(peak, _descendants_rss_kib(os.getpid()))

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    # N = 3: one process per agent, as `fsitl run`; above, one agent host per core (a lockstep
    # tick waits for the slowest host, and more hosts than cores only add switching)
    per_host = None if n <= 3 else math.ceil(n / usable_cores())
    try:
        result = fly(RunConfig(scenario=scenario, out_dir=out, clock="lockstep",
                               agents_per_process=per_host))
    finally:
        done.set()
        watcher.join()
    log_path = out / "logs" / "fdm.log"  # absent when the agents never came up
    log = log_path.read_text(errors="replace") if log_path.exists() else ""
    found = _FDM_LINE.search(log)
    loop_wall = float(found.group(1)) if found else 0.0
    failed = ", ".join(f"{p} ({result.reasons.get(p, result.returncodes.get(p))})"
                       for p in result.failed)
    return ClosedLoopResult(n, scenario.name, duration_s, loop_wall, result.wall_s,
                            peak / 1024.0, result.ok and found is not None, failed)


def run_closed_loop(sizes: list[int], duration_s: float | None, as_json: bool,
                    out_dir: Path | None = None) -> int:
    """The flights go to out_dir (kept: scenario files, logs, tlogs), else a temporary one.
    duration_s None: PAPER_FLIGHT_S for the paper scenario, GRID_FLIGHT_S for a grid."""
    machine = machine_name()
    results: list[ClosedLoopResult] = []
    with tempfile.TemporaryDirectory(prefix="fsitl-bench-") as tmp:
        for n in sizes:
            flight_s = duration_s or (PAPER_FLIGHT_S if n == 3 else GRID_FLIGHT_S)
            results.append(bench_closed_loop(n, flight_s, out_dir or Path(tmp)))
    if as_json:
        print(json.dumps({"machine": machine, "results": [
            asdict(r) | {"realtime_factor": r.realtime_factor,
                         "kib_per_vehicle": r.kib_per_vehicle} for r in results]}, indent=2))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"fsitl bench --closed-loop (lockstep, MAVLink)\n{machine}")
        for col in ("N", "scenario", "simulated", "fdm loop", "real time", "whole run",
                    "memory / vehicle", "ok"):
            table.add_column(col)
        for r in results:
            table.add_row(str(r.n), r.scenario, f"{r.sim_s:g} s", f"{r.fdm_loop_wall_s:.1f} s",
                          f"{r.realtime_factor:.2f}x", f"{r.run_wall_s:.1f} s",
                          f"{r.kib_per_vehicle / 1024.0:.1f} MiB",
                          "yes" if r.ok else f"[red]no[/red] {r.failed}")
        Console().print(table)
    return 0 if all(r.ok for r in results) else 1


def run_benchmarks(sizes: list[int]) -> list[BenchResult]:
    results: list[BenchResult] = []
    for n in sizes:
        results.append(bench_physics(n))
    for n in sizes:
        results.append(bench_field(n))
    results.append(bench_encode())
    results.append(bench_memory(max(sizes)))
    return results


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default=None,
                        help="fleet sizes, comma-separated (default 3,100,1000; with "
                             "--closed-loop 3,100,255)")
    parser.add_argument("--closed-loop", action="store_true",
                        help="fly the sizes over MAVLink in lockstep and report the real-time "
                             "factor and memory per vehicle (paper scenario for 3, grids above)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated seconds per closed-loop flight (default "
                             f"{PAPER_FLIGHT_S:g} for the paper scenario, {GRID_FLIGHT_S:g} "
                             "for the grids)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="keep the closed-loop flights (scenario files, logs, tlogs) here")
    parser.add_argument("--batch", action="store_true",
                        help="time the batch engine (sizes default 3,1000,10000) and a sweep "
                             "of --sweep-runs paper runs (gcs_tools.bench_batch)")
    parser.add_argument("--sweep-runs", type=int, default=1000, metavar="R",
                        help="with --batch: runs in the sweep figures (0: none; default 1000)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--check", action="store_true", help="exit 1 if any target is missed")


def run(args: argparse.Namespace) -> int:
    if args.batch:
        from gcs_tools.bench_batch import run_batch_benchmarks

        try:
            batch_sizes = [int(x) for x in (args.sizes or "3,1000,10000").split(",") if x.strip()]
        except ValueError:
            print(f"fsitl bench: --sizes: expected comma-separated integers, got {args.sizes!r}",
                  file=sys.stderr)
            return 2
        if not batch_sizes or min(batch_sizes) < 1 or args.sweep_runs < 0:
            print("fsitl bench: --sizes must be >= 1 and --sweep-runs >= 0", file=sys.stderr)
            return 2
        return run_batch_benchmarks(batch_sizes, args.sweep_runs, args.json)
    spec = args.sizes or ("3,100,255" if args.closed_loop else "3,100,1000")
    try:
        sizes = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        print(f"fsitl bench: --sizes: expected comma-separated integers, got {spec!r}",
              file=sys.stderr)
        return 2
    top = 255 if args.closed_loop else 20000  # MAVLink: 255 sysids per network
    if not sizes or min(sizes) < 1 or max(sizes) > top:
        print(f"fsitl bench: --sizes: each size must be in 1..{top}, got {spec!r}",
              file=sys.stderr)
        return 2
    if args.closed_loop:
        if args.duration is not None and not args.duration > 0:
            print("fsitl bench: --duration must be > 0", file=sys.stderr)
            return 2
        return run_closed_loop(sizes, args.duration, args.json, args.out)
    results = run_benchmarks(sizes)
    if args.json:
        print(json.dumps([asdict(r) | {"ok": r.ok} for r in results], indent=2))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title="fsitl bench")
        for col in ("benchmark", "value", "unit", "target", "met"):
            table.add_column(col)
        for r in results:
            sign = ">=" if r.higher_is_better else "<="
            table.add_row(r.name, f"{r.value:.3g}", r.unit, f"{sign} {r.target:g}",
                          "yes" if r.ok else "[red]no[/red]")
        Console().print(table)
    return 1 if args.check and not all(r.ok for r in results) else 0
