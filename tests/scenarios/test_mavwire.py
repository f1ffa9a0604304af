"""scenarios/mavwire.py's receive side against the reference path (scenarios/datagrams.py
split_frames and DatagramParser, i.e. pymavlink's decode), on well-formed and hostile input:
several senders' frames per datagram, frames cut short, bad CRCs, signed frames, MAVLink 1,
garbage before, between and after frames, empty datagrams."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from scenarios import mavwire
from scenarios.datagrams import DatagramParser, split_frames
from scenarios.signing import sign_outgoing

M = mavlink2
SPT = M.MAVLink_set_position_target_local_ned_message
GPI = M.MAVLink_global_position_int_message
KEY = bytes(range(32))


def _f32(rng: np.random.Generator) -> float:
    if rng.random() < 0.3:
        return 0.0
    return float(np.float32(rng.normal(0.0, 10.0 ** rng.integers(-2, 4))))


def _setpoint(rng: np.random.Generator) -> Any:
    return SPT(int(rng.integers(0, 2**32)), int(rng.integers(0, 256)), int(rng.integers(0, 256)),
               int(rng.choice([1, 7, 8, 9, 12])), int(rng.integers(0, 2**12)),
               *(_f32(rng) for _ in range(11)))


def _position(rng: np.random.Generator) -> Any:
    i32 = (-(2**31), 2**31)
    i16 = (-(2**15), 2**15)
    return GPI(int(rng.integers(0, 2**32)), *(int(rng.integers(*i32)) for _ in range(4)),
               *(int(rng.integers(*i16)) if rng.random() < 0.8 else 0 for _ in range(3)),
               int(rng.integers(0, 2**16)) if rng.random() < 0.5 else 0)


def _frame(rng: np.random.Generator) -> bytes:
    """One frame of some sender: mostly the decoded types, some others, some damaged."""
    sysid, compid = int(rng.integers(1, 256)), int(rng.choice([1, 191, 190]))
    roll = rng.random()
    if roll < 0.08:  # signed
        mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        sign_outgoing(mav, KEY, 1)
        return bytes(_setpoint(rng).pack(mav))
    if roll < 0.12:  # MAVLink 1
        mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.WIRE_PROTOCOL_VERSION = "1.0"
        return bytes(M.MAVLink_heartbeat_message(1, 0, 0, 0, 4, 3).pack(mav, force_mavlink1=True))
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = int(rng.integers(0, 256))
    msg = (_setpoint(rng) if roll < 0.5 else _position(rng) if roll < 0.85
           else M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    buf = bytearray(msg.pack(mav))
    if rng.random() < 0.1:  # a bad CRC, or a damaged payload byte
        k = int(rng.integers(1, len(buf)))
        buf[k] ^= 1 << int(rng.integers(0, 8))
    return bytes(buf)


def _datagram(rng: np.random.Generator) -> bytes:
    roll = rng.random()
    if roll < 0.03:
        return b""
    frames = [_frame(rng) for _ in range(int(rng.integers(1, 6)))]
    data = b"".join(frames)
    if roll < 0.1:  # garbage after the frames, or instead of them
        data += bytes(rng.integers(0, 256, size=int(rng.integers(1, 40)), dtype=np.uint8))
    elif roll < 0.15:
        data = bytes(rng.integers(0, 256, size=int(rng.integers(1, 40)),
                                  dtype=np.uint8)) + data
    elif roll < 0.22:  # cut short (UDP never does it, an attacker may)
        data = data[:int(rng.integers(1, len(data)))]
    elif roll < 0.25:  # a frame's header only
        data = data[:2]
    return data


def _batch(seed: int, n: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [_datagram(rng) for _ in range(n)]


@pytest.mark.parametrize("seed", range(6))
def test_split_is_split_frames(seed: int) -> None:
    datagrams = _batch(seed, 300)
    got = mavwire.split(datagrams)
    for d, data in enumerate(datagrams):
        frames, rest = split_frames(data)
        mine = [got.frame_bytes(k) for k in np.flatnonzero(got.datagram == d).tolist()]
        assert mine == frames
        assert got.bad[d] == (1 if rest or not data else 0)


@pytest.mark.parametrize("cls", [SPT, GPI])
@pytest.mark.parametrize("seed", range(6))
def test_decode_is_pymavlink(cls: Any, seed: int) -> None:
    """Every frame it takes decodes in pymavlink to the same values, sysid and compid; every
    unsigned MAVLink 2 frame of the type that pymavlink decodes (good CRC) it takes."""
    datagrams = _batch(100 + seed, 400)
    split = mavwire.split(datagrams)
    decoder = mavwire.Decoder(cls)
    take, payload, sysid, compid = decoder.decode(split)
    taken = dict(zip(take.tolist(), range(take.size), strict=True))
    mav = M.MAVLink(None)
    seen = 0
    for k in range(split.start.size):
        raw = split.frame_bytes(k)
        try:
            ref = mav.decode(bytearray(raw))
        except Exception:
            assert k not in taken  # pymavlink refuses it (CRC): so does the decoder
            continue
        common = (ref.get_msgId() == cls.id and raw[0] == mavwire.MAGIC_V2 and raw[2] == 0)
        assert (k in taken) == common
        if not common:
            continue
        seen += 1
        row = payload[taken[k]]
        assert int(sysid[taken[k]]) == ref.get_srcSystem()
        assert int(compid[taken[k]]) == ref.get_srcComponent()
        for name in cls.ordered_fieldnames:
            assert row[name].item() == getattr(ref, name), name
    assert seen > 50


def test_several_senders_per_datagram_and_parser_counts() -> None:
    """Frames of many senders in one datagram, in order; the bad pieces DatagramParser
    counts are split's bad pieces plus the frames pymavlink refuses."""
    rng = np.random.default_rng(7)
    mavs = [M.MAVLink(None, srcSystem=s, srcComponent=191) for s in range(1, 9)]
    msgs = [_setpoint(rng) for _ in mavs]
    data = b"".join(bytes(m.pack(mav)) for m, mav in zip(msgs, mavs, strict=True))
    split = mavwire.split([data, data[:-3], b"\x00" + data])
    take, payload, sysid, _ = mavwire.Decoder(SPT).decode(split)
    assert sysid.tolist() == list(range(1, 9)) + list(range(1, 8))  # the cut one is not a frame
    assert split.bad.tolist() == [0, 1, 1]
    assert payload["vx"][:8].tolist() == [m.vx for m in msgs]
    assert take.tolist() == list(range(15))
    parser = DatagramParser()
    for d, data_d in enumerate([data, data[:-3], b"\x00" + data]):
        _, bad = parser.parse(data_d)
        assert bad == split.bad[d]


def test_nothing_and_only_garbage() -> None:
    split = mavwire.split([])
    assert split.start.size == 0 and split.bad.size == 0
    split = mavwire.split([b"", b"\xfd", b"hello"])
    assert split.start.size == 0
    assert split.bad.tolist() == [1, 1, 1]
    take, payload, _, _ = mavwire.Decoder(SPT).decode(split)
    assert take.size == 0 and payload.size == 0


def _as_decoded(msg: Any) -> dict[str, Any]:
    out = dict(vars(msg))
    out["_header"] = vars(out["_header"])
    return out


@pytest.mark.parametrize("seed", range(3))
def test_messages_are_pymavlinks_objects(seed: int) -> None:
    """Decoder.messages builds what pymavlink's decode builds, attribute for attribute."""
    rng = np.random.default_rng(300 + seed)
    kinds = [M.MAVLink_attitude_message(5, 0.1, -0.2, 3.0, 0.0, 1e-3, 0.0),
             M.MAVLink_vfr_hud_message(15.5, 16.0, 270, 55, 301.25, -0.5),
             M.MAVLink_system_time_message(2**60, 123456), _position(rng),
             M.MAVLink_heartbeat_message(1, 12, 217, 0x03040000, 4, 3),
             M.MAVLink_local_position_ned_message(7, 1.5, -2.25, 3.0, 0.5, 0.0, -1e-3),
             M.MAVLink_servo_output_raw_message(9, 0, *range(1000, 2600, 100)),
             M.MAVLink_gps_raw_int_message(10, 3, 1, 2, 3, 4, 5, 6, 7, 8, 0, 0, 0, 0, 0, 0),
             M.MAVLink_sys_status_message(1, 2, 3, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0),
             M.MAVLink_nav_controller_output_message(0.5, -1.0, 90, 80, 3, 0.0, 0.0, 0.0),
             M.MAVLink_mission_current_message(3)]
    datagrams = []
    for _ in range(200):
        mav = M.MAVLink(None, srcSystem=int(rng.integers(1, 256)),
                        srcComponent=int(rng.integers(0, 256)))
        mav.seq = int(rng.integers(0, 256))
        frames = [bytes(kinds[int(k)].pack(mav)) for k in rng.integers(0, len(kinds), 3)]
        datagrams.append(b"".join(frames) if rng.random() < 0.8 else _datagram(rng))
    split = mavwire.split(datagrams)
    mav = M.MAVLink(None)
    total = 0
    for cls in {type(k) for k in kinds}:
        take, msgs = mavwire.Decoder(cls).messages(split)
        total += len(msgs)
        for k, msg in zip(take.tolist(), msgs, strict=True):
            assert _as_decoded(msg) == _as_decoded(mav.decode(bytearray(split.frame_bytes(k))))
    assert total > 300
