"""agent.link.Setpoints (many links' velocity setpoints framed column-wise) against
AgentLink.send_velocity (pymavlink's packing, one link at a time), over real sockets: the
same datagram bytes on every link (sequence numbers, sysids, float32 rounding, zero
truncation, each frame in its place among the link's other frames), and signed links on
pymavlink's per-message path."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from agent.link import AgentLink, Setpoints
from scenarios.datagrams import DatagramParser
from scenarios.links import VEHICLE_COMPID

from pymavlink.dialects.v20 import common as mavlink2  # isort: skip

M = mavlink2
KEY = bytes(range(32))


def _vehicle() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    return sock


def _linked(sysid: int, vehicle: socket.socket, key: bytes | None = None) -> AgentLink:
    """A link that has learnt its vehicle's address from a real heartbeat."""
    link = AgentLink(sysid, "127.0.0.1", 0, key)
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=VEHICLE_COMPID)
    hb = M.MAVLink_heartbeat_message(1, 12, 0, 0, 4, 3).pack(mav)
    vehicle.sendto(hb, link.sock.getsockname())
    while link.vehicle_addr is None:
        link.sock.settimeout(5.0)
        data, addr = link.sock.recvfrom(65535)
        link.sock.setblocking(False)
        link._parse(data, addr, [])
    return link


def _velocity(rng: np.random.Generator) -> tuple[float, float, float]:
    """Setpoint values of every kind: zeros (truncated), tiny, negative, float32 ties."""
    kind = rng.integers(0, 5)
    if kind == 0:
        return (0.0, 0.0, 0.0)
    if kind == 1:
        return (float(rng.normal(0, 20)), 0.0, 0.0)
    if kind == 2:
        return tuple(float(x) for x in rng.normal(0, 1e-30, 3))  # type: ignore[return-value]
    if kind == 3:  # halfway between two float32s: rounding to even, as struct does
        f = np.float32(rng.normal(0, 10))
        return (float(f) + float(np.spacing(f)) / 2, -float(f), 1.0)
    return tuple(float(x) for x in rng.normal(0, 20, 3))  # type: ignore[return-value]


def _received(vehicle: socket.socket, links: list[AgentLink]) -> dict[int, bytes]:
    """Each link's flushed datagram, by the link's port."""
    port_of = {link.sock.getsockname()[1]: link for link in links}
    got: dict[int, bytes] = {}
    while len(got) < len(links):
        data, addr = vehicle.recvfrom(65535)
        assert addr[1] in port_of and addr[1] not in got
        got[addr[1]] = data
    return got


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_setpoints_are_send_velocity_byte_for_byte(seed: int) -> None:
    rng = np.random.default_rng(seed)
    vehicle = _vehicle()
    sysids = [int(s) for s in rng.choice(np.arange(1, 256), size=40, replace=False)]
    batch_links = [_linked(s, vehicle) for s in sysids]
    ref_links = [_linked(s, vehicle) for s in sysids]
    try:
        batch = Setpoints()
        for k, (a, b) in enumerate(zip(batch_links, ref_links, strict=True)):
            a._tx.seq = b._tx.seq = int(rng.integers(0, 256))  # pack() frames with it
            t_ms, v = int(rng.integers(0, 2**32)), _velocity(rng)
            before, after = rng.random() < 0.5, rng.random() < 0.5
            for link in (a, b):
                if before:  # other frames around the setpoint keep their order
                    link.send_heartbeat()
            batch.send_velocity(a, t_ms, v)
            b.send_velocity(t_ms, v)
            for link in (a, b):
                if after:
                    link.send_command(M.MAV_CMD_DO_SET_MODE, 1.0, 6.0)
            if k % 7 == 3:  # a second setpoint on one link within one framing
                batch.send_velocity(a, t_ms + 50, v[::-1])
                b.send_velocity(t_ms + 50, v[::-1])
        batch.frame()
        for link in batch_links + ref_links:
            link.flush()
        got = _received(vehicle, batch_links + ref_links)
        for a, b in zip(batch_links, ref_links, strict=True):
            mine, ref = got[a.sock.getsockname()[1]], got[b.sock.getsockname()[1]]
            assert mine == ref
        # and they are setpoints pymavlink decodes with the values sent
        msgs, _ = DatagramParser().parse(got[batch_links[0].sock.getsockname()[1]])
        assert "SET_POSITION_TARGET_LOCAL_NED" in [m.get_type() for m in msgs]
    finally:
        for link in batch_links + ref_links:
            link.close()
        vehicle.close()


def test_a_signed_link_packs_its_setpoint_itself() -> None:
    vehicle = _vehicle()
    signed, plain = _linked(7, vehicle, KEY), _linked(8, vehicle)
    try:
        batch = Setpoints()
        batch.send_velocity(signed, 1234, (18.0, -1.5, 0.25))
        batch.send_velocity(plain, 1234, (18.0, -1.5, 0.25))
        assert len(signed._queued) == 1 and signed._queued[0]  # packed and signed at once
        assert plain._queued == [b""]  # a slot until frame()
        batch.frame()
        signed.flush()
        plain.flush()
        got = _received(vehicle, [signed, plain])
        data = got[signed.sock.getsockname()[1]]
        assert data[2] & M.MAVLINK_IFLAG_SIGNED
        checker = M.MAVLink(None)
        checker.signing.secret_key = KEY
        msg = checker.parse_char(data)
        assert msg is not None and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        assert msg._signed and (msg.vx, msg.vy, msg.vz) == (18.0, -1.5, 0.25)
        assert not got[plain.sock.getsockname()[1]][2] & M.MAVLINK_IFLAG_SIGNED
    finally:
        signed.close()
        plain.close()
        vehicle.close()


def test_a_value_pymavlink_cannot_pack_raises_as_it_does() -> None:
    vehicle = _vehicle()
    link = _linked(3, vehicle)
    try:
        with pytest.raises(Exception) as ref:
            link.send_velocity(0, (1e39, 0.0, 0.0))
        with pytest.raises(ref.type):
            Setpoints().send_velocity(link, 0, (1e39, 0.0, 0.0))
    finally:
        link.close()
        vehicle.close()


def test_a_link_without_its_vehicle_sends_nothing() -> None:
    link = AgentLink(4, "127.0.0.1", 0)
    try:
        batch = Setpoints()
        batch.send_velocity(link, 0, (1.0, 2.0, 3.0))
        batch.frame()
        assert link._queued == []
    finally:
        link.close()


def test_every_frame_a_link_sends_takes_the_next_sequence_number() -> None:
    # a vehicle counts lost frames from the gaps (MAVLink's seq): pack() alone never
    # advanced it, so every agent frame once carried the same number
    vehicle = _vehicle()
    link = _linked(7, vehicle)
    try:
        link._tx.seq = 254  # and it wraps after 255
        batch = Setpoints()
        link.send_heartbeat()
        batch.send_velocity(link, 100, (1.0, 2.0, 3.0))
        link.send_velocity(150, (1.0, 0.0, 0.0))
        batch.send_velocity(link, 200, (0.0, 1.0, 0.0))
        batch.frame()
        link.flush()
        data, _addr = vehicle.recvfrom(65535)
        msgs, bad = DatagramParser().parse(data)
        assert bad == 0
        assert [m.get_type() for m in msgs] == ["HEARTBEAT"] + [
            "SET_POSITION_TARGET_LOCAL_NED"] * 3
        assert [m.get_seq() for m in msgs] == [254, 255, 0, 1]
    finally:
        link.close()
        vehicle.close()
