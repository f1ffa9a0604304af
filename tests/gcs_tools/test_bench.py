"""`fsitl bench`: the benchmark entries and their targets (the targets are checked by
``fsitl bench --check``, not here: timing depends on the machine)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gcs_tools.bench import BenchResult
from gcs_tools.cli import main

REPO = Path(__file__).resolve().parents[2]
ENV = os.environ | {"PYTHONPATH": os.pathsep.join(
    p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}


def test_bench_json_entries() -> None:
    proc = subprocess.run([sys.executable, "-m", "gcs_tools", "bench", "--sizes", "3,50",
                           "--json"], capture_output=True, text=True, cwd=REPO, env=ENV,
                          timeout=180, check=False)
    assert proc.returncode == 0, proc.stderr
    entries = json.loads(proc.stdout)
    names = [e["name"] for e in entries]
    assert names == ["physics+loops, 3 aircraft", "physics+loops, 50 aircraft",
                     "batch APF field, 3 agents", "batch APF field, 50 agents",
                     "MAVLink encode GLOBAL_POSITION_INT", "memory, 50 aircraft"]
    for e in entries:
        assert set(e) == {"name", "value", "unit", "target", "higher_is_better", "ok"}
        assert isinstance(e["value"], float) and math.isfinite(e["value"]) and e["value"] > 0
        assert isinstance(e["target"], float) and e["target"] > 0
        assert isinstance(e["unit"], str) and e["unit"]
        # "ok" is the comparison of value and target in the stated direction
        met = e["value"] >= e["target"] if e["higher_is_better"] else e["value"] <= e["target"]
        assert e["ok"] is met, e


def test_bench_result_ok_direction() -> None:
    assert BenchResult("a", 12.0, "x", 10.0, higher_is_better=True).ok
    assert not BenchResult("a", 8.0, "x", 10.0, higher_is_better=True).ok
    assert BenchResult("b", 8.0, "ms", 10.0, higher_is_better=False).ok
    assert not BenchResult("b", 12.0, "ms", 10.0, higher_is_better=False).ok


def test_bench_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--sizes", "2"]) == 0
    out = capsys.readouterr().out
    assert "fsitl bench" in out and "physics+loops, 2 aircraft" in out and ">=" in out


@pytest.mark.parametrize(("sizes", "words"), [
    ("three", "comma-separated integers"),
    ("0", "1..20000"),
    ("3,50000", "1..20000"),
    (",", "1..20000"),
])
def test_bench_bad_sizes_exit_2(sizes: str, words: str,
                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--sizes", sizes]) == 2
    out = capsys.readouterr()
    assert "--sizes" in out.err and words in out.err and out.out == ""


@pytest.mark.parametrize("n", [10, 100, 255])
def test_closed_loop_grid_scenarios_are_valid_scenarios(n: int, tmp_path: Path) -> None:
    """The generated grids load like shipped files: n drones, 4 m apart, the leader heard by
    every follower, every other edge within r_max (the flights are `fsitl bench
    --closed-loop`'s, not a test's)."""
    from gcs_tools.bench import GRID_HEARING_M, grid_scenario
    from scenarios import load_scenario
    from scenarios.variants import write_scenario

    path = tmp_path / f"grid_{n}.yaml"
    write_scenario(grid_scenario(n, 10.0), path)
    sc = load_scenario(path)
    assert sc.drone_ids == list(range(1, n + 1)) and sc.duration_s == 10.0
    start = sc.start_positions_m()
    gaps = [math.dist(start[i], start[j]) for i in range(n) for j in range(i + 1, n)]
    assert min(gaps) == pytest.approx(4.0)
    edges = {(i, j) for i in sc.drone_ids for j in sc.neighbours(i)}
    assert all((i, 1) in edges for i in sc.drone_ids if i != 1)
    assert all(math.dist(start[i - 1], start[j - 1]) <= GRID_HEARING_M + 1e-9
               for i, j in edges if j != 1)


def test_closed_loop_rejects_more_than_255_vehicles() -> None:
    assert main(["bench", "--closed-loop", "--sizes", "256"]) == 2
