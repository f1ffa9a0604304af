"""The batch engine's flight is the MAVLink lockstep flight, bit for bit, on every shipped
scenario (and through radio loss + latency, and with attitude setpoints).

Each case flies `fsitl run`'s MAVLink lockstep path (real fdm and agent processes over
loopback UDP) and `--engine batch` for the same scenario and duration, then compares the two
flight.tlog files byte for byte (for the scenarios test_shipped_scenarios flies anyway, the
MAVLink side is that longer flight of the session, tests/flights.py, and the batch tlog must
be its first bytes: a lockstep tlog only grows with the duration): every packet (positions
in GLOBAL_POSITION_INT's integer units, attitude, modes, MISSION_CURRENT, STATUSTEXT) and
every timestamp. Durations are short (the MAVLink side is the slow one): 10 s is 200
control periods, each a byte-for-byte check, through the start-up, the engage and the first
formation moves; swarm_50 flies 4 s, and head_on keeps its 20 s because its pair meets only
after ~10 s.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_tools.run import RunConfig, fly
from gcs_tools.tlog import read_tlog
from scenarios import load_scenario
from scenarios.loader import shipped_scenarios
from scenarios.variants import effective_scenario
from tests.flights import (
    SHIPPED_FLIGHT_S,
    SharedFlights,
    hosted_agents_per_process,
    tlog_prefix_of,
)

# one MAVLink flight per case, at most ~25 s simulated, but a loaded 2-core machine may run
# it at 0.1x real time
pytestmark = [pytest.mark.closedloop, pytest.mark.timeout(1200)]

DURATION_S = {"swarm_50": 4.0, "dense_ten": 8.0, "racetrack_ten": 8.0}
DEFAULT_DURATION_S = 10.0


def _positions(path: Path) -> dict[int, np.ndarray]:
    out: dict[int, list[tuple[int, int, int, int]]] = {}
    for _t, msg in read_tlog(path):
        if msg.get_type() == "GLOBAL_POSITION_INT":
            out.setdefault(msg.get_srcSystem(), []).append(
                (msg.time_boot_ms, msg.lat, msg.lon, msg.alt))
    return {s: np.array(rows) for s, rows in out.items()}


def _both(tmp_path: Path, name: str, duration_s: float, **overrides: object) -> tuple[Path, Path]:
    method = str(overrides.pop("method", "improved"))
    output = str(overrides.pop("output", "velocity"))
    scenario = effective_scenario(load_scenario(name), duration_s=duration_s,
                                  **overrides)  # type: ignore[arg-type]
    tlogs = []
    for engine in ("mavlink", "batch"):
        # agent hosts (one for three drones, two above): byte-identical to one process per
        # agent (README, tests/agent/test_agent_host.py), and fewer interpreters to start
        per_process = hosted_agents_per_process(len(scenario.drone_ids))
        result = fly(RunConfig(scenario=scenario, out_dir=tmp_path / engine, method=method,
                               output=output, engine=engine,
                               agents_per_process=per_process))
        assert result.ok, f"{name} {engine}: {result.failed} {result.reasons}"
        tlogs.append(result.tlog)
    return tlogs[0], tlogs[1]


def _assert_same_flight(mavlink_tlog: Path, batch_tlog: Path) -> None:
    a, b = mavlink_tlog.read_bytes(), batch_tlog.read_bytes()
    assert len(a) > 10_000, "the MAVLink flight logged almost nothing"
    if a != b:  # say where they part: positions first, the 1 cm fallback criterion
        pa, pb = _positions(mavlink_tlog), _positions(batch_tlog)
        assert pa.keys() == pb.keys()
        for s in pa:
            assert pa[s].shape == pb[s].shape, f"sysid {s}: sample counts differ"
            worst_mm = np.abs(pa[s][:, 3] - pb[s][:, 3]).max()
            worst_e7 = np.abs(pa[s][:, 1:3] - pb[s][:, 1:3]).max()
            assert worst_e7 == 0 and worst_mm == 0, f"sysid {s}: positions differ"
        raise AssertionError("positions agree but the tlogs differ elsewhere")


@pytest.mark.parametrize("name", shipped_scenarios())
def test_batch_flight_is_the_mavlink_lockstep_flight(tmp_path: Path, name: str,
                                                    shared_flights: SharedFlights) -> None:
    duration = DURATION_S.get(name, DEFAULT_DURATION_S)
    if name not in SHIPPED_FLIGHT_S:
        _assert_same_flight(*_both(tmp_path, name, duration))
        return
    scenario = effective_scenario(load_scenario(name), duration_s=duration)
    batch = fly(RunConfig(scenario=scenario, out_dir=tmp_path / "batch", engine="batch"))
    assert batch.ok, f"{name} batch: {batch.failed} {batch.reasons}"
    # the whole duration flown, so the prefix compared is not a truncated flight's
    ends_ms = [int(p[-1, 0]) for p in _positions(batch.tlog).values()]
    assert len(ends_ms) == len(scenario.drone_ids)
    assert min(ends_ms) >= (duration - 1.0) * 1000, ends_ms
    mavlink = shared_flights.get(name, SHIPPED_FLIGHT_S[name]).tlog
    _assert_same_flight(tlog_prefix_of(mavlink, batch.tlog, tmp_path / "mavlink-prefix.tlog"),
                        batch.tlog)


def test_same_flight_through_radio_loss_and_latency(tmp_path: Path) -> None:
    # the radio's seeded draws: fdm/radio.py serves both engines
    _assert_same_flight(*_both(tmp_path, "paper_three_drones", DEFAULT_DURATION_S, loss=0.3,
                               latency_ms=200.0, seed=3))


def test_same_flight_with_attitude_setpoints_and_traditional_method(tmp_path: Path) -> None:
    _assert_same_flight(*_both(tmp_path, "paper_obstacle", DEFAULT_DURATION_S, output="attitude",
                               method="traditional"))


@pytest.mark.parametrize("method", ["orca", "cbf"])
def test_same_flight_with_the_peer_avoidance_methods(tmp_path: Path, method: str) -> None:
    # head_on: the pair meets after about 10 s, so both methods act (ORCA's RVO2-3D step, the
    # CBF's QP with its warm start and infeasible periods) well inside the 20 s
    _assert_same_flight(*_both(tmp_path, "head_on", 20.0, method=method))
    # both engines keep the agents' exit summaries in run.json, and the counters agree
    # (the CPU times differ, of course)
    counted = []
    for engine in ("mavlink", "batch"):
        agents = json.loads((tmp_path / engine / "run.json").read_text())["agents"]
        counted.append([{k: v for k, v in a.items() if "cpu" not in k} for a in agents])
    assert [a["sysid"] for a in counted[0]] == [1, 2, 3]
    assert counted[0] == counted[1]
    if method == "cbf":
        assert sum(a["cbf_infeasible_ticks"] for a in counted[0]) > 0  # the fallback flew
