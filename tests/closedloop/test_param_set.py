"""A ground station's PARAM_SET reaches the agent (fdm/vehicle.py announces, agent/controller.py
rebuilds its limits).

The leader's agent runs in this process against an fdm process, each over its real UDP link;
a pymavlink GCS on the GCS link sets ASPD_MAX. The vehicle announces the new value on its
agent link, and the agent's limits, and so its speed commands, follow it.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from agent.process import Agent, AgentConfig, run_agents
from gcs_tools.ports import free_udp_block
from scenarios import load_scenario
from tests.fdm.conftest import REPO_ROOT, MavClient

pytestmark = pytest.mark.closedloop

M = mavlink2
SC = load_scenario("paper_three_drones")
NEW_ASPD_MAX_MPS = 16.5  # below the route's 18 m/s: the clamp shows in the commands
NEW_ASPD_CRUISE_MPS = 15.0


def _wait_for(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _param_set(gcs: MavClient, name: str, value: float) -> None:
    gcs.send(M.MAVLink_param_set_message(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32),
             1)
    reply = gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 10.0,
                     f"the reply to PARAM_SET {name}")
    assert math.isclose(reply.param_value, value, rel_tol=1e-6), f"{name} refused"


def _commanded_speed_mps(agent: Agent) -> float:
    sp = agent.last_setpoint
    assert sp is not None
    return float(np.linalg.norm(sp[1][:3]))


def test_gcs_param_set_changes_the_agents_limits(tmp_path: Path) -> None:
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_sock.bind(("127.0.0.1", 0))
    gcs = MavClient(gcs_sock)
    base = free_udp_block(len(SC.drone_ids))  # only the leader's agent runs: 2, 3 hold
    agent = Agent(AgentConfig(SC, 1, port=base, heartbeat_timeout_s=10.0))
    log = (tmp_path / "fdm.log").open("wb")
    fdm = subprocess.Popen(
        [sys.executable, "-m", "fdm", "paper_three_drones", "--speedup", "2", "--gcs",
         f"127.0.0.1:{gcs_sock.getsockname()[1]}", "--agent-base-port", str(base)],
        stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    flying = threading.Thread(target=run_agents, args=([agent], 30.0), daemon=True)
    flying.start()
    try:
        _wait_for(lambda: agent.limits is not None and agent.last_setpoint is not None, 20.0,
                  "the agent's first setpoint")
        assert math.isclose(agent.limits.airspeed_max_mps, 25.0, rel_tol=1e-6)
        before = agent.limits
        # the route's cruise speed is above the limit to come: the test can see the clamp
        _wait_for(lambda: _commanded_speed_mps(agent) > NEW_ASPD_MAX_MPS + 0.5, 10.0,
                  "a command above the coming limit")
        gcs.wait_type("HEARTBEAT", 1)
        # the airframe keeps ASPD_MAX >= ASPD_CRUISE: lower the cruise first
        _param_set(gcs, "ASPD_CRUISE", NEW_ASPD_CRUISE_MPS)
        _param_set(gcs, "ASPD_MAX", NEW_ASPD_MAX_MPS)
        _wait_for(lambda: agent.limits is not before, 10.0, "the agent's new limits")
        assert math.isclose(agent.limits.airspeed_max_mps, NEW_ASPD_MAX_MPS, rel_tol=1e-6)
        assert agent.limits.airspeed_min_mps == before.airspeed_min_mps
        # the commands follow: a setpoint computed after the change is within the new limit
        changed_at = agent.last_setpoint
        _wait_for(lambda: agent.last_setpoint is not changed_at, 5.0, "a later setpoint")
        assert _commanded_speed_mps(agent) <= NEW_ASPD_MAX_MPS + 1e-6
    finally:
        fdm.terminate()
        fdm.wait(timeout=10)
        log.close()
        flying.join(timeout=10)
        gcs_sock.close()
    assert not flying.is_alive()
