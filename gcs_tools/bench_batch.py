"""`fsitl bench --batch`: the batch engine's speed, against issue 10's targets.

One concern: measuring batch/engine.py (no sockets) on the paper scenario (N = 3) and on
generated grids with a range topology (N = 1,000 and 10,000, a few control ticks each: the
real-time factor is per tick, so a short flight measures it), the same grids with consensus
guidance as one-run stacks (batch/stack.py, agents vectorized over the fleet), the same
grids (slots guidance) as `fsitl run GRID --engine batch` flies them for 10 s with the report
it writes, flight and report timed together (the issue's 10,000-drone target is "report
included"), and the sweep throughput of ``fsitl compare --engine batch`` in run-seconds
per wall second (the improved APF; ORCA and CBF, a tenth as many runs: all stacked). Each
figure is wall time on this machine, with the process's CPU time beside it (a loaded machine
shares its cores).

Interface: ``run_batch_benchmarks(sizes, sweep_runs, as_json) -> int``
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import yaml

from gcs_tools.bench import machine_name

GRID_SPACING_M = 4.0
GRID_RANGE_M = 4.5  # the four grid neighbours (and the leader)
TARGETS = {3: 100.0, 10_000: 1.0}  # real-time factor (issue 10)


@dataclass
class BatchBench:
    name: str
    sim_s: float
    wall_s: float
    cpu_s: float
    setup_s: float
    target: float | None

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def grid_yaml(n: int) -> str:
    return yaml.safe_dump({
        "name": f"batch_grid_{n}", "duration_s": 60.0, "seed": 0,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 0.0},
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 300.0},
                  {"x_m": 20000.0, "y_m": 0.0, "alt_m": 300.0}],
        "guidance": "slots",
        "topology": {"range_m": GRID_RANGE_M},
        "formation": {"generate": {"shape": "grid", "count": n, "spacing_m": GRID_SPACING_M,
                                   "start_jitter_m": 0.2}},
    })


def bench_flight(n: int, sim_s: float) -> BatchBench:
    from batch.engine import BatchConfig, BatchFlight
    from gcs_tools.run import scenario_for_method
    from scenarios import load_scenario
    from scenarios.loader import parse_scenario

    t0 = time.perf_counter()
    if n == 3:
        name, scenario = "paper_three_drones", load_scenario("paper_three_drones")
    else:
        name = f"grid {n}, range {GRID_RANGE_M:g} m"
        scenario = parse_scenario(yaml.safe_load(grid_yaml(n)), source=name)
    flight = BatchFlight(BatchConfig(scenario_for_method(scenario, "improved"),
                                     duration_s=sim_s))
    setup = time.perf_counter() - t0
    w0, c0 = time.perf_counter(), time.process_time()
    result = flight.run()
    return BatchBench(f"batch flight N={n} ({name})", result.sim_time_s,
                      time.perf_counter() - w0, time.process_time() - c0, setup,
                      TARGETS.get(n))


def bench_sweep(runs: int, sim_s: float, method: str = "improved") -> BatchBench:
    """``fsitl compare --engine batch`` of ``runs`` paper runs, reports included: every
    method flies as run stacks (batch/stack.py; ORCA's and CBF's solvers per agent)."""
    from gcs_tools.compare import compare
    from gcs_tools.run import usable_cores
    from scenarios import load_scenario

    jobs = usable_cores()
    with tempfile.TemporaryDirectory(prefix="fsitl-bench-sweep-") as tmp:
        w0, c0 = time.perf_counter(), time.process_time()
        compare(load_scenario("paper_three_drones"), [method], runs, 0, Path(tmp),
                duration_s=sim_s, progress=False, engine="batch", jobs=jobs)
        wall = time.perf_counter() - w0
    # target: 4,000 runs of 150 s in 5 minutes
    return BatchBench(f"sweep ({method}), {runs} paper runs x {sim_s:g} s, {jobs} processes",
                      runs * sim_s, wall, time.process_time() - c0, 0.0,
                      4000 * 150.0 / 300.0 if method == "improved" else None)


def bench_stack_grid(n: int, sim_s: float) -> BatchBench:
    """One n-drone grid (range topology, consensus guidance) as a one-run stack: the agents
    vectorized over the fleet (agent/vector.py), as `fsitl run --engine batch` flies it."""
    from batch.stack import RunStack
    from gcs_tools.run import usable_cores
    from scenarios.loader import parse_scenario

    t0 = time.perf_counter()
    data = yaml.safe_load(grid_yaml(n))
    data["guidance"] = "consensus"
    scenario = parse_scenario(data, source=f"grid {n}")
    stack = RunStack([scenario], "improved", sim_s, threads=usable_cores())
    setup = time.perf_counter() - t0
    w0, c0 = time.perf_counter(), time.process_time()
    result = stack.run()
    return BatchBench(f"stack flight N={n} (grid, range {GRID_RANGE_M:g} m, consensus)",
                      result.ticks * 0.05, time.perf_counter() - w0,
                      time.process_time() - c0, setup, TARGETS.get(n))


def bench_run_with_report(n: int, sim_s: float) -> BatchBench:
    """What the issue's 10,000-drone target measures: `fsitl run GRID --engine batch` of the
    generated grid (range topology, slots guidance as generated), the flight and the report
    it writes (flight.npz read back, report.json / report.md, the plots) timed together;
    set-up (scenario, the stack's topology) apart, as for the other lines."""
    import contextlib
    import io

    from batch.stack import RunStack
    from gcs_tools.batch_run import fly_one_run_stack
    from gcs_tools.run import RunConfig, RunResult, finish, usable_cores
    from scenarios.loader import parse_scenario

    with tempfile.TemporaryDirectory(prefix="fsitl-bench-run-") as tmp:
        out = Path(tmp)
        t0 = time.perf_counter()
        scenario = parse_scenario(yaml.safe_load(grid_yaml(n)), source=f"grid {n}")
        scenario = scenario.model_copy(update={"duration_s": sim_s})
        stack = RunStack([scenario], "improved", sim_s, threads=usable_cores())
        setup = time.perf_counter() - t0
        w0, c0 = time.perf_counter(), time.process_time()
        tlog = fly_one_run_stack(stack, out)
        cfg = RunConfig(scenario=scenario, out_dir=out, engine="batch")
        with contextlib.redirect_stdout(io.StringIO()):  # the run's summary lines
            rc = finish(cfg, RunResult(out_dir=out, tlog=tlog), make_outputs=True)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if rc != 0 or not (out / "report.json").exists():
            raise RuntimeError(f"the {n}-drone run wrote no report")
    return BatchBench(f"run N={n} with report (grid, range {GRID_RANGE_M:g} m, slots)",
                      sim_s, wall, cpu, setup, TARGETS.get(n))


def run_batch_benchmarks(sizes: list[int], sweep_runs: int, as_json: bool) -> int:
    results = [bench_flight(n, 10.0 if n <= 10 else 0.1) for n in sizes]
    results += [bench_stack_grid(n, 2.0) for n in sizes if n > 10]
    results += [bench_run_with_report(n, 10.0) for n in sizes if n > 10]
    if sweep_runs > 0:
        results.append(bench_sweep(sweep_runs, 20.0))
        for method in ("orca", "cbf"):
            results.append(bench_sweep(max(1, sweep_runs // 10), 20.0, method))
    if as_json:
        print(json.dumps({"machine": machine_name(),
                          "results": [asdict(r) | {"realtime_factor": r.realtime_factor}
                                      for r in results]}, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"fsitl bench --batch on {machine_name()}")
    for col in ("what", "simulated", "wall", "CPU", "set-up", "sim s / wall s", "target"):
        table.add_column(col)
    for r in results:
        table.add_row(r.name, f"{r.sim_s:g} s", f"{r.wall_s:.2f} s", f"{r.cpu_s:.2f} s",
                      f"{r.setup_s:.1f} s", f"{r.realtime_factor:.2f}",
                      "" if r.target is None else f">= {r.target:g}")
    Console().print(table)
    return 0
