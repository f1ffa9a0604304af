"""ORCA and the CBF filter flown closed loop on ``head_on`` (fdm + agents over UDP, lockstep).

Drones 1 and 2 fly straight at each other at about 40 m/s closing and hear each other; the
improved APF alone collides there (0.887 m, `python -m gcs_tools run head_on`). Measured
(lockstep, deterministic; `python -m gcs_tools run head_on --method M`): ORCA passes at
2.000 m (its combined radius, r_min), the CBF at 12.8 m.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_tools.metrics import fleet_track, pair_distances
from gcs_tools.run import RunConfig, fly
from gcs_tools.tlog import FlightLog
from scenarios import load_scenario

pytestmark = pytest.mark.closedloop


def _fly(tmp_path: Path, method: str) -> tuple[np.ndarray, np.ndarray, dict[str, object]]:
    """Distances (T, 3) of pairs 1-2, 1-3, 2-3, their times, and run.json."""
    scenario = load_scenario("head_on")
    result = fly(RunConfig(scenario=scenario, out_dir=tmp_path / method, method=method))
    assert result.ok, f"processes failed: {result.failed} {result.returncodes}"
    track = fleet_track(FlightLog.load(result.tlog, scenario.home), scenario.leader_id)
    assert track.sysids == (1, 2, 3)
    assert track.time_s[-1] >= scenario.duration_s - 1.0
    d = pair_distances(track.positions_m, [0, 0, 1], [1, 2, 2])
    return d, track.time_s, json.loads((result.out_dir / "run.json").read_text())


def test_orca_keeps_the_head_on_pair_apart(tmp_path: Path) -> None:
    d, t, run = _fly(tmp_path, "orca")
    assert d[0, 0] > 390.0  # they did start 400 m apart, and did meet:
    assert d[-1, 0] > 100.0 and float(np.min(d[:, 0])) < 50.0
    assert float(np.min(d[:, 0])) >= 1.9, (float(np.min(d[:, 0])), t[np.argmin(d[:, 0])])
    agents = run["agents"]
    assert isinstance(agents, list) and [a["sysid"] for a in agents] == [1, 2, 3]
    assert all(a["method"] == "orca" and a["ticks"] >= 590 for a in agents)


def test_cbf_barrier_holds_along_the_head_on_flight(tmp_path: Path) -> None:
    d, _, run = _fly(tmp_path, "cbf")
    r_min = load_scenario("head_on").apf.r_min_m  # the CBF's safe distance d_s for pairs
    h = d[:, [0, 2]] ** 2 - r_min**2  # the pairs whose barriers are enforced (1-2 and 2-3)
    assert float(np.min(d[:, 0])) < 50.0  # they met
    assert float(h.min()) >= 0.0, float(h.min())
    agents = run["agents"]
    assert isinstance(agents, list) and len(agents) == 3
    for a in agents:
        assert a["cbf_ticks"] == a["ticks"] >= 590
        # infeasible periods are counted and the flight went on: the count is reported
        assert 0 <= a["cbf_infeasible_ticks"] <= a["ticks"]
        assert a["avoidance_cpu_us_per_tick"] > 0.0
