"""`fsitl run` end to end as a user runs it: separate processes over loopback UDP, lockstep.

Outputs and summary of a short flight, the default output directory, Ctrl-C (exit 130, no
process left behind, readable tlog) and bad flag values.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs_tools.cli import main
from gcs_tools.tlog import FlightLog
from scenarios import load_scenario

REPO = Path(__file__).resolve().parents[2]
ENV = os.environ | {"PYTHONPATH": os.pathsep.join(
    p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}
PNG = b"\x89PNG\r\n\x1a\n"

# Issue 5: report.json has exactly these keys, in this order.
REPORT_KEYS = ["scenario", "method", "seed", "gains", "guidance", "duration_s",
               "convergence_time_s",
               "formation_error_rms_m", "formation_error_max_m", "time_out_of_formation_s",
               "min_formation_pair_after_10s_m", "max_formation_pair_after_10s_m",
               "formation_within_limits_after_10s", "worst_recovery_s",
               "unrecovered_manoeuvres", "min_separation_m", "time_below_rmin_s",
               "collisions", "control_effort", "propulsive_energy_j", "leader_deviation_m",
               "follower_deviation_m", "obstacle_clearance_m", "messages_per_s_per_agent",
               "manoeuvres"]


def fsitl(*args: str, cwd: Path = REPO, timeout_s: float = 180.0
          ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gcs_tools", *args], capture_output=True,
                          text=True, cwd=cwd, env=ENV, timeout=timeout_s, check=False)


def pids_mentioning(text: str) -> set[int]:
    """Processes whose command line contains ``text`` (the run's unique out dir)."""
    found: set[int] = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue  # exited while we looked
        if text in cmd and state != "Z":
            found.add(int(d.name))
    return found


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("run") / "paper5"
    proc = fsitl("run", "--duration", "5", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    return out, proc.stdout


@pytest.mark.closedloop
def test_run_writes_tlog_report_and_plots(short_run: tuple[Path, str]) -> None:
    out, _stdout = short_run
    flight = FlightLog.load(out / "flight.tlog", load_scenario("paper_three_drones").home)
    assert sorted(flight.vehicles) == [1, 2, 3]
    report = json.loads((out / "report.json").read_text())
    assert list(report) == REPORT_KEYS
    assert report["scenario"] == "paper_three_drones" and report["method"] == "improved"
    assert 4.5 <= report["duration_s"] <= 5.0
    assert set(report["control_effort"]) == {"1", "2", "3"}
    assert report["collisions"] == 0
    assert report["obstacle_clearance_m"] is None  # no obstacles in this scenario
    md = (out / "report.md").read_text()
    assert md.startswith("# Flight report: paper_three_drones") and "Method **improved**" in md
    for name in ("trajectories", "pair_distances", "tracking"):
        data = (out / f"{name}.png").read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, name
    assert load_scenario(str(out / "scenario.yaml")).name == "paper_three_drones"


@pytest.mark.closedloop
def test_run_prints_summary(short_run: tuple[Path, str]) -> None:
    out, stdout = short_run
    report = json.loads((out / "report.json").read_text())
    m = re.search(r"minimum separation (\d+\.\d+) m", stdout)
    assert m, stdout
    assert float(m.group(1)) == pytest.approx(report["min_separation_m"], abs=1e-3)
    assert re.search(r"collisions .*: 0$", stdout, re.MULTILINE), stdout
    finals = re.search(r"final pair distances: (.*)$", stdout, re.MULTILINE)
    assert finals, stdout
    pairs = dict(re.findall(r"(\d-\d) (\d+\.\d+) m", finals.group(1)))
    assert set(pairs) == {"1-2", "1-3", "2-3"}
    assert all(1.0 < float(d) < 10.0 for d in pairs.values()), pairs


@pytest.mark.closedloop
def test_report_picks_up_the_runs_scenario(short_run: tuple[Path, str]) -> None:
    """`fsitl report` without --scenario uses the scenario.yaml beside the tlog, and says so."""
    out, _ = short_run
    proc = fsitl("report", str(out / "flight.tlog"), "--json")
    assert proc.returncode == 0, proc.stderr
    assert f"using scenario {out / 'scenario.yaml'}" in proc.stderr
    report = json.loads(proc.stdout)
    saved = json.loads((out / "report.json").read_text())
    assert report["scenario"] == "paper_three_drones"
    # same scenario -> same metrics as the run's own report (method is not in the scenario)
    for key in ("min_separation_m", "collisions", "leader_deviation_m", "control_effort"):
        assert report[key] == saved[key], key


@pytest.mark.closedloop
def test_default_out_dir_is_runs_scenario_utc(tmp_path: Path) -> None:
    before = time.gmtime(time.time() - 1)
    proc = fsitl("run", "--duration", "1", "--no-report", cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    dirs = list((tmp_path / "runs").iterdir())
    assert len(dirs) == 1
    m = re.fullmatch(r"paper_three_drones-(\d{8}T\d{6}Z)", dirs[0].name)
    assert m, dirs[0].name
    stamp = time.strptime(m.group(1), "%Y%m%dT%H%M%SZ")
    assert time.mktime(stamp) >= time.mktime(before)
    assert (dirs[0] / "flight.tlog").stat().st_size > 0
    assert not (dirs[0] / "report.json").exists()  # --no-report


@pytest.mark.closedloop
def test_sigint_stops_everything_promptly(tmp_path: Path) -> None:
    out = tmp_path / "interrupted"
    tlog = out / "flight.tlog"
    proc = subprocess.Popen([sys.executable, "-m", "gcs_tools", "run", "--duration", "400",
                             "--out", str(out), "--no-report"], cwd=REPO, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (tlog.exists() and tlog.stat().st_size > 20_000):  # flying: tlog grows
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the tlog never grew"
            time.sleep(0.1)
        pids = pids_mentioning(str(out))
        assert proc.pid in pids and len(pids) >= 5  # run, fdm, 3 agents
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        stdout, stderr = proc.communicate(timeout=30)
        stopped_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stdout + stderr
    assert stopped_s < 15.0
    assert "Traceback" not in stderr
    assert not pids_mentioning(str(out)), "processes left behind"
    flight = FlightLog.load(tlog, load_scenario("paper_three_drones").home)
    assert sorted(flight.vehicles) == [1, 2, 3]
    assert "minimum separation" in stdout  # the summary of what was flown


@pytest.mark.parametrize(("args", "words"), [
    (["--loss", "1"], ["--loss", "[0, 1)"]),
    (["--loss", "lots"], ["--loss", "lots"]),
    (["--speedup", "0"], ["--speedup", "> 0"]),
    (["--speedup", "-3"], ["--speedup"]),
    (["--duration", "nan"], ["--duration"]),
    (["--latency-ms", "-5"], ["--latency-ms"]),
    (["--method", "magic"], ["--method", "magic"]),
    (["--lockstep", "--realtime"], ["not allowed with"]),
])
def test_bad_flag_values_exit_2(args: list[str], words: list[str], tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    # in-process (argparse rejects them before anything starts); an exception fails the test
    with pytest.raises(SystemExit) as exc:
        main(["run", *args, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)
    assert not (tmp_path / "x").exists()


def test_bad_out_dir_exits_2(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    proc = fsitl("run", "--duration", "1", "--out", str(blocker / "sub"), timeout_s=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "--out" in proc.stderr and str(blocker) in proc.stderr
    assert "Traceback" not in proc.stderr


def test_report_scenario_beside_tlog_unit(known_tlog: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Fast version on a synthetic flight: used when present, overridden by --scenario, and a
    broken one is an exit-2 error that names it."""
    import yaml
    from conftest import scenario_dict

    run_dir = tmp_path / "flown"
    run_dir.mkdir()
    tlog = run_dir / "flight.tlog"
    tlog.write_bytes(known_tlog.read_bytes())
    assert main(["report", str(tlog), "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["scenario"] == "unknown" and "using scenario" not in out.err

    (run_dir / "scenario.yaml").write_text(yaml.safe_dump(scenario_dict()))
    assert main(["report", str(tlog), "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["scenario"] == "synthetic_three"
    assert f"using scenario {run_dir / 'scenario.yaml'}" in out.err

    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(scenario_dict() | {"name": "explicit"}))
    assert main(["report", str(tlog), "--scenario", str(other), "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["scenario"] == "explicit" and "using scenario" not in out.err

    (run_dir / "scenario.yaml").write_text("name: [broken\n")
    assert main(["report", str(tlog)]) == 2
    err = capsys.readouterr().err
    assert str(run_dir / "scenario.yaml") in err and "YAML syntax error" in err
