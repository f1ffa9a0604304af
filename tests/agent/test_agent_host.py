"""Several agents in one process against a real lockstep fdm, over loopback UDP on free ports.

A host must fly exactly like one process per agent (the GCS tlog is byte-identical), and its
agents must leave cleanly, saying so, when the fdm is gone.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.process import Agent, AgentConfig
from gcs_tools.ports import free_udp_block
from gcs_tools.run import RunConfig, RunResult, fly
from gcs_tools.tlog import FlightLog
from scenarios import load_scenario
from scenarios.variants import effective_scenario
from tests.flights import SHIPPED_FLIGHT_S, SharedFlights

pytestmark = pytest.mark.closedloop

REPO_ROOT = Path(__file__).resolve().parents[2]
SHORT_FLIGHT_S = 10.0


def _check_hosts(result: RunResult, agents_per_process: int) -> None:
    assert result.ok, (result.failed, result.returncodes)
    expected = ({"agent1": [1], "agent2": [2], "agent3": [3]} if agents_per_process == 1
                else {"agents1-3": [1, 2, 3]})
    assert result.hosts == expected
    assert set(result.returncodes) == {*expected, "fdm"}


def test_one_host_flies_like_three_processes(tmp_path: Path,
                                             shared_flights: SharedFlights) -> None:
    scenario = effective_scenario(load_scenario("paper_three_drones"), duration_s=SHORT_FLIGHT_S)
    result = fly(RunConfig(scenario=scenario, out_dir=tmp_path / "k1", agents_per_process=1))
    _check_hosts(result, 1)
    separate = result.tlog.read_bytes()
    # one host: the session's longer lockstep flight (tests/flights.py flies its agents in
    # one host), whose first bytes are this 10 s flight's
    longer = shared_flights.get("paper_three_drones", SHIPPED_FLIGHT_S["paper_three_drones"])
    _check_hosts(longer, 3)
    hosted = longer.tlog.read_bytes()[:len(separate)]
    # 10 s of telemetry from 3 vehicles: far more than a stalled lockstep would record, and
    # the whole 10 s (the prefix compared is not a stalled flight's)
    assert len(separate) > 50_000
    flown = FlightLog.load(result.tlog, scenario.home)
    assert min(v.position.time_s[-1] for v in flown.vehicles.values()) >= SHORT_FLIGHT_S - 0.2
    assert hosted == separate


def _wait_bound(ports: list[int], proc: subprocess.Popen[str], timeout_s: float = 30.0) -> None:
    """Until every port is taken by the agent process (we can no longer bind it)."""
    deadline = time.monotonic() + timeout_s
    pending = set(ports)
    while pending:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"agents not listening on {sorted(pending)}"
        for port in list(pending):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    pending.discard(port)
        time.sleep(0.05)


@pytest.mark.parametrize("hosted", [True, False], ids=["one-host", "three-processes"])
def test_agents_exit_1_when_the_vehicle_heartbeat_is_lost(tmp_path: Path,
                                                          hosted: bool) -> None:
    base = free_udp_block(3)
    common = ["paper_three_drones", "--lockstep", "--base-port", str(base),
              "--heartbeat-timeout", "3"]
    cmds = ([["--ids", "1-3"]] if hosted else [["--id", str(s)] for s in (1, 2, 3)])
    agents = [subprocess.Popen([sys.executable, "-m", "agent", *common, *which], cwd=REPO_ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
              for which in cmds]
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    try:
        for k, proc in enumerate(agents):
            _wait_bound([base + s - 1 for s in ((1, 2, 3) if hosted else (k + 1,))], proc)
        fdm = subprocess.run(
            [sys.executable, "-m", "fdm", "paper_three_drones", "--lockstep", "--duration", "2",
             "--gcs", f"127.0.0.1:{gcs.getsockname()[1]}", "--agent-base-port", str(base),
             "--lockstep-timeout", "20"],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
        fdm_gone = time.monotonic()
        # every tick was answered, so the fdm flew its 2 s and ended normally
        assert fdm.returncode == 0, fdm.stdout + fdm.stderr
        outputs = [proc.communicate(timeout=30) for proc in agents]
        left_after_s = time.monotonic() - fdm_gone
    finally:
        gcs.close()
        for proc in agents:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    # a lost vehicle is a failure: non-zero, so a supervisor sees it (issue 11)
    assert [proc.returncode for proc in agents] == [1] * len(agents)
    stderr = "".join(err for _out, err in outputs)
    for s in (1, 2, 3):
        assert f"agent {s}: vehicle heartbeat lost for 3 s, exiting" in stderr
    assert "Traceback" not in stderr
    # the watchdog waited the 3 s it was given, not much more
    assert 2.5 <= left_after_s < 15.0


def test_a_host_busy_past_the_timeout_has_not_lost_its_vehicle() -> None:
    # The watchdog counts silence up to the pass's select(), not to the end of a long pass
    # (a first tick loading numba's kernels took seconds on a loaded machine, and the host's
    # other agents, whose frames waited unread in their sockets, gave up their vehicles).
    agent = Agent(AgentConfig(load_scenario("paper_three_drones"), 2, port=0,
                              heartbeat_timeout_s=2.5))
    try:
        agent.own.last_heartbeat_wall = 100.0
        # listened 1 s after the vehicle's last message, then busy: whatever time it is now
        assert agent.check_stop(0.0, 60.0, listened_wall=101.0) is None
        assert agent.check_stop(0.0, 60.0, listened_wall=102.4) is None
        # listened, and nothing from the vehicle for longer than the timeout: lost
        assert agent.check_stop(0.0, 60.0, listened_wall=102.6) == 1
        assert agent.stop_reason == "agent 2: vehicle heartbeat lost for 2.5 s, exiting"
    finally:
        agent.link.close()
