"""scenarios/wire.py, fdm/outbox.py and the fleet path of fdm/sim.py: exactly pymavlink's bytes.

The fleet encoder frames many vehicles' messages at once; every frame must be what
pymavlink's pack() gives the same message with the same seq / sysid / compid, including
MAVLink 2's truncation of trailing zero payload bytes, and the fdm's fleet path must put the
same datagrams on every link as each vehicle packing its own frames.
"""

from __future__ import annotations

import math
import socket
from dataclasses import fields
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm import radio as fradio
from fdm import telemetry as tm
from fdm.outbox import kind
from fdm.sim import Sim, SimConfig
from fdm.streams import STREAM_IDS
from fdm.vehicle import HeldDatagrams, Link
from scenarios import load_scenario, wire
from scenarios.wire import FrameKind, x25

M = mavlink2
_INT_RANGE = {"B": (0, 255), "b": (-128, 127), "H": (0, 65535), "h": (-32768, 32767),
              "I": (0, 2**32 - 1), "i": (-(2**31), 2**31 - 1), "Q": (0, 2**64 - 1),
              "q": (-(2**63), 2**63 - 1)}
# what the fdm streams, answers and relays, and a few more layouts (arrays, doubles, chars)
_KINDS = sorted({*STREAM_IDS, M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_COMMAND_ACK,
                 M.MAVLINK_MSG_ID_PARAM_VALUE, M.MAVLINK_MSG_ID_ADSB_VEHICLE,
                 M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                 M.MAVLINK_MSG_ID_SIM_STATE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION})


def _value(rng: np.random.Generator, ch: str) -> Any:
    """A random field value; often 0, so trailing payload bytes are often zero."""
    if rng.random() < 0.4:
        return 0.0 if ch in "fd" else 0
    if ch in "fd":
        x = float(rng.normal(0.0, 10.0 ** rng.integers(-3, 7)))
        return float(np.float32(x)) if ch == "f" else x
    lo, hi = _INT_RANGE[ch]
    return int(rng.integers(lo, hi, endpoint=True, dtype=np.uint64 if ch == "Q" else np.int64))


def _random_message(cls: Any, rng: np.random.Generator, zero_tail: int) -> Any:
    """cls with random fields; the last zero_tail wire-order fields zero."""
    fmt = bytes(cls.native_format).decode()[1:]
    values: dict[str, Any] = {}
    order = list(cls.ordered_fieldnames)
    for pos, (name, ch, n) in enumerate(zip(order, fmt, cls.array_lengths, strict=True)):
        zero = pos >= len(order) - zero_tail
        if ch == "c":  # char[n]: text, its tail often empty
            text = bytes(rng.integers(65, 91, size=int(rng.integers(0, n + 1)), dtype=np.uint8))
            values[name] = b"" if zero else text
        elif n:
            values[name] = [0 if zero else _value(rng, ch) for _ in range(n)]
        else:
            values[name] = (0.0 if ch in "fd" else 0) if zero else _value(rng, ch)
    return cls(*[values[name] for name in cls.fieldnames])


def _pymavlink_frame(msg: Any, seq: int, sysid: int, compid: int) -> bytes:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return bytes(msg.pack(mav))


@pytest.mark.parametrize("msgid", _KINDS)
def test_frames_are_pymavlinks_over_random_values(msgid: int) -> None:
    cls = M.mavlink_map[msgid]
    fk = FrameKind(cls)
    rng = np.random.default_rng(msgid)
    n = 400
    n_fields = len(cls.ordered_fieldnames)
    # a quarter of the rows with random trailing fields zeroed, one all zero (1 byte kept)
    msgs = [_random_message(cls, rng, int(rng.integers(0, n_fields + 1)) if k % 4 == 0 else 0)
            for k in range(n - 1)] + [_random_message(cls, rng, n_fields)]
    seq = rng.integers(0, 256, n)
    sysid = rng.integers(0, 256, n)
    compid = int(rng.integers(0, 256))
    payload = fk.payload_bytes_of(msgs)
    frames, lengths = fk.frames(np.ascontiguousarray(payload).view(fk.dtype).reshape(n),
                                seq, sysid, compid)
    want = [_pymavlink_frame(m, int(s), int(i), compid) for m, s, i in zip(msgs, seq, sysid,
                                                                          strict=True)]
    got = [frames[k, :lengths[k]].tobytes() for k in range(n)]
    assert got == want
    assert min(len(w) for w in want) == 13  # the all-zero payload kept one byte
    assert len({len(w) for w in want}) > 1  # truncation varied over the rows


def test_frames_on_links_are_pymavlinks_in_order_with_each_links_sequence() -> None:
    """Frames of several types, payloads shared and reused, interleaved over links: the bytes
    pymavlink packs with each link's own encoder, back to back; each link's sequence
    advanced by its frames (wrapping at 256)."""
    rng = np.random.default_rng(3)
    types = [M.mavlink_map[m] for m in _KINDS[:4]]
    kinds = [FrameKind(cls) for cls in types]
    msgs = [(c, _random_message(types[c], rng, int(rng.integers(0, 3)))) for c in range(4)
            for _ in range(5)]
    width = max(fk.size for fk in kinds)
    table = np.zeros((len(msgs), width), dtype=np.uint8)
    for r, (c, m) in enumerate(msgs):
        p = kinds[c].payload_bytes_of([m])
        table[r, :p.shape[1]] = p[0]
    n_links, n_frames = 5, 60
    src = rng.integers(0, len(msgs), n_frames)  # rows used more than once, in any order
    link = np.sort(rng.integers(0, n_links, n_frames))
    link_sysid = np.array([1, 2, 200, 255, 7], dtype=np.int64)
    link_seq = np.array([0, 250, 255, 17, 128], dtype=np.int64)
    encoders = [M.MAVLink(None, srcSystem=int(s), srcComponent=1) for s in link_sysid]
    for enc, q in zip(encoders, link_seq.tolist(), strict=True):
        enc.seq = q
    want = b""
    for r, lk in zip(src.tolist(), link.tolist(), strict=True):
        enc = encoders[lk]
        want += bytes(msgs[r][1].pack(enc))
        enc.seq = (enc.seq + 1) % 256
    ids = np.array([kinds[msgs[r][0]].msgid for r in src.tolist()], dtype=np.int64)
    extra = np.array([kinds[msgs[r][0]].crc_extra for r in src.tolist()], dtype=np.int64)
    buf, byte_at = wire.frames_on_links(ids, extra, table, src.astype(np.int64),
                                        link.astype(np.int64), link_seq, link_sysid, 1)
    assert buf.tobytes() == want
    assert byte_at[0] == 0 and byte_at[-1] == len(want) and (np.diff(byte_at) >= 13).all()
    assert link_seq.tolist() == [e.seq for e in encoders]


def test_x25_is_pymavlinks_crc() -> None:
    data = bytes(range(256)) * 3
    assert x25(data) == M.x25crc(data).crc


def _random_telemetry(n: int, rng: np.random.Generator) -> tm.FleetTelemetry:
    """Every field random in its range, some rows zero (their payloads truncate)."""
    values: dict[str, Any] = {}
    for f in fields(tm.FleetTelemetry):
        shape = (n, 3) if f.name in ("pos_ned_m", "vel_ned_mps", "vel_cms", "servo_us") else (n,)
        if f.type in ("int", int):
            values[f.name] = int(rng.integers(0, 2**31))
        elif "Int" in str(f.type):
            hi = {"vel_cms": 32767, "servo_us": 2000, "heading_deg": 359, "hdg_cdeg": 35999,
                  "cog_cdeg": 35999, "throttle_pct": 100, "nav_bearing_deg": 359,
                  "energy_hj": 2**33}.get(f.name, 2**31 - 1)
            lo = -hi if f.name in ("vel_cms", "lat_e7", "lon_e7", "alt_msl_mm",
                                   "rel_alt_mm") else 0
            values[f.name] = rng.integers(lo, hi, size=shape, endpoint=True)
        else:
            scale = 1e4 if f.name.startswith(("lat", "lon", "alt", "pos")) else 30.0
            v = rng.normal(0.0, scale, size=shape)
            if f.name in ("airspeed_mps", "groundspeed_mps"):
                v = np.abs(v)
            values[f.name] = v
    tel = tm.FleetTelemetry(**values)
    for v in values.values():
        if isinstance(v, np.ndarray):
            v[: n // 4] = 0  # zero rows: their payloads truncate to the time fields or less
    tel.time_boot_ms = int(rng.integers(0, 2**32))
    return tel


@pytest.mark.parametrize("msgid", tm.VECTOR_STREAMED)
def test_fleet_payloads_frame_as_build_does(msgid: int) -> None:
    """fleet_payloads (the arrays) + wire framing == tm.build (per aircraft) + pymavlink."""
    rng = np.random.default_rng(1000 + msgid)
    n = 200
    tel = _random_telemetry(n, rng)
    idx = rng.permutation(n)[: n // 2 + 7]
    fk = kind(msgid)
    payloads = fk.payloads(idx.size)
    tm.fleet_payloads(msgid, tel, idx, payloads)
    seq = rng.integers(0, 256, idx.size)
    sysid = idx % 255 + 1
    frames, lengths = fk.frames(payloads, seq, sysid, 1)
    status = tm.VehicleStatus(1, 0, True, 0, 0, 0)
    for j, i in enumerate(idx.tolist()):
        want = _pymavlink_frame(tm.build(msgid, tel, i, status), int(seq[j]), int(sysid[j]), 1)
        assert frames[j, :lengths[j]].tobytes() == want, (msgid, i)


def test_relay_frames_are_packets_from_telemetry() -> None:
    rng = np.random.default_rng(7)
    tel = _random_telemetry(40, rng)
    sysids = np.arange(1, 41)
    saved = fradio._ENCODERS.seq.copy()
    want = [fradio.packets_from_telemetry(sysids.tolist(), tel) for _ in range(3)]
    fradio._ENCODERS.seq[:] = saved  # the same per-source sequence numbers again
    for packets in want:
        got = fradio.relay_frames(sysids, tel)
        for k, s in enumerate(sysids.tolist()):
            a = int(got.starts[k])
            assert got.buf[a:a + got.lengths[k]].tobytes() == packets[s]


def _drain(sock: socket.socket) -> list[tuple[int, bytes]]:
    out: list[tuple[int, bytes]] = []
    while True:
        try:
            data, addr = sock.recvfrom(65535)
        except BlockingIOError:
            return out
        out.append((addr[1], data))


def _fly(sim: Sim, ticks: int) -> list[tuple[int, str, bytes]]:
    """Every datagram the sim's links send over `ticks` lockstep ticks, in order, as
    (vehicle, link, bytes); with a STATUSTEXT, a PARAM_SET and stream rate changes on the way."""
    rx = {name: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for name in ("gcs", "agent")}
    try:
        for s in rx.values():
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 24)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        who: dict[int, tuple[int, str]] = {}
        for k, v in enumerate(sim.vehicles):
            for link in v.links:
                link.dests = [rx[link.name].getsockname()]
                who[link.sock.getsockname()[1]] = (k, link.name)
            v.set_armed(True)
        got: list[tuple[int, str, bytes]] = []
        last = sim.vehicles[-1]
        for tick in range(ticks):
            if tick == 7:
                sim.vehicles[0].event(M.MAV_SEVERITY_INFO, "hello")
                last.gcs.set_interval(M.MAVLINK_MSG_ID_HOME_POSITION, 150_000, sim.core.t_us)
                last.agent.set_interval(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 1e5, sim.core.t_us)
                sim.vehicles[0].gcs.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, -1, sim.core.t_us)
            if tick == 13:
                sim.core.params.set(0, "FS_TIMEOUT_S", 3.5)  # announced by every vehicle
            sim._send_tick()
            if sim.gcs_held is not None:
                sim.gcs_held.release()  # as Sim.run does once the agents have answered
            for s in rx.values():
                got += [(*who[port], data) for port, data in _drain(s)]
            sim.core.step()
        return got
    finally:
        for s in rx.values():
            s.close()


@pytest.mark.parametrize("case", ["paper", "intruder", "swarm_50_lossy"])
def test_fleet_path_sends_the_per_vehicle_bytes(case: str) -> None:
    """Sim's fleet path == every vehicle packing its own frames, datagram for datagram on
    every link: streams, STATUSTEXT, PARAM_VALUE announcements, radio relays, markers."""
    if case == "paper":
        cfg = SimConfig(load_scenario("paper_three_drones"), clock_mode="lockstep")
    elif case == "intruder":
        cfg = SimConfig(load_scenario("intruder"), clock_mode="lockstep")
    else:
        cfg = SimConfig(load_scenario("swarm_50"), clock_mode="lockstep", loss=0.3,
                        latency_ms=100.0, seed=5)
    saved = fradio._ENCODERS.seq.copy()
    flights = []
    for fleet in (False, True):
        fradio._ENCODERS.seq[:] = saved  # the relays' sequence numbers start alike
        sim = Sim(cfg)
        sim.fleet_frames = fleet
        try:
            flights.append(_fly(sim, 60))
        finally:
            sim.close()
    reference, fleet_path = flights
    parser = M.MAVLink(None)
    types = {m.get_type() for _, _, data in reference for m in parser.parse_buffer(data) or []}
    # what the flight exercised (relays: agent links hear other sysids' positions)
    assert {"STATUSTEXT", "PARAM_VALUE", "HOME_POSITION", "AUTOPILOT_VERSION", "ATTITUDE",
            "MISSION_CURRENT", "SYS_STATUS", "SYSTEM_TIME", "GLOBAL_POSITION_INT"} <= types
    assert case != "intruder" or "ADSB_VEHICLE" in types
    assert len(reference) > 60 * len(sim.vehicles)
    assert fleet_path == reference


def test_compiled_unit_conversions_are_the_numpy_formulas_bit_for_bit() -> None:
    # the numpy formulas the kernels replaced, as their oracle: rounding half to even,
    # np.mod's signs, the int16 clamp
    from fdm.telemetry import position_fields, wrap_deg_int

    rng = np.random.default_rng(17)
    n = 50000
    angle = np.concatenate([rng.normal(0.0, 10.0, n), np.arange(-800, 800) * (math.pi / 360.0),
                            [0.0, -0.0, 2.0 * math.pi, -2.0 * math.pi, math.pi, -1e-300]])
    for scale in (1.0, 100.0):
        full = round(360.0 * scale)
        want = np.mod(np.round(np.degrees(np.mod(angle, 2.0 * math.pi)) * scale), full)
        np.testing.assert_array_equal(wrap_deg_int(angle, scale), want.astype(np.int64))
    m = angle.size
    lat = rng.uniform(-90.0, 90.0, m)
    lat[:200] = np.round(lat[:200] * 1e7) / 1e7 + 0.5e-7  # at the rounding's ties
    lon = rng.uniform(-180.0, 180.0, m)
    alt = np.concatenate([rng.normal(100.0, 500.0, m - 4), [0.0005, -0.0005, 0.0015, -0.0]])
    vel = np.concatenate([rng.normal(0.0, 50.0, (m - 3, 3)),
                          np.full((3, 3), 400.0) * [[1.0], [-1.0], [0.00125]]])
    pf = position_fields(lat, lon, alt, -alt, vel, angle)
    np.testing.assert_array_equal(pf.lat_e7, np.round(lat * 1e7).astype(np.int64))
    np.testing.assert_array_equal(pf.lon_e7, np.round(lon * 1e7).astype(np.int64))
    np.testing.assert_array_equal(pf.alt_msl_mm, np.round(alt * 1e3).astype(np.int64))
    np.testing.assert_array_equal(pf.rel_alt_mm, np.round(-alt * 1e3).astype(np.int64))
    np.testing.assert_array_equal(
        pf.vel_cms, np.clip(np.round(vel * 100.0), -32768, 32767).astype(np.int64))
    np.testing.assert_array_equal(pf.hdg_cdeg, wrap_deg_int(angle, 100.0))


def test_held_datagrams_leave_in_order_and_before_any_other_send() -> None:
    """A lockstep tick's GCS datagrams wait in HeldDatagrams; a reply on any holding link
    first sends what is held, so the GCS hears every link's bytes in the order queued."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    held = HeldDatagrams()
    links = []
    try:
        for sysid in (1, 2):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            link = Link("gcs", s, rx.getsockname(), sysid, lockstep=True)
            link.held = held
            links.append(link)
        a, b = links
        a.send_raw(b"a1")
        a.flush()
        b.send_raw(b"b1")
        b.flush()
        a.send_raw(b"a2")
        a.flush()
        assert _drain(rx) == []  # held, none sent yet
        reply = M.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3)
        b.reply(reply, rx.getsockname())
        port = {link.sock.getsockname()[1]: n for n, link in zip("ab", links, strict=True)}
        got = [(port[p], data) for p, data in _wait_drain(rx, 4)]
        assert got[:3] == [("a", b"a1"), ("b", b"b1"), ("a", b"a2")]
        assert got[3][0] == "b"
        assert [m.get_type() for m in M.MAVLink(None).parse_buffer(got[3][1]) or []] == [
            "HEARTBEAT"]
        a.send_raw(b"a3")
        a.flush()
        held.release()
        assert [d for _, d in _wait_drain(rx, 1)] == [b"a3"]
    finally:
        rx.close()
        for link in links:
            link.sock.close()


def _wait_drain(sock: socket.socket, n: int, timeout_s: float = 5.0) -> list[tuple[int, bytes]]:
    """At least n datagrams from sock (loopback delivers at once; the wait is a backstop)."""
    got: list[tuple[int, bytes]] = []
    sock.settimeout(timeout_s)
    try:
        while len(got) < n:
            data, addr = sock.recvfrom(65535)
            got.append((addr[1], data))
    finally:
        sock.setblocking(False)
    return got + _drain(sock)
