"""`fsitl compare --engine batch`: sweeps of batch flights on local cores or a Dask cluster.

One concern: where the runs of a sweep execute. A run is ``fly_and_report``: the perturbed
scenario (as YAML text, so a remote worker needs no shared disk) flown by ``fsitl run``'s own
``fly`` with ``engine="batch"`` (so its scenario rewriting, run directory and report are the
MAVLink runs' code), reduced to its report.json dict. Runs go in chunks (fewer, larger
tasks: a batch run of the paper scenario is far shorter than a task's scheduling cost on a
cluster), to a local process pool or, with ``scheduler``, to a Dask distributed cluster
(``dask scheduler`` / ``dask worker``). Within a chunk, the runs a run stack covers
(batch/stack.py: every method, consensus or slot guidance, velocity output) fly as stacks,
one per method
when there are at least STACK_MIN_RUNS of them, and are reported from the stack's arrays
(they keep report.json, no tlog); the others fly one by one with full run directories. A
stacked run flies the flight it would fly alone (tests/batch/test_stack.py), so a run's
result depends only on its scenario, method and seed, and a cluster gives the local
results exactly (the agents' CPU times aside: a measurement of the machine).

Interface:
    RunTask(method, seed, scenario_yaml, duration_s, run_dir)   # run_dir None: a temp dir
    fly_and_report(task) -> dict | None        # None: the flight failed
    fly_chunk(tasks) -> [(method, seed, report | None)]
    fly_stack(tasks) -> [(method, seed, report | None)]   # one method and duration
    run_sweep(tasks, jobs, scheduler=None, chunk=None) -> iterator of (method, seed, report)
"""

from __future__ import annotations

import math
import multiprocessing
import sys
import tempfile
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from scenarios.loader import ScenarioError

if TYPE_CHECKING:
    from scenarios import Scenario

Outcome = tuple[str, int, dict[str, Any] | None]
# Runs a stack covers fly together (batch/stack.py), at most this many per stack: beyond a
# few hundred the arrays are long enough that numpy's per-call cost no longer shows.
STACK_RUNS = True
# A stacked run keeps only its report (no tlog, no plots), so a small sweep flies its runs
# one by one with full run directories; stacks pay from a few tens of runs.
STACK_MIN_RUNS = 16
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's: 10x the pure-Python one
MAX_STACK = 1000


@dataclass(frozen=True)
class RunTask:
    method: str
    seed: int
    scenario_yaml: str  # the perturbed scenario, as compare writes it
    duration_s: float
    run_dir: str | None = None  # keep the run directory here (local runs); None: discard


def fly_and_report(task: RunTask) -> dict[str, Any] | None:
    from gcs_tools.report import build_report
    from gcs_tools.run import RunConfig, fly
    from scenarios.loader import parse_scenario
    from scenarios.variants import effective_scenario

    # the same steps as `fsitl run SCENARIO.yaml --duration D` in a MAVLink compare
    scenario = parse_scenario(yaml.safe_load(task.scenario_yaml), source=f"seed {task.seed}")
    flown = effective_scenario(scenario, duration_s=task.duration_s)
    with tempfile.TemporaryDirectory(prefix="fsitl-sweep-") as tmp:
        out = Path(task.run_dir) if task.run_dir is not None else Path(tmp)
        result = fly(RunConfig(scenario=flown, out_dir=out, method=task.method,
                               engine="batch"))
        if not result.ok:
            return None
        return build_report(result.tlog, scenario, task.method, task.seed)


def _failed(tasks: Sequence[RunTask], err: Exception) -> list[Outcome]:
    """Runs that could not be flown: failed runs in the table, said once, not a crash."""
    for line in str(err).splitlines()[:3]:
        print(f"{tasks[0].method} seed {tasks[0].seed}"
              f"{f' (+{len(tasks) - 1} runs)' if len(tasks) > 1 else ''}: {line}",
              file=sys.stderr, flush=True)
    return [(t.method, t.seed, None) for t in tasks]


def _alone(task: RunTask) -> Outcome:
    try:
        return (task.method, task.seed, fly_and_report(task))
    except (ScenarioError, ValueError) as err:
        return _failed([task], err)[0]


def fly_chunk(tasks: Sequence[RunTask]) -> list[Outcome]:
    """The chunk's runs: those a run stack flies (batch/stack.py), per method and duration
    together; the others one by one. A run whose scenario cannot be flown (the method's
    topology refused, say) is a failed run, reported on stderr."""
    from batch.stack import unsupported
    from scenarios.loader import parse_scenario

    out: list[Outcome] = []
    groups: dict[tuple[str, float], list[tuple[RunTask, Scenario]]] = {}
    for t in tasks:
        scenario = parse_scenario(yaml.load(t.scenario_yaml, Loader=_LOADER),
                                  source=f"seed {t.seed}")
        if STACK_RUNS and unsupported(scenario, t.method) is None:
            groups.setdefault((t.method, t.duration_s), []).append((t, scenario))
        else:
            out.append(_alone(t))
    for group in groups.values():
        if len(group) < STACK_MIN_RUNS:
            out.extend(_alone(t) for t, _ in group)
            continue
        for k in range(0, len(group), MAX_STACK):
            part = [t for t, _ in group[k:k + MAX_STACK]]
            try:
                out.extend(fly_stack(part, [sc for _, sc in group[k:k + MAX_STACK]]))
            except (ScenarioError, ValueError) as err:
                out.extend(_failed(part, err))
    return out


def fly_stack(tasks: Sequence[RunTask],
              scenarios: Sequence[Scenario] | None = None) -> list[Outcome]:
    """Runs of one method and duration as one stack; each run's report from its arrays.

    A stacked run keeps its report.json (no tlog, no plots): ``fsitl run`` of its
    scenario-seedK.yaml with ``--engine batch`` flies the same flight and records it."""
    from agent.summary import summary_record
    from batch.stack import RunStack
    from gcs_tools.flight_arrays import flight_from_arrays
    from gcs_tools.metrics import compute_report, context_for
    from gcs_tools.run import scenario_for_method
    from scenarios.loader import parse_scenario
    from scenarios.variants import effective_scenario

    method, duration = tasks[0].method, tasks[0].duration_s
    if scenarios is None:
        scenarios = [parse_scenario(yaml.load(t.scenario_yaml, Loader=_LOADER),
                                    source=f"seed {t.seed}") for t in tasks]
    flown = [scenario_for_method(effective_scenario(sc, duration_s=duration), method)
             for sc in scenarios]
    try:
        stack = RunStack(flown, method, duration)
        result = stack.run()
    except (ValueError, FloatingPointError):
        return [(t.method, t.seed, None) for t in tasks]
    times = stack.agent_times()
    out: list[Outcome] = []
    for k, (task, sc) in enumerate(zip(tasks, scenarios, strict=True)):
        flight = flight_from_arrays(
            Path(f"stack-seed{task.seed}"), sc.drone_ids, result.t_s, result.gpi[:, k],
            sc.home, hud=(result.hud_t_s, result.hud[:, k]),
            servo=(result.servo_t_s, result.servo[:, k]), messages=result.messages[k])
        report = compute_report(flight, context_for(sc, flight), method, task.seed)
        record = report.to_json_dict()
        record["agents"] = [summary_record(s, method, times, stats) for s, stats in
                            zip(sc.drone_ids, stack.agent_stats(k), strict=True)]
        record["engine"] = "batch-stack"
        if task.run_dir is not None:  # compare writes the report there
            Path(task.run_dir).mkdir(parents=True, exist_ok=True)
        out.append((task.method, task.seed, record))
    return out


def chunks(tasks: Sequence[RunTask], size: int) -> list[list[RunTask]]:
    """Chunks of at most ``size`` tasks, each dealt every n-th task: a compare lists its
    tasks method by method, and methods differ in cost (ORCA's solver per agent against a
    vectorized field), so consecutive slices would leave one worker the dearest method
    alone while the others idle. Every chunk gets its share of each method instead."""
    n = max(1, math.ceil(len(tasks) / max(1, size)))
    return [list(tasks[k::n]) for k in range(n) if tasks[k::n]]


def default_chunk(n_tasks: int, workers: int) -> int:
    """One chunk per worker: a chunk's runs of one method fly as one stack, which gets
    faster per run the more runs it holds (batch/stack.py)."""
    return max(1, math.ceil(n_tasks / max(1, workers)))


def run_sweep(tasks: Sequence[RunTask], jobs: int, scheduler: str | None = None,
              chunk: int | None = None) -> Iterator[Outcome]:
    """Every task's outcome, in completion order."""
    if not tasks:
        return
    if scheduler is not None:
        yield from _dask(tasks, scheduler, chunk)
        return
    size = chunk or default_chunk(len(tasks), jobs)
    # spawn: compare's progress bar runs a thread, and fork with threads is unsafe
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = [pool.submit(fly_chunk, c) for c in chunks(tasks, size)]
        try:
            for fut in as_completed(futures):
                yield from fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _dask(tasks: Sequence[RunTask], scheduler: str, chunk: int | None) -> Iterator[Outcome]:
    from distributed import Client
    from distributed import as_completed as dask_completed

    with Client(scheduler, timeout="30s") as client:  # type: ignore[no-untyped-call]
        workers = max(1, sum(client.nthreads().values()))
        size = chunk or default_chunk(len(tasks), workers)
        futures = [client.submit(fly_chunk, c, pure=False) for c in chunks(tasks, size)]
        try:
            for fut in dask_completed(futures):  # type: ignore[no-untyped-call]
                yield from fut.result()
        except BaseException:
            client.cancel(futures)
            raise
