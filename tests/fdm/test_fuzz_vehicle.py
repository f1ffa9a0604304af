"""Fuzzing the vehicle's datagram handler in process (issue 11), bounded to seconds.

hypothesis feeds ``Vehicle.datagram`` random bytes, well-formed frames of the messages a
vehicle acts on with any field values (NaN, infinities, out-of-range integers), foreign and
broadcast target sysids, and truncated or bit-flipped copies of them, with and without a
signing key. After each datagram the handler has not raised, the fleet still steps, and every
state the core integrates is finite; whatever did not parse is counted.
"""

from __future__ import annotations

import math
import socket
import struct
from collections.abc import Iterator
from dataclasses import fields
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M  # noqa: N812 - MAVLink's own spelling

from fdm.sim import Sim, SimConfig
from scenarios import load_scenario

from .conftest import bind_block

SYSID = 2
ACTED_ON = [
    M.MAVLink_command_long_message, M.MAVLink_command_int_message, M.MAVLink_set_mode_message,
    M.MAVLink_param_set_message, M.MAVLink_param_request_read_message,
    M.MAVLink_param_request_list_message, M.MAVLink_set_position_target_local_ned_message,
    M.MAVLink_set_attitude_target_message, M.MAVLink_mission_count_message,
    M.MAVLink_mission_item_int_message, M.MAVLink_mission_item_message,
    M.MAVLink_mission_request_list_message, M.MAVLink_mission_request_int_message,
    M.MAVLink_mission_clear_all_message, M.MAVLink_mission_set_current_message,
    M.MAVLink_mission_ack_message, M.MAVLink_heartbeat_message, M.MAVLink_setup_signing_message,
]
COMMANDS = [M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE,
            M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL,
            M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_GET_HOME_POSITION,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_NAV_WAYPOINT]
_INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767),
               "uint16_t": (0, 65535), "int32_t": (-2**31, 2**31 - 1),
               "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
               "uint64_t": (0, 2**64 - 1)}
ANY_FLOAT = st.one_of(st.floats(width=32), st.sampled_from([math.nan, math.inf, -math.inf,
                                                             0.0, 1.0, 0.5, 1e30]))


def _value(name: str, kind: str, length: int) -> st.SearchStrategy[Any]:
    if name == "target_system":
        return st.sampled_from([0, SYSID, 1, 3, 200])
    if name == "command":
        return st.one_of(st.sampled_from(COMMANDS), st.integers(0, 65535))
    if kind == "char":
        return st.binary(max_size=length)
    if kind in ("float", "double"):
        one = ANY_FLOAT
    else:
        lo, hi = _INT_RANGES[kind]
        one = st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0, 1]))
    return st.lists(one, min_size=length, max_size=length) if length > 1 else one


@st.composite
def frames(draw: st.DrawFn) -> bytes:
    cls = draw(st.sampled_from(ACTED_ON))
    values = [draw(_value(n, t, a)) for n, t, a in
              zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths, strict=True)]
    mav = M.MAVLink(None, srcSystem=draw(st.sampled_from([255, SYSID, 7])),
                    srcComponent=draw(st.sampled_from([190, 191, 1])))
    try:
        return bytes(cls(*values).pack(mav))
    except (struct.error, OverflowError, ValueError, TypeError):
        return bytes(draw(st.binary(min_size=1, max_size=300)))


@st.composite
def datagrams(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(["random", "frames", "truncated", "flipped", "magic"]))
    if kind == "random":
        return draw(st.binary(max_size=600))
    if kind == "magic":  # random bytes behind a MAVLink 2 magic byte
        return b"\xfd" + draw(st.binary(max_size=300))
    buf = b"".join(draw(st.lists(frames(), min_size=1, max_size=4)))
    if kind == "truncated":
        return buf[:draw(st.integers(0, max(0, len(buf) - 1)))]
    if kind == "flipped":
        data = bytearray(buf)
        for pos in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=4)):
            data[pos] ^= 1 << draw(st.integers(0, 7))
        return bytes(data)
    return buf


@pytest.fixture(scope="module", params=[None, bytes(range(32))], ids=["open", "signing"])
def sim(request: pytest.FixtureRequest) -> Iterator[tuple[Sim, int]]:
    base, socks = bind_block(3)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sim = Sim(SimConfig(scenario=load_scenario("paper_three_drones"), agent_base_port=base,
                        gcs=("127.0.0.1", sink.getsockname()[1]), signing_key=request.param))
    try:
        yield sim, int(sink.getsockname()[1])
    finally:
        sim.close()
        sink.close()
        for s in socks:
            s.close()


def _finite(sim: Sim) -> bool:
    state = sim.core.state
    return all(np.isfinite(np.asarray(getattr(state, f.name))).all() for f in fields(state))


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.lists(datagrams(), min_size=1, max_size=5), on_gcs=st.booleans())
def test_vehicle_datagram_handler_survives_anything(sim: tuple[Sim, int], data: list[bytes],
                                                    on_gcs: bool) -> None:
    fleet, sink_port = sim
    vehicle = fleet.vehicles[SYSID - 1]
    link = vehicle.gcs if on_gcs else vehicle.agent
    errors0 = int(fleet.core.control.parse_errors[SYSID - 1])
    for datagram in data:
        vehicle.datagram(link, datagram, ("127.0.0.1", sink_port))
    vehicle.release_uplink()
    fleet.core.step()
    fleet.core.snapshot()
    vehicle.send_due(fleet.core.t_us, fleet.core.telemetry)  # what it now reports, too
    vehicle.gcs.flush()
    vehicle.agent.flush()
    assert _finite(fleet)
    if all(not d or d[0] not in (0xFD, 0xFE) for d in data):
        assert int(fleet.core.control.parse_errors[SYSID - 1]) == errors0 + len(data)
