"""SimStamp.stamped (the relay's: many datagrams, time_boot_ms read column-wise) against
SimStamp per packet of split_packets (pymavlink's decode), on GCS-link traffic and hostile
input: MAVLink 1 and signed frames, bad CRCs, unknown types, truncation, garbage, times
that go back."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_tools import record
from gcs_tools.record import SimStamp
from gcs_tools.tlog import split_packets
from scenarios.signing import sign_outgoing
from tests.scenarios.test_mavwire import _datagram

M = mavlink


def _timed(rng: np.random.Generator, t_ms: int) -> bytes:
    sysid = int(rng.integers(1, 256))
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
    roll = rng.random()
    if roll < 0.1:
        sign_outgoing(mav, bytes(32), 0)
    t = max(0, t_ms + int(rng.integers(-300, 300)))  # some older than the newest seen
    msgs = [M.MAVLink_attitude_message(t, 0.1, 0, 0, 0, 0, 0),
            M.MAVLink_global_position_int_message(t, 1, 2, 3, 4, 5, 6, 7, 8),
            M.MAVLink_system_time_message(123456789, t),
            M.MAVLink_vfr_hud_message(15.0, 15.0, 90, 50, 300.0, 0.0),
            M.MAVLink_nav_controller_output_message(0, 0, 0, 0, 0, 0, 0, 0)]
    out = b""
    for m in rng.choice(len(msgs), size=int(rng.integers(1, 5))):
        if roll > 0.9:
            raw = bytearray(msgs[m].pack(mav, force_mavlink1=True))
        else:
            raw = bytearray(msgs[m].pack(mav))
        if rng.random() < 0.05:
            raw[int(rng.integers(1, len(raw)))] ^= 0x10
        out += bytes(raw)
    if rng.random() < 0.03:  # an unknown message id
        out += bytes([0xFD, 4, 0, 0, 0, 1, 1, 0x99, 0x99, 0x09, 1, 2, 3, 4, 0, 0])
    return out


@pytest.mark.parametrize("column_wise_from", [0, record.COLUMN_WISE_FROM_BYTES])
def test_stamped_is_per_packet(column_wise_from: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(record, "COLUMN_WISE_FROM_BYTES", column_wise_from)
    rng = np.random.default_rng(8)
    fast, ref = SimStamp(), SimStamp()
    seen = 0
    for chunk in range(40):
        datagrams = [_timed(rng, chunk * 100) if rng.random() < 0.8 else _datagram(rng)
                     for _ in range(int(rng.integers(0, 40)))]
        want = [(ref(p), p) for d in datagrams for p in split_packets(d)]
        assert fast.stamped(datagrams) == want
        assert fast.latest_ms == ref.latest_ms
        seen += len(want)
    assert seen > 1500 and ref.latest_ms > 3000
