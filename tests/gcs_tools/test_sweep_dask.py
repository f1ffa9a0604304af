"""`fsitl compare --engine batch`: a Dask cluster (a scheduler and two workers on loopback,
started here with `dask scheduler` / `dask worker`) gives the local process pool's results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gcs_tools.compare import compare
from scenarios import load_scenario

DASK = Path(sys.executable).with_name("dask")


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[str]:
    if not DASK.exists():
        pytest.skip(f"no {DASK} (the dask CLI of distributed)")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    info = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(info)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 120
        while not info.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert info.exists(), "the dask scheduler never wrote its address"
        address = json.loads(info.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(
                [str(DASK), "worker", address, "--nthreads", "1", "--no-dashboard",
                 "--host", "127.0.0.1", "--local-directory", str(tmp_path / "dask")],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout="60s") as client:  # type: ignore[no-untyped-call]
            client.wait_for_workers(2, timeout=180)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.timeout(900)  # two sweeps and a cluster's start-up on a loaded 2-core machine
def test_dask_cluster_gives_the_local_results(tmp_path: Path, cluster: str) -> None:
    scenario = load_scenario("paper_three_drones")
    args = dict(methods=["improved", "no-weights"], runs=2, seed=4, duration_s=8.0,
                progress=False, engine="batch", jobs=2)
    local = compare(scenario, out_dir=tmp_path / "local", **args)  # type: ignore[arg-type]
    remote = compare(scenario, out_dir=tmp_path / "dask", scheduler=cluster,
                     **args)  # type: ignore[arg-type]
    assert local.failed_runs == 0 and remote.failed_runs == 0
    runs_local = json.loads((tmp_path / "local" / "runs.json").read_text())["runs"]
    runs_dask = json.loads((tmp_path / "dask" / "runs.json").read_text())["runs"]
    assert runs_dask == runs_local
    for method in ("improved", "no-weights"):
        assert [r["seed"] for r in runs_local[method]] == [4, 5]
        assert all(r["duration_s"] > 7.0 for r in runs_local[method])
    # different seeds perturb the start differently: the runs are not copies of each other
    assert runs_local["improved"][0]["min_separation_m"] != runs_local["improved"][1][
        "min_separation_m"]
    # the local runs keep their run directories, as MAVLink compare runs do
    assert (tmp_path / "local" / "improved" / "seed4" / "flight.tlog").stat().st_size > 10_000

    # enough runs to fly as run stacks (gcs_tools.sweep.STACK_MIN_RUNS), split into other
    # chunks on the cluster (two workers: two stacks of 16) than locally (one process: one
    # stack of 32): the same reports
    from gcs_tools.sweep import STACK_MIN_RUNS

    many = dict(args, methods=["improved"], runs=2 * STACK_MIN_RUNS, duration_s=3.0, jobs=1)
    compare(scenario, out_dir=tmp_path / "local-stack", **many)  # type: ignore[arg-type]
    compare(scenario, out_dir=tmp_path / "dask-stack", scheduler=cluster,
            **many)  # type: ignore[arg-type]
    stacked = []
    for side in ("local-stack", "dask-stack"):
        reports = json.loads((tmp_path / side / "runs.json").read_text())["runs"]["improved"]
        assert len(reports) == 2 * STACK_MIN_RUNS
        assert all(r["engine"] == "batch-stack" for r in reports)
        for r in reports:  # CPU per tick: a measurement of the machine, not of the flight
            assert all(a["compute_cpu_us_per_tick"] >= 0.0 for a in r.pop("agents"))
        stacked.append(reports)
    assert stacked[0] == stacked[1]


def test_chunks_share_every_method_and_keep_every_task() -> None:
    from gcs_tools.sweep import RunTask, chunks

    tasks = [RunTask(m, k, "", 1.0, None) for m in ("orca", "cbf", "improved")
             for k in range(10)]
    parts = chunks(tasks, 8)
    assert len(parts) == 4 and all(len(p) <= 8 for p in parts)
    assert sorted((t.method, t.seed) for p in parts for t in p) == sorted(
        (t.method, t.seed) for t in tasks)
    for p in parts:  # each worker flies some of every method, not one method alone
        assert {t.method for t in p} == {"orca", "cbf", "improved"}
    assert chunks(tasks[:3], 8) == [tasks[:3]]
