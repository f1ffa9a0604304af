"""`fsitl compare`: the Table 3 run end to end (short), its table, Ctrl-C, and the helpers
(Wilson interval, seeded start perturbation, table rendering)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs_tools.compare import (
    COLUMNS,
    FORMATION_COLUMNS,
    CompareHeader,
    MethodRow,
    collision_distance_m,
    render_table,
    wilson_interval,
)
from gcs_tools.run import METHOD_CHOICES
from scenarios import load_scenario
from scenarios.variants import perturbed

REPO = Path(__file__).resolve().parents[2]
ENV = os.environ | {"PYTHONPATH": os.pathsep.join(
    p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}


def table_rows(md: str, table: int = 0) -> dict[str, dict[str, str]]:
    """Markdown table number ``table`` (0: Table 3, 1: formation) as {method: {column: cell}}."""
    blocks: list[list[str]] = []
    previous = False
    for ln in md.splitlines():
        is_row = ln.startswith("|")
        if is_row and not previous:
            blocks.append([])
        if is_row:
            blocks[-1].append(ln)
        previous = is_row
    lines = blocks[table]
    cols = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for ln in lines[2:]:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        rows[cells[0]] = dict(zip(cols, cells, strict=True))
    return rows


@pytest.mark.closedloop
def test_compare_short_run_every_method(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    proc = subprocess.run([sys.executable, "-m", "gcs_tools", "compare", "--runs", "2",
                           "--duration", "2", "--seed", "7", "--out", str(out)],
                          capture_output=True, text=True, cwd=REPO, env=ENV, timeout=240,
                          check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    md = (out / "table.md").read_text()
    assert md in proc.stdout  # also printed
    # the line that names scenario, seeds, methods and run count
    assert ("Scenario `paper_three_drones`; methods improved, traditional, no-weights, "
            "no-velocity-term, orca, cbf; 2 runs per method, seeds 7..8") in md
    rows = table_rows(md)
    assert list(rows) == list(METHOD_CHOICES)
    assert list(next(iter(rows.values()))) == list(COLUMNS)
    formation = table_rows(md, 1)
    assert list(formation) == list(METHOD_CHOICES)
    assert list(next(iter(formation.values()))) == list(FORMATION_COLUMNS)
    for method, row in rows.items():
        assert row["runs"] == "2", method
        for col in ("control effort ∫‖u‖²dt / drone (s)", "propulsive energy / drone (J)",
                    "min separation (m)", "msgs / agent / s"):
            mean, _, std = row[col].partition(" ± ")
            assert float(mean) > 0 and float(std) >= 0, (method, col, row[col])
        assert row["collision rate [95 % CI]"].startswith("0 % [0, "), row
        assert float(row["worst min separation (m)"]) > 1.5
    saved = json.loads((out / "runs.json").read_text())
    for method in METHOD_CHOICES:
        reports = saved["runs"][method]
        assert [r["seed"] for r in reports] == [7, 8]
        assert all(r["method"] == method for r in reports)
        assert (out / method / "seed7" / "flight.tlog").stat().st_size > 0
    # the same seed gives every method the same perturbed start
    starts = load_scenario(str(out / "scenario-seed7.yaml")).start_positions_m()
    for method in METHOD_CHOICES:
        flown = load_scenario(str(out / method / "seed7" / "scenario.yaml"))
        assert np.array_equal(flown.start_positions_m(), starts)


def _pids_mentioning(text: str) -> set[int]:
    found = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if text in cmd and state != "Z":
                found.add(int(d.name))
    return found


@pytest.mark.closedloop
def test_compare_sigint_stops_its_runs(tmp_path: Path) -> None:
    out = tmp_path / "cmp-int"
    proc = subprocess.Popen([sys.executable, "-m", "gcs_tools", "compare", "--runs", "1",
                             "--methods", "improved", "--duration", "400", "--out", str(out)],
                            cwd=REPO, env=ENV, text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    tlog = out / "improved" / "seed0" / "flight.tlog"
    try:
        deadline = time.monotonic() + 120
        while not (tlog.exists() and tlog.stat().st_size > 20_000):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run never started flying"
            time.sleep(0.1)
        assert len(_pids_mentioning(str(out))) >= 6  # compare, run, fdm, 3 agents
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert not _pids_mentioning(str(out)), "runs left behind"
    md = (out / "table.md").read_text()
    assert "**Interrupted**" in md and "| improved | 0 | 0/0 | n/a |" in md


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1.96**2 / (10 + 1.96**2))  # 0.2775
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.2775, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


def test_wilson_interval_contains_p_and_narrows_with_n() -> None:
    widths = []
    for n in (10, 100, 1000):
        lo, hi = wilson_interval(n // 5, n)
        assert lo < 0.2 < hi
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2]


def test_perturbed_is_seeded_and_moves_starts_by_sigma() -> None:
    base = load_scenario("swarm_50")
    a = perturbed(base, 3, 0.5, collision_distance_m())
    b = perturbed(base, 3, 0.5, collision_distance_m())
    c = perturbed(base, 4, 0.5, collision_distance_m())
    assert np.array_equal(a.start_positions_m(), b.start_positions_m())
    assert not np.allclose(a.start_positions_m(), c.start_positions_m())
    offsets = a.start_positions_m() - base.start_positions_m()
    assert offsets.shape == (50, 3)
    assert abs(offsets.mean()) < 0.15  # 150 N(0, 0.5) samples: mean within 3.7 sigma/sqrt(n)
    assert 0.4 < offsets.std(ddof=1) < 0.6
    assert a.seed == 3 and c.seed == 4
    # nothing but the starts and the seed changes
    strip = {"drones", "seed"}
    assert a.model_dump(exclude=strip) == base.model_dump(exclude=strip)
    assert [d.id for d in a.drones] == [d.id for d in base.drones]


def test_perturbed_never_starts_in_a_collision() -> None:
    """The paper's 2-3 pair starts 1.98 m apart: sigma 0.3 m alone would put some seeds
    inside the 1.5 m collision distance (seed 8 at 1.34 m); those draws are redrawn."""
    base = load_scenario("paper_three_drones")
    gaps = []
    for seed in range(40):
        p = perturbed(base, seed, 0.3, collision_distance_m()).start_positions_m()
        gaps.append(min(np.linalg.norm(p[i] - p[j]) for i, j in ((0, 1), (0, 2), (1, 2))))
    assert min(gaps) >= 1.5
    assert min(gaps) < 1.98  # still perturbed: some pairs start closer than the article's
    with pytest.raises(ValueError, match="keeps every pair"):
        perturbed(base, 0, 0.3, min_separation_m=50.0, max_draws=5)


def test_perturbed_sigma_zero_keeps_starts() -> None:
    base = load_scenario("paper_three_drones")
    same = perturbed(base, 9, 0.0, collision_distance_m())
    assert np.array_equal(same.start_positions_m(), base.start_positions_m())
    assert same.seed == 9


def _report(seed: int, conv: float | None, collisions: int, sep: float,
            recoveries: tuple[float | None, ...] = (), within: bool | None = True,
            ) -> dict[str, Any]:
    done = [r for r in recoveries if r is not None]
    stuck = len(recoveries) - len(done)
    return {"seed": seed, "convergence_time_s": conv, "collisions": collisions,
            "min_separation_m": sep, "control_effort": {"1": 1.0, "2": 3.0},
            "propulsive_energy_j": {"1": 100.0, "2": 120.0},
            "messages_per_s_per_agent": {"1": 60.0, "2": 62.0},
            "leader_deviation_m": 0.1 * (seed + 1), "follower_deviation_m": {"2": 1.0},
            "obstacle_clearance_m": 2.0 - 2.0 * seed,
            "formation_error_rms_m": 0.1 * (seed + 1), "formation_error_max_m": 1.0 + seed,
            "time_out_of_formation_s": 2.0 * seed,
            "formation_within_limits_after_10s": within,
            "worst_recovery_s": max(done) if done and not stuck else None,
            "unrecovered_manoeuvres": stuck,
            "manoeuvres": [{"recovery_s": r} for r in recoveries]}


def test_render_table_statistics() -> None:
    header = CompareHeader("demo", ("improved", "traditional"), 3, 0, 0.3, 20.0)
    rows = {
        "improved": MethodRow("improved", [_report(0, 10.0, 0, 3.0), _report(1, 14.0, 0, 2.0),
                                           _report(2, None, 0, 2.5)]),
        "traditional": MethodRow("traditional", [_report(0, 12.0, 2, 1.0)], failed_seeds=[1, 2]),
    }
    md = render_table(rows, header)
    assert "Scenario `demo`; methods improved, traditional; 3 runs per method, seeds 0..2" in md
    t = table_rows(md)
    imp, trad = t["improved"], t["traditional"]
    assert imp["converged"] == "2/3"
    assert imp["convergence time (s)"] == f"12.0 ± {math.sqrt(8):.1f}"  # over converged runs
    assert imp["control effort ∫‖u‖²dt / drone (s)"] == "2.00 ± 0.00"
    assert imp["leader deviation (m)"] == "0.200 ± 0.100"  # 0.1, 0.2, 0.3
    assert imp["follower deviation (m)"] == "1.000 ± 0.000"
    assert imp["obstacle clearance (m)"] == "0.00 ± 2.00"  # 2, 0, -2
    assert imp["runs inside an obstacle"] == "1/3"
    assert imp["min separation (m)"] == "2.500 ± 0.500"
    assert imp["worst min separation (m)"] == "2.000"
    assert imp["collision rate [95 % CI]"] == "0 % [0, 56] %"
    assert imp["avoidance CPU / agent / tick (µs)"] == "n/a"  # no agent summaries
    assert trad["runs"] == "1 (2 failed)"
    assert trad["convergence time (s)"] == "12.0 (n=1)"
    assert trad["collision rate [95 % CI]"] == "100 % [21, 100] %"
    assert "traditional seed 1, traditional seed 2" in md


def test_compare_flies_the_radio_it_is_given(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """--loss / --latency-ms reach every run's scenario, and the table says so."""
    import argparse

    from gcs_tools import compare as compare_mod

    seen: list[Any] = []

    def fake(scenario: Any, methods: Any, runs: int, seed: int, out_dir: Path,
             **_: Any) -> compare_mod.CompareResult:
        seen.append(scenario)
        header = CompareHeader(scenario.name, tuple(methods), runs, seed, 0.3, 1.0,
                               scenario.radio.loss, scenario.radio.latency_ms)
        return compare_mod.CompareResult(header, {}, render_table({}, header))

    monkeypatch.setattr(compare_mod, "compare", fake)
    parser = argparse.ArgumentParser()
    compare_mod.configure(parser)
    args = parser.parse_args(["--loss", "0.3", "--latency-ms", "200", "--out", str(tmp_path)])
    assert compare_mod.run(args) == 0
    assert (seen[0].radio.loss, seen[0].radio.latency_ms) == (0.3, 200.0)
    assert "radio loss 0.3, latency 200 ms" in render_table({}, CompareHeader(
        "demo", ("improved",), 1, 0, 0.3, 1.0, seen[0].radio.loss, seen[0].radio.latency_ms))
    with pytest.raises(SystemExit):
        parser.parse_args(["--loss", "1.5"])


def test_render_formation_table() -> None:
    header = CompareHeader("demo", ("improved", "traditional", "old"), 3, 0, 0.3, 20.0)
    old = _report(0, 10.0, 0, 3.0)
    for key in ("formation_error_rms_m", "formation_error_max_m", "time_out_of_formation_s",
                "formation_within_limits_after_10s", "worst_recovery_s",
                "unrecovered_manoeuvres", "manoeuvres"):
        del old[key]  # a runs.json from before these metrics
    rows = {
        "improved": MethodRow("improved", [
            _report(0, 10.0, 0, 3.0, recoveries=(4.0, 6.0)),
            _report(1, 14.0, 0, 2.0, recoveries=(8.0,)),
            _report(2, None, 0, 2.5, recoveries=(3.0, None), within=False)]),
        "traditional": MethodRow("traditional", [_report(0, 12.0, 2, 1.0, within=None)]),
        "old": MethodRow("old", [old]),
    }
    t = table_rows(render_table(rows, header), 1)
    imp, trad = t["improved"], t["traditional"]
    assert imp["formation error RMS (m)"] == "0.200 ± 0.100"  # 0.1, 0.2, 0.3
    assert imp["formation error max (m)"] == "2.000 ± 1.000"
    assert imp["time out of formation (s)"] == "2.0 ± 2.0"  # 0, 2, 4
    assert imp["manoeuvres / run"] == f"1.7 ± {np.std([2, 1, 2], ddof=1):.1f}"
    # worst recovery per run: 6 and 8; the third run never recovered from one manoeuvre
    assert imp["worst recovery (s)"] == f"7.0 ± {math.sqrt(2):.1f}"
    assert imp["runs not recovered"] == "1/3"
    assert imp["within [r_min, r_max] [95 % CI]"] == "67 % [21, 94] %"
    assert trad["manoeuvres / run"] == "0.0 (n=1)"
    assert trad["worst recovery (s)"] == "n/a" and trad["runs not recovered"] == "n/a"
    assert trad["within [r_min, r_max] [95 % CI]"] == "n/a"  # no r_max known
    assert set(t["old"].values()) <= {"old", "1", "n/a"}


def test_render_table_agent_cpu_and_cbf_infeasible_columns() -> None:
    """From the agents' exit summaries compare keeps in each report (agent.summary)."""
    header = CompareHeader("demo", ("cbf",), 2, 0, 0.3, 20.0)
    reps = []
    for seed, (cpu, infeasible) in enumerate([((100.0, 300.0), (0.0, 3.0)),
                                              ((200.0, 400.0), (1.0, 0.0))]):
        rep = _report(seed, 10.0, 0, 3.0)
        rep["agents"] = [{"sysid": k + 1, "avoidance_cpu_us_per_tick": c,
                          "cbf_infeasible_ticks": n}
                         for k, (c, n) in enumerate(zip(cpu, infeasible, strict=True))]
        reps.append(rep)
    row = table_rows(render_table({"cbf": MethodRow("cbf", reps)}, header))["cbf"]
    assert row["avoidance CPU / agent / tick (µs)"] == f"250 ± {math.sqrt(5000):.0f}"  # 200, 300
    assert row["CBF infeasible periods / run"] == f"2.0 ± {math.sqrt(2):.1f}"  # 3, 1 summed
