"""`fsitl compare --engine batch`: sweeps of batch flights on local cores or a Dask cluster.

One concern: where the runs of a sweep execute. A run is ``fly_and_report``: the perturbed
scenario (as YAML text, so a remote worker needs no shared disk) flown by ``fsitl run``'s own
``fly`` with ``engine="batch"`` (so its scenario rewriting, run directory and report are the
MAVLink runs' code), reduced to its report.json dict. Runs go in chunks (fewer, larger
tasks: a batch run of the paper scenario is far shorter than a task's scheduling cost on a
cluster), to a local process pool or, with ``scheduler``, to a Dask distributed cluster
(``dask scheduler`` / ``dask worker``). A run's result depends only on its scenario,
method and seed, so a cluster gives the local results exactly.

Interface:
    RunTask(method, seed, scenario_yaml, duration_s, run_dir)   # run_dir None: a temp dir
    fly_and_report(task) -> dict | None        # None: the flight failed
    fly_chunk(tasks) -> [(method, seed, report | None)]
    run_sweep(tasks, jobs, scheduler=None, chunk=None) -> iterator of (method, seed, report)
"""

from __future__ import annotations

import math
import multiprocessing
import tempfile
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

Outcome = tuple[str, int, dict[str, Any] | None]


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


def fly_chunk(tasks: Sequence[RunTask]) -> list[Outcome]:
    return [(t.method, t.seed, fly_and_report(t)) for t in tasks]


def chunks(tasks: Sequence[RunTask], size: int) -> list[list[RunTask]]:
    return [list(tasks[k:k + size]) for k in range(0, len(tasks), size)]


def default_chunk(n_tasks: int, workers: int) -> int:
    """About four chunks per worker: large enough to amortise a task, small enough to
    balance the load when runs differ in cost."""
    return max(1, math.ceil(n_tasks / (4 * max(1, workers))))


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
