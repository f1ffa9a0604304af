"""`fsitl airframe-check`'s metrics on synthetic responses, the shipped airframes by name,
and its one-line refusals (no ArduPlane needed here; tests/closedloop/test_airframe_check.py
flies it)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from fdm.airframe import ARDUPLANE_AIRFRAME, DEFAULT_AIRFRAME, airframe_named
from fdm.core import FleetCore
from gcs_tools.airframe_check import (
    SHORT_SEQUENCE,
    Phase,
    fly_fsitl,
    measure,
    setpoint_at,
    step_response,
    table_markdown,
    turn_rate_rps,
)
from scenarios import load_scenario
from scenarios.schema import Vehicle


def test_first_order_step_gives_its_tau_back() -> None:
    t = np.arange(0.0, 10.0, 0.02)
    tau = 0.37
    y = np.where(t < 2.0, 1.0, 1.0 + 4.0 * (1.0 - np.exp(-(t - 2.0) / tau)))
    m = step_response(t, y, 2.0, 10.0)
    assert m.tau_s == pytest.approx(tau, rel=0.01)
    assert m.overshoot == pytest.approx(0.0, abs=1e-6)
    assert (m.y0, m.y_steady) == pytest.approx((1.0, 5.0), abs=1e-6)


def test_second_order_overshoot_is_the_textbook_one() -> None:
    zeta, wn = 0.5, 6.0
    t = np.arange(0.0, 8.0, 0.001)
    wd = wn * math.sqrt(1 - zeta**2)
    s = t - 1.0
    unit = 1 - np.exp(-zeta * wn * s) * (np.cos(wd * s) + zeta / math.sqrt(1 - zeta**2)
                                         * np.sin(wd * s))
    y = np.where(t < 1.0, 0.0, -20.0 * unit)  # a negative step: the same fraction
    m = step_response(t, y, 1.0, 8.0)
    assert m.overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)),
                                        rel=1e-3)


def test_turn_rate_is_the_unwrapped_slope() -> None:
    t = np.arange(0.0, 20.0, 0.04)
    course = np.angle(np.exp(1j * (0.3 * t + 1.0)))  # wrapped to +-pi
    assert turn_rate_rps(t, course) == pytest.approx(0.3)


def test_setpoints_follow_the_phases() -> None:
    seq = (Phase("a", 2.0), Phase("b", 3.0, roll_deg=20.0, throttle=0.8))
    assert setpoint_at(seq, 1.0, 0.4) == (0.0, 0.0, 0.4)
    assert setpoint_at(seq, 2.5, 0.4) == pytest.approx((math.radians(20.0), 0.0, 0.8))
    assert setpoint_at(seq, 99.0, 0.4)[0] == pytest.approx(math.radians(20.0))


def test_fsitl_short_sequence_turns_at_g_tan_phi_over_v() -> None:
    m = measure(fly_fsitl(SHORT_SEQUENCE, "default"), SHORT_SEQUENCE)
    assert m["turn at 40 deg: rate / (g tan(phi)/V)"] == pytest.approx(1.0, abs=0.02)
    assert 0.1 < m["roll 0->20 deg: tau_s"] < 1.0
    fitted = measure(fly_fsitl(SHORT_SEQUENCE, "arduplane"), SHORT_SEQUENCE)
    ratio = fitted["turn at 40 deg: rate / (g tan(phi)/V)"]
    assert ratio == pytest.approx(ARDUPLANE_AIRFRAME.turn_rate_factor, abs=0.02)
    table = table_markdown(fitted, m)
    assert table.count("\n") == len(m) + 2 and "| turn at 40 deg: rate_dps |" in table


def test_airframes_by_name_and_from_a_scenario() -> None:
    assert airframe_named("default") is DEFAULT_AIRFRAME
    assert DEFAULT_AIRFRAME.turn_rate_factor == 1.0
    with pytest.raises(ValueError, match="one of default, arduplane"):
        airframe_named("zagi2")
    sc = load_scenario("paper_turns")
    assert sc.vehicle.airframe == "default"
    fitted = sc.model_copy(update={"vehicle": Vehicle(airframe="arduplane")})
    af = FleetCore(fitted).airframe
    assert af.mass_kg == ARDUPLANE_AIRFRAME.mass_kg
    assert af.roll_limit_rad == ARDUPLANE_AIRFRAME.roll_limit_rad
    with pytest.raises(ValueError):
        Vehicle(airframe="cessna")  # type: ignore[arg-type]


@pytest.mark.parametrize("args, says", [
    (["--ardupilot", "/nonexistent/arduplane"], "not an executable file"),
    (["--ardupilot", sys.executable, "--ardupilot-defaults", "/nonexistent.parm"],
     "no such file"),
])
def test_bad_input_is_one_line_and_exit_2(args: list[str], says: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "gcs_tools", "airframe-check", *args],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and says in proc.stderr and "Traceback" not in proc.stderr
