"""How an agent asks its vehicle for GUIDED (OFFBOARD): in the encoding its heartbeat names,
in the order that vehicle needs, and not against a pilot's choice (agent/process.py).

Real UDP: the Agent binds a free port, a plain socket plays vehicle 2 (it sends the first
datagram, so the agent learns its address) and reads what the agent sends in one tick.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from agent.process import Agent, AgentConfig
from scenarios import frames, load_scenario
from scenarios.links import MODE_GUIDED, MODE_HOLD
from scenarios.modes import ENCODINGS, FLAG_GUIDED_ENABLED

M = mavlink2
SC = load_scenario("paper_three_drones")
PARAMS = {"ASPD_MIN": 13.0, "ASPD_MAX": 25.0, "ASPD_CRUISE": 18.0, "LIM_ROLL_DEG": 40.0,
          "LIM_PTCH_DEG": 20.0, "YAW_KP": 1.2, "YAW_KI": 0.0, "YAW_KD": 0.2, "SPD_KP": 0.1,
          "SPD_KI": 0.01, "SPD_KD": 0.0,
          "FSITL_VEL_SP": 1.0}  # fsitl's vehicle: it flies velocity setpoints
SETPOINT, COMMAND = "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"


class FakeVehicle:
    """Vehicle 2's side of the link: feeds the agent its messages, reads what it sends."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.mav = M.MAVLink(None, srcSystem=2, srcComponent=1)
        self.rx = M.MAVLink(None)
        # a first datagram: the agent learns the vehicle's address from it
        ping = M.MAVLink_system_time_message(0, 0)
        self.sock.sendto(bytes(ping.pack(self.mav)), agent.link.sock.getsockname())
        deadline = time.monotonic() + 5.0
        while agent.link.vehicle_addr is None and time.monotonic() < deadline:
            agent.link.drain()
            time.sleep(0.01)
        assert agent.link.vehicle_addr is not None

    def give(self, msg: Any) -> None:
        msg.pack(self.mav)  # sets the header (sysid 2, compid 1) the agent checks
        self.agent.handle(msg)

    def heartbeat(self, autopilot: str, mode: int, status: int = M.MAV_STATE_ACTIVE) -> None:
        enc = ENCODINGS[autopilot]
        self.give(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_FIXED_WING, enc.mav_autopilot,
            enc.base_flags(mode) | M.MAV_MODE_FLAG_SAFETY_ARMED, enc.custom_mode(mode),
            status, 3))

    def tick(self, t_ms: int) -> list[tuple[str, tuple[float, ...]]]:
        """One control tick of the agent: (type, DO_SET_MODE params) it sent, in order."""
        self.agent._tick(t_ms)
        self.agent.link.flush()
        data, _ = self.sock.recvfrom(65535)
        out = []
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == SETPOINT:
                out.append((SETPOINT, ()))
            elif m.get_type() == COMMAND and m.command == M.MAV_CMD_DO_SET_MODE:
                out.append((COMMAND, (m.param1, m.param2, m.param3)))
        return out


@pytest.fixture
def vehicle() -> Iterator[FakeVehicle]:
    agent = Agent(AgentConfig(SC, 2, port=0))
    v = FakeVehicle(agent)
    for name, value in PARAMS.items():  # what the vehicle answers its parameter requests
        v.give(M.MAVLink_param_value_message(name.encode(), value, M.MAV_PARAM_TYPE_REAL32,
                                             len(PARAMS), 0))
    start = SC.drone(2).start
    lla = frames.local_to_geodetic([start.x_m, start.y_m, start.alt_m], SC.home).reshape(3)
    v.give(M.MAVLink_global_position_int_message(
        0, round(lla[0] * 1e7), round(lla[1] * 1e7), round(lla[2] * 1e3),
        round(start.alt_m * 1e3), 1270, 1270, 0, 4500))
    yield v
    v.sock.close()
    agent.link.close()


def test_px4_vehicle_gets_the_setpoint_first_then_offboard(vehicle: FakeVehicle) -> None:
    vehicle.heartbeat("px4", MODE_HOLD)
    assert vehicle.tick(0) == [(SETPOINT, ()), (COMMAND, (1.0, 6.0, 0.0))]  # OFFBOARD


def test_generic_vehicle_gets_the_request_first(vehicle: FakeVehicle) -> None:
    vehicle.heartbeat("generic", MODE_HOLD)
    assert vehicle.tick(0) == [(COMMAND, ENCODINGS["generic"].request(MODE_GUIDED)),
                               (SETPOINT, ())]


def test_before_any_heartbeat_nothing_is_flown(vehicle: FakeVehicle) -> None:
    """Which autopilot it is decides what it may be sent: nothing before the heartbeat."""
    assert vehicle.tick(0) == []  # (its mission request alone)
    vehicle.heartbeat("generic", MODE_HOLD)
    assert vehicle.tick(50) == [(COMMAND, (float(FLAG_GUIDED_ENABLED | 1 | 16), 2.0, 0.0)),
                                (SETPOINT, ())]


def test_a_pilots_hold_is_left_alone_a_failsafe_is_recovered(vehicle: FakeVehicle) -> None:
    vehicle.heartbeat("px4", MODE_GUIDED)
    assert vehicle.tick(0) == [(SETPOINT, ())]  # flying: no request
    vehicle.heartbeat("px4", MODE_HOLD)  # a GCS chose HOLD (or a go-to): the pilot's
    assert vehicle.tick(50) == [(SETPOINT, ())]  # keeps streaming, does not take it back
    vehicle.heartbeat("px4", MODE_HOLD, M.MAV_STATE_CRITICAL)  # the failsafe hold
    assert vehicle.tick(100) == [(SETPOINT, ()), (COMMAND, (1.0, 6.0, 0.0))]


def test_an_arduplane_is_never_armed_or_switched_by_the_agent(vehicle: FakeVehicle) -> None:
    """ArduPilot: the pilot takes off and hands over in GUIDED; until then the agent waits
    and says what for, sending no arm or mode request (scenarios.autopilots)."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from tests.scenarios.test_autopilots import ARDUPLANE

    agent = vehicle.agent
    for name, value in ARDUPLANE.items():
        vehicle.give(M.MAVLink_param_value_message(name.encode(), value,
                                                   M.MAV_PARAM_TYPE_REAL32, 0, 0))
    for t_ms, number, armed in ((0, apm.PLANE_MODE_MANUAL, 0), (50, apm.PLANE_MODE_TAKEOFF, 0),
                                (100, apm.PLANE_MODE_TAKEOFF, M.MAV_MODE_FLAG_SAFETY_ARMED)):
        vehicle.give(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 1 | armed, number,
            M.MAV_STATE_ACTIVE, 3))
        agent._tick(t_ms)
        agent.link.flush()
        data, _ = vehicle.sock.recvfrom(65535)
        msgs = vehicle.rx.parse_buffer(data) or []
        assert not [m for m in msgs if m.get_type() == COMMAND
                    and m.command in (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE)]
        # attitude targets (ArduPlane ignores them outside GUIDED), yaw 0: a rudder demand
        targets = [m for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"]
        assert len(targets) == 1
        w, x, y, z = targets[0].q
        assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(
            0.0, abs=1e-6)
    assert agent.profile is not None and agent.profile.name == "ardupilot"
    assert agent.ctl.output == "attitude"  # what it accepts, chosen for --output auto
    assert agent.waiting_for() == ("vehicle 2 is in TAKEOFF (armed): waiting for the pilot "
                                   "to hand it over in GUIDED")
    vehicle.give(M.MAVLink_heartbeat_message(
        M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 1 | M.MAV_MODE_FLAG_SAFETY_ARMED,
        apm.PLANE_MODE_GUIDED, M.MAV_STATE_ACTIVE, 3))
    assert agent.waiting_for() is None
