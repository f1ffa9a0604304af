"""The batch engine in process: ids beyond MAVLink's 255, and its recording of them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gcs_tools.run import RunConfig, fly
from gcs_tools.tlog import FlightLog
from scenarios import load_scenario
from scenarios.loader import parse_scenario
from scenarios.variants import effective_scenario

RENUMBER = {1: 1, 2: 1000, 3: 70000}  # monotone: the radio's edge order is unchanged


def _renumbered() -> object:
    data = load_scenario("paper_three_drones").model_dump(mode="json", exclude_none=True)
    for d in data["drones"]:
        d["id"] = RENUMBER[d["id"]]
    data["topology"]["edges"] = [[RENUMBER[i], RENUMBER[j]] for i, j in data["topology"]["edges"]]
    return data


def test_ids_beyond_255_fly_as_their_mavlink_numbered_twin(tmp_path: Path) -> None:
    paper = effective_scenario(load_scenario("paper_three_drones"), duration_s=6.0)
    big = effective_scenario(parse_scenario(_renumbered(), "renumbered"), duration_s=6.0)
    small = fly(RunConfig(scenario=paper, out_dir=tmp_path / "small", engine="batch"))
    large = fly(RunConfig(scenario=big, out_dir=tmp_path / "large", engine="batch"))
    assert small.ok and large.ok
    assert small.tlog.name == "flight.tlog" and large.tlog.name == "flight.npz"
    a = FlightLog.load(small.tlog, paper.home)
    b = FlightLog.load(large.tlog, big.home)
    assert b.sysids == [1, 1000, 70000]
    for s, s_big in RENUMBER.items():
        pa, pb = a.vehicles[s].position, b.vehicles[s_big].position
        assert len(pa.time_s) >= 55  # 10 Hz for 6 s
        np.testing.assert_array_equal(pa.time_s, pb.time_s)
        np.testing.assert_array_equal(pa.lat_deg, pb.lat_deg)
        np.testing.assert_array_equal(pa.lon_deg, pb.lon_deg)
        np.testing.assert_array_equal(pa.alt_msl_m, pb.alt_msl_m)
