"""The agents against a real autopilot: ArduPlane 4.6 SITL (../shared/ardupilot), not fsitl.

`fsitl run --vehicles ardupilot` starts one ArduPlane per drone at the scenario's starts,
takes them off, hands them over in GUIDED and lets the agents fly (gcs_tools/ardupilot.py).
These tests read what ArduPlane itself reports on its ground-station link (the tlog), and
what the agents said. They skip, saying why, where the binary is absent.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_tools.ports import free_udp_port
from gcs_tools.tlog import FlightLog
from scenarios import load_scenario
from scenarios.links import MODE_GUIDED

ROOT = Path(__file__).resolve().parents[2]
CANDIDATES = [Path(p) for p in (os.environ.get("FSITL_ARDUPILOT_DIR"),) if p] + [
    ROOT.parent / "shared" / "ardupilot", Path("/work/shared/ardupilot")]
AP_DIR = next((d for d in CANDIDATES if (d / "arduplane").is_file()), None)

pytestmark = [
    pytest.mark.closedloop, pytest.mark.ardupilot,
    pytest.mark.skipif(AP_DIR is None, reason="no ArduPlane SITL binary: looked for "
                       + ", ".join(str(d / "arduplane") for d in CANDIDATES)),
]


def _fly(tmp_path: Path, scenario: str, duration_s: float, *extra: str) -> Path:
    assert AP_DIR is not None
    out = tmp_path / scenario
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_tools", "run", scenario, "--vehicles", "ardupilot",
         "--ardupilot", str(AP_DIR / "arduplane"), "--ardupilot-defaults",
         str(AP_DIR / "plane.parm"), "--duration", f"{duration_s:g}", "--out", str(out),
         *extra], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


# after the hand-over the formation assembles from the take-off (~35 s, README): from then on
# each pair within these bounds (measured alone at speedup 4: attitude 3.3-6.4 m through
# two 90 deg turns; guided-slew 1.2-17 m, ArduPlane's own loops, slewed, lag the turn and
# came to 1.24 m once beside another test's flight). Speedup 2: the suite's other worker
# flies beside these, and agents short of CPU fall behind their vehicles' clocks.
SETTLED_AFTER_S = 40.0
BOUNDS_M = {"attitude": (2.0, 10.0), "guided-slew": (0.75, 30.0)}
SPEEDUP = "2"


@pytest.mark.parametrize("output", ["attitude", "guided-slew"])
def test_agents_fly_three_arduplanes_through_the_hand_over(tmp_path: Path, output: str) -> None:
    out = _fly(tmp_path, "paper_turns", 75, "--output", output, "--speedup", SPEEDUP)
    sc = load_scenario("paper_turns")
    flight = FlightLog.load(out / "flight.tlog", sc.home)
    assert flight.sysids == [1, 2, 3]
    for s in (1, 2, 3):
        log = (out / "logs" / f"agent{s}.log").read_text()
        summary = [line for line in log.splitlines() if line.startswith("agent-summary")]
        assert summary and '"ticks": 0,' not in summary[-1], log
        # the tlog starts at the hand-over: ArduPlane in GUIDED and armed throughout
        hb = flight.vehicles[s].heartbeat
        assert hb.mode.size > 10 and np.all(hb.mode == MODE_GUIDED) and np.all(hb.armed)
    # the formation holds together about the leader once assembled (the tlog's times are
    # one fleet clock: gcs_tools/ardupilot.py)
    tracks = {s: flight.vehicles[s].position for s in (1, 2, 3)}
    t0 = max(tr.time_s[0] for tr in tracks.values()) + SETTLED_AFTER_S
    grid = np.arange(t0, min(tr.time_s[-1] for tr in tracks.values()), 0.1)
    assert grid.size > 50
    pos = {s: np.column_stack([np.interp(grid, tr.time_s, c) for c in tr.local_m().T])
           for s, tr in tracks.items()}
    lo, hi = BOUNDS_M[output]
    for a, b in ((1, 2), (1, 3), (2, 3)):
        d = np.linalg.norm(pos[a] - pos[b], axis=1)
        assert lo < d.min() and d.max() < hi, (a, b, d.min(), d.max())


def test_velocity_output_is_refused_by_arduplane_in_one_line(tmp_path: Path) -> None:
    """A real ArduPlane ignores velocity-only setpoints: the agent says so and exits 2."""
    assert AP_DIR is not None
    port = free_udp_port()
    agent = subprocess.Popen(
        [sys.executable, "-m", "agent", "paper_three_drones", "--id", "1", "--port", str(port),
         "--output", "velocity"], stderr=subprocess.PIPE, text=True)
    work = tmp_path / "ap"
    work.mkdir()
    plane = subprocess.Popen(
        [str(AP_DIR / "arduplane"), "-S", "--model", "plane", "--speedup", "2", "-w",
         "--defaults", str(AP_DIR / "plane.parm"), "--home", "30,120,0,45", "--sysid", "1",
         "-I", "0", "--serial0", f"udpclient:127.0.0.1:{port}", "--serial1", "none",
         "--serial2", "none", "--rc-in-port", str(free_udp_port())],
        cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _, err = agent.communicate(timeout=60)
    finally:
        plane.terminate()
        plane.wait(10)
        if agent.poll() is None:
            agent.kill()
    assert agent.returncode == 2, err
    lines = [line for line in err.splitlines() if "--output velocity" in line]
    assert lines == ["agent 1: --output velocity: a ardupilot vehicle does not fly velocity "
                     "setpoints; it accepts --output attitude or guided-slew"], err
    assert "Traceback" not in err
