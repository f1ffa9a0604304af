"""Fixtures: a tiny three-drone scenario and a synthetic flight with known answers."""

from __future__ import annotations

from pathlib import Path

import pytest
from gcs_synth import SynthHome, SynthState, write_synthetic_tlog

from scenarios import Scenario, parse_scenario

HOME = SynthHome()
N_TICKS = 201  # t = 0 .. 20 s at 10 Hz


def scenario_dict(obstacles: bool = True) -> dict[str, object]:
    d: dict[str, object] = {
        "name": "synthetic_three",
        "duration_s": 20.0,
        "home": {"lat_deg": HOME.lat_deg, "lon_deg": HOME.lon_deg, "alt_m": HOME.alt_m},
        "drones": [
            {"id": 1, "role": "leader", "start": {"x_m": 0.0, "y_m": 1.0, "alt_m": 100.0}},
            {"id": 2, "role": "follower", "start": {"x_m": 0.0, "y_m": 2.6, "alt_m": 100.0}},
            {"id": 3, "role": "follower", "start": {"x_m": 0.0, "y_m": -3.0, "alt_m": 100.0}},
        ],
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 100.0},
                  {"x_m": 1000.0, "y_m": 0.0, "alt_m": 100.0}],
        "formation": {"slots": {
            1: {"x_m": 0.0, "y_m": 0.0, "alt_m": 0.0},
            2: {"x_m": 0.0, "y_m": 4.0, "alt_m": 0.0},
            3: {"x_m": 0.0, "y_m": -4.0, "alt_m": 0.0},
        }},
    }
    if obstacles:
        d["obstacles"] = [{"id": "tower", "center": {"x_m": 200.0, "y_m": 20.0, "alt_m": 100.0},
                           "radius_m": 5.0}]
    return d


def known_y_m(sysid: int, k: int) -> float:
    """Leader 1 m east of its route; drone 2 spreads from 1.6 m to 4 m off the leader at
    0.75 m/s; drone 3 sits 4 m west except two 1 s dips to 1 m (collisions)."""
    t = k / 10
    if sysid == 1:
        return 1.0
    if sysid == 2:
        return 1.0 + min(1.6 + 0.75 * t, 4.0)
    dip = 50 <= k < 60 or 80 <= k < 90
    return 1.0 - (1.0 if dip else 4.0)


def known_state(sysid: int, k: int) -> SynthState:
    return SynthState(x_m=1.8 * k, y_m=known_y_m(sysid, k), alt_m=100.0)


@pytest.fixture
def scenario() -> Scenario:
    return parse_scenario(scenario_dict())


@pytest.fixture
def scenario_file(tmp_path: Path) -> Path:
    import yaml

    p = tmp_path / "synthetic.yaml"
    p.write_text(yaml.safe_dump(scenario_dict()))
    return p


@pytest.fixture
def known_tlog(tmp_path: Path) -> Path:
    p = tmp_path / "known.tlog"
    write_synthetic_tlog(p, HOME, [1, 2, 3], N_TICKS, known_state)
    return p
