"""`fsitl bench`: the speed and memory targets, measured (never asserted in unit tests).

Benchmarks the hot paths that decide how far fsitl scales: the vectorized physics + inner
loops step over N aircraft, the batch APF field over N agents (dense numpy and cKDTree
paths), MAVLink telemetry encoding, and the memory of a large fleet. Each line states its
target; ``--check`` exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np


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

    def run() -> None:
        s = state0
        for _ in range(steps):
            s = step(s, loops.update(s, cmd, PHYSICS_DT_S), af, PHYSICS_DT_S)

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
    parser.add_argument("--sizes", default="3,100,1000", help="fleet sizes (comma-separated)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--check", action="store_true", help="exit 1 if any target is missed")


def run(args: argparse.Namespace) -> int:
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        print(f"fsitl bench: --sizes: expected comma-separated integers, got {args.sizes!r}",
              file=sys.stderr)
        return 2
    if not sizes or min(sizes) < 1 or max(sizes) > 20000:
        print(f"fsitl bench: --sizes: each size must be in 1..20000, got {args.sizes!r}",
              file=sys.stderr)
        return 2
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
