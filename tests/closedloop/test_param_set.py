"""A ground station's PARAM_SET reaches the agent (fdm/vehicle.py announces, agent/controller.py
rebuilds its limits).

The leader's agent runs in this process against an fdm process, each over its real UDP link;
a pymavlink GCS on the GCS link sets ASPD_MAX. The vehicle announces the new value on its
agent link, and the agent's limits, and so its speed commands, follow it.
"""

from __future__ import annotations

import contextlib
import math
import socket
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from agent.process import Agent
from tests.closedloop.proc_tools import agent_against_fdm, wait_until
from tests.fdm.conftest import MavClient

pytestmark = pytest.mark.closedloop

M = mavlink2
NEW_ASPD_MAX_MPS = 16.5  # below the route's 18 m/s: the clamp shows in the commands
NEW_ASPD_CRUISE_MPS = 15.0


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
    with contextlib.closing(gcs_sock), agent_against_fdm(
            tmp_path, gcs_sock.getsockname()[1], speedup=2, heartbeat_timeout_s=10.0) as agent:
        wait_until(lambda: agent.limits is not None and agent.last_setpoint is not None, 20.0,
                   "the agent's first setpoint")
        assert math.isclose(agent.limits.airspeed_max_mps, 25.0, rel_tol=1e-6)
        before = agent.limits
        # the route's cruise speed is above the limit to come: the test can see the clamp
        wait_until(lambda: _commanded_speed_mps(agent) > NEW_ASPD_MAX_MPS + 0.5, 10.0,
                   "a command above the coming limit")
        gcs.wait_type("HEARTBEAT", 1)
        # the airframe keeps ASPD_MAX >= ASPD_CRUISE: lower the cruise first
        _param_set(gcs, "ASPD_CRUISE", NEW_ASPD_CRUISE_MPS)
        _param_set(gcs, "ASPD_MAX", NEW_ASPD_MAX_MPS)
        wait_until(lambda: agent.limits.airspeed_max_mps != before.airspeed_max_mps, 10.0,
                   "the agent's new limits")
        assert math.isclose(agent.limits.airspeed_max_mps, NEW_ASPD_MAX_MPS, rel_tol=1e-6)
        assert agent.limits.airspeed_min_mps == before.airspeed_min_mps
        # the commands follow: a setpoint computed after the change is within the new limit
        changed_at = agent.last_setpoint
        wait_until(lambda: agent.last_setpoint is not changed_at, 5.0, "a later setpoint")
        assert _commanded_speed_mps(agent) <= NEW_ASPD_MAX_MPS + 1e-6
