"""The agent against every vehicle profile fsitl's fdm has (`--autopilot`): with `--output
auto` it flies what each accepts (velocity on fsitl / generic, attitude on px4 and ardupilot),
so every vehicle is in GUIDED (a px4 vehicle enters OFFBOARD only with an accepted setpoint)
and the formation flies; an output the vehicle does not fly is refused before any flight."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_tools.tlog import FlightLog
from scenarios import load_scenario
from scenarios.links import MODE_GUIDED

pytestmark = pytest.mark.closedloop
FSITL = [sys.executable, "-m", "gcs_tools"]


@pytest.mark.parametrize("profile", ["px4", "ardupilot", "generic"])
def test_auto_output_flies_each_profile(tmp_path: Path, profile: str) -> None:
    out = tmp_path / profile
    proc = subprocess.run([*FSITL, "run", "--autopilot", profile, "--duration", "25",
                           "--no-report", "--out", str(out)],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    sc = load_scenario("paper_three_drones")
    flight = FlightLog.load(out / "flight.tlog", sc.home)
    for s in sc.drone_ids:
        hb = flight.vehicles[s].heartbeat
        later = hb.time_s >= 2.0
        assert later.sum() > 10 and np.all(hb.mode[later] == MODE_GUIDED), (profile, s)
        assert "waiting: " not in (out / "logs" / f"agent{s}.log").read_text()
    # the article's start converges as on fsitl's default vehicle: no pair beyond r_max
    pos = {s: flight.vehicles[s].position for s in sc.drone_ids}
    end = {s: p.local_m()[-1] for s, p in pos.items()}
    for a, b, _desired in sc.formation_pairs():
        assert 2.0 < float(np.linalg.norm(end[a] - end[b])) < sc.apf.r_max_m, (profile, a, b)


def test_an_output_the_vehicle_does_not_fly_is_refused_before_the_flight(
        tmp_path: Path) -> None:
    proc = subprocess.run([*FSITL, "run", "--autopilot", "px4", "--output", "velocity",
                           "--out", str(tmp_path / "x")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("--output velocity: a px4 vehicle does not fly velocity "
                                   "setpoints; it accepts --output attitude")
    assert not (tmp_path / "x" / "flight.tlog").exists()


@pytest.mark.parametrize("command", [["run", "--autopilot", "ardupilot"],
                                     ["agent", "--id", "1", "--lockstep"]])
def test_guided_slew_is_refused_in_lockstep(tmp_path: Path, command: list[str]) -> None:
    """Its commands hold until changed: no tick would be answered, the fleet would wait."""
    proc = subprocess.run([*FSITL, *command, "--output", "guided-slew"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("--output guided-slew answers no lockstep tick")


def test_ardupilot_fleet_refuses_what_only_fsitls_vehicles_do(tmp_path: Path) -> None:
    """Link faults, GCS forwarding, signing... are fsitl's fdm's: with ArduPlane instances
    they are refused by name, not silently dropped."""
    proc = subprocess.run([*FSITL, "run", "--vehicles", "ardupilot", "--ardupilot",
                           str(tmp_path / "none"), "--link-loss", "0.1", "--gcs",
                           "127.0.0.1:14550"], capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("--vehicles ardupilot: --link-*, --gcs apply to fsitl's "
                                   "own vehicles only")
