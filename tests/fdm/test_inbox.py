"""fdm/inbox.py, the fleet's receive path, against each vehicle polling its own links.

Two Sims get the same datagrams on real sockets, tick after tick: plain setpoints (the
common case) mixed with everything that must take the per-vehicle path — setpoints with a
heartbeat or a mode command in the same datagram, two setpoints in one datagram, old ones,
ones for another vehicle, body frames, an ignored velocity, NaN, bad CRCs, signed frames,
garbage, truncated frames, MAVLink 1, commands on the GCS link. Every control array, counter,
event and reply, and the flown state, must be the same.
"""

from __future__ import annotations

import socket
from dataclasses import fields
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm import inbox
from fdm.sim import Sim, SimConfig
from scenarios import load_scenario
from scenarios.links import AGENT_COMPID
from scenarios.signing import sign_outgoing

M = mavlink2
MASK = 0b0000_1101_1100_0111  # velocity only, as agent/link.py sends


def _setpoint(mav: Any, t_ms: int, target: int, v: tuple[float, float, float],
              frame: int = M.MAV_FRAME_LOCAL_NED, mask: int = MASK) -> bytes:
    return bytes(M.MAVLink_set_position_target_local_ned_message(
        t_ms, target, 1, frame, mask, 0, 0, 0, *v, 0, 0, 0, 0, 0).pack(mav))


def _inputs(rng: np.random.Generator, tick: int, sysid: int, mav: Any, signed: Any
            ) -> list[tuple[str, bytes]]:
    """(link, datagram) for one vehicle this tick."""
    t = tick * 50
    vx, vy, vz = (float(np.float32(x)) for x in rng.normal([15.0, 3.0, -0.5], 4.0))
    v = (vx, vy, vz)
    sp = _setpoint(mav, t, sysid, v)
    roll = rng.random()
    hb = bytes(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(mav))
    guided = bytes(M.MAVLink_command_long_message(
        sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0).pack(mav))
    hold = bytes(M.MAVLink_command_long_message(
        sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0).pack(mav))
    if tick == 0:
        return [("agent", sp + guided)]  # stream first, then OFFBOARD
    if roll < 0.55:
        return [("agent", sp)]
    if roll < 0.6:
        return [("agent", sp + hb)]
    if roll < 0.63:
        return [("agent", hold + sp), ("agent", sp + guided)]
    if roll < 0.66:  # two in one datagram, and one older than the last applied
        later = _setpoint(mav, t + 1, sysid, (v[1], v[0], v[2]))
        old = _setpoint(mav, max(t - 60, 0), sysid, (1.0, 2.0, 3.0))
        return [("agent", sp + later), ("agent", old)]
    if roll < 0.69:
        return [("agent", _setpoint(mav, t, sysid % 50 + 1, v) + sp)]
    if roll < 0.72:
        return [("agent", _setpoint(mav, t, sysid, v, M.MAV_FRAME_BODY_NED))]
    if roll < 0.74:
        return [("agent", _setpoint(mav, t, sysid, v, mask=MASK | 8)), ("agent", sp)]
    if roll < 0.76:
        return [("agent", _setpoint(mav, t, sysid, (float("nan"), 1.0, 0.0)))]
    if roll < 0.79:  # a bad CRC, then the good one
        bad = bytearray(sp)
        bad[-1] ^= 0x40
        return [("agent", bytes(bad)), ("agent", sp)]
    if roll < 0.82:
        return [("agent", _setpoint(signed, t, sysid, v))]
    if roll < 0.85:
        return [("agent", b"\xfd\x35garbage" + sp), ("agent", sp + sp[:20])]
    if roll < 0.87:
        return [("agent", sp), ("agent", b"")]
    if roll < 0.89:
        v1 = M.MAVLink(None, srcSystem=sysid, srcComponent=AGENT_COMPID)
        v1.WIRE_PROTOCOL_VERSION = "1.0"
        return [("agent", bytes(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(
            v1, force_mavlink1=True)) + sp)]
    if roll < 0.92:  # a ground station's setpoint and request on the GCS link
        return [("agent", sp), ("gcs", _setpoint(mav, t, sysid, (10.0, 10.0, 0.0)) + bytes(
            M.MAVLink_command_long_message(sysid, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                           M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0,
                                           0).pack(mav)))]
    return [("agent", sp)] if roll < 0.97 else []  # and some are silent for a while


def _control(sim: Sim, who: dict[tuple[str, int], int]) -> dict[str, Any]:
    c = sim.core.control
    out: dict[str, Any] = {f.name: getattr(c, f.name).tolist() for f in fields(c)}
    out["events"] = [list(e) for e in sim.core.events]
    out["kept"] = [sim.core._kept_input(i) for i in range(sim.n)]
    out["vehicle_events"] = [list(v.events) for v in sim.vehicles]
    out["dropped"] = [[link.parser.dropped for link in v.links] for v in sim.vehicles]
    out["dests"] = [[[who[a] for a in link.dests] for link in v.links] for v in sim.vehicles]
    out["pos"] = sim.core.state.pos_ned_m.tolist()
    return out


def _serve_all(sim: Sim) -> None:
    while sim.selector.select(0.0):
        sim.serve(0.0)


OWN_LOOPBACK = "127.0.0.73"


def _fly(autopilot: str, fleet_inbox: bool, ticks: int) -> tuple[list[Any], list[Any]]:
    # the vehicles' sockets on a loopback address of this test's own: a port of 127.0.0.1
    # may be one another test's process, just stopped in the other worker, still sends to
    # (seen twice under -n 2: a destination of no peer of this test's)
    sim = Sim(SimConfig(load_scenario("swarm_50"), clock_mode="lockstep", autopilot=autopilot,
                        bind_host=OWN_LOOPBACK))
    sim.fleet_inbox = fleet_inbox
    senders = []
    try:
        for v in sim.vehicles:
            for link in v.links:
                link.dests = []  # no telemetry leaves: only replies to the senders
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            senders.append(s)
        who = {s.getsockname(): k for k, s in enumerate(senders)}  # peers by sender
        rng = np.random.default_rng(3)
        mavs = [M.MAVLink(None, srcSystem=v.sysid, srcComponent=AGENT_COMPID)
                for v in sim.vehicles]
        signed = [M.MAVLink(None, srcSystem=v.sysid, srcComponent=AGENT_COMPID)
                  for v in sim.vehicles]
        for mav in signed:
            sign_outgoing(mav, bytes(32), 1)
            mav.signing.timestamp = 1  # the same bytes in both flights
        states, replies = [], []
        for tick in range(ticks):
            for k, v in enumerate(sim.vehicles):
                for name, data in _inputs(rng, tick, v.sysid, mavs[k], signed[k]):
                    link = v.agent if name == "agent" else v.gcs
                    senders[k].sendto(data, link.sock.getsockname())
            _serve_all(sim)
            states.append(_control(sim, who))
            got = []
            for s in senders:
                while True:
                    try:
                        got.append(s.recv(65535))
                    except BlockingIOError:
                        break
            replies.append(got)
            for v in sim.vehicles:
                v.release_uplink()
            sim.core.step()
        return states, replies
    finally:
        for s in senders:
            s.close()
        sim.close()


@pytest.mark.parametrize("autopilot", ["fsitl", "px4", "ardupilot", "generic"])
@pytest.mark.parametrize("column_wise_from", [0, inbox.COLUMN_WISE_FROM_BYTES])
def test_fleet_inbox_is_each_vehicle_polling(autopilot: str, column_wise_from: int,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Every read column-wise (0: a read of a few vehicles too), or as flown."""
    monkeypatch.setattr(inbox, "COLUMN_WISE_FROM_BYTES", column_wise_from)
    reference = _fly(autopilot, False, 40)
    fleet = _fly(autopilot, True, 40)
    ref_states, ref_replies = reference
    states, replies = fleet
    assert sum(len(r) for r in ref_replies) > 100  # acks and HOME_POSITIONs came back
    rejected = ref_states[-1]["rejected_setpoints"]
    assert sum(rejected) > 20 and sum(ref_states[-1]["parse_errors"]) > 20
    assert sum(ref_states[-1]["foreign_count"]) > 5
    for tick, (a, b) in enumerate(zip(ref_states, states, strict=True)):
        for key in a:
            assert repr(a[key]) == repr(b[key]), (tick, key)  # NaN too, to the bit
    assert ref_replies == replies


def test_fleet_inbox_takes_the_plain_setpoints() -> None:
    """The fast path is taken (one set_velocities per read), not silently bypassed."""
    sim = Sim(SimConfig(load_scenario("swarm_50"), clock_mode="lockstep"))
    calls: list[int] = []
    original = sim.core.set_velocities

    def counting(v: Any, index: Any = None) -> None:
        calls.append(len(index))
        original(v, index)

    sim.core.set_velocities = counting  # type: ignore[method-assign,assignment]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        for v in sim.vehicles:
            mav = M.MAVLink(None, srcSystem=v.sysid, srcComponent=AGENT_COMPID)
            s.sendto(_setpoint(mav, 0, v.sysid, (15.0, 1.0, 0.0)), v.agent.sock.getsockname())
        _serve_all(sim)
    finally:
        s.close()
        sim.close()
    assert sum(calls) == 50 and len(calls) <= 3
    assert (sim.core.control.answer_ms == 0).all()
