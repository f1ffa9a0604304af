"""TlogWriter / read_tlog / FlightLog: framing, tolerance, parsed series."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from conftest import N_TICKS
from gcs_synth import heartbeat, pack

from gcs_tools.tlog import FlightLog, TlogWriter, read_tlog, split_packets
from scenarios.links import SIM_EPOCH_US


def test_writer_format_is_big_endian_stamp_plus_packet(tmp_path: Path) -> None:
    p = tmp_path / "a.tlog"
    pkt = heartbeat(7)
    with TlogWriter(p) as w:
        w.write(123456789, pkt)
    data = p.read_bytes()
    assert struct.unpack(">Q", data[:8])[0] == 123456789
    assert data[8:] == pkt


def test_read_back_and_truncated_tail(tmp_path: Path) -> None:
    p = tmp_path / "b.tlog"
    with TlogWriter(p) as w:
        for k in range(5):
            w.write(SIM_EPOCH_US + k, heartbeat(k + 1))
    full = p.read_bytes()
    p.write_bytes(full[:-5])  # last packet cut mid-way, as a SIGKILL would
    got = list(read_tlog(p))
    assert [ts - SIM_EPOCH_US for ts, _ in got] == [0, 1, 2, 3]
    assert [m.get_srcSystem() for _, m in got] == [1, 2, 3, 4]


def test_corrupt_record_skipped(tmp_path: Path) -> None:
    p = tmp_path / "c.tlog"
    with TlogWriter(p) as w:
        for k in range(3):
            w.write(k, heartbeat(k + 1))
    data = bytearray(p.read_bytes())
    rec = len(data) // 3
    data[rec + 8 + 12] ^= 0xFF  # break the middle packet's payload -> CRC fails
    p.write_bytes(bytes(data))
    assert [m.get_srcSystem() for _, m in read_tlog(p)] == [1, 3]


def test_split_packets_handles_concatenation_and_garbage() -> None:
    a, b = heartbeat(1), heartbeat(2)
    assert split_packets(a + b) == [a, b]
    assert split_packets(b"\x00junk") == [b"\x00junk"]


def test_writer_rejects_bad_interval(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="flush_interval_s"):
        TlogWriter(tmp_path / "x.tlog", flush_interval_s=0)


def test_flightlog_series(known_tlog: Path, scenario: object) -> None:
    flight = FlightLog.load(known_tlog, scenario.home)  # type: ignore[attr-defined]
    assert flight.sysids == [1, 2, 3]
    v1 = flight.vehicles[1]
    assert len(v1.position.time_s) == N_TICKS
    assert v1.position.time_s[-1] == pytest.approx(20.0)
    np.testing.assert_allclose(v1.position.x_m, 1.8 * np.arange(N_TICKS), atol=0.02)
    np.testing.assert_allclose(v1.position.y_m, 1.0, atol=0.02)
    np.testing.assert_allclose(v1.position.alt_m, 100.0, atol=0.01)
    np.testing.assert_allclose(v1.servo.aileron, 0.2)
    np.testing.assert_allclose(v1.servo.throttle, 0.5)
    np.testing.assert_allclose(v1.hud.airspeed_mps, 18.0)
    np.testing.assert_allclose(v1.nav.nav_pitch_rad, np.radians(2.0), rtol=1e-6)
    assert bool(v1.heartbeat.armed.all()) and not bool(v1.heartbeat.failsafe.any())
    assert v1.message_counts["GLOBAL_POSITION_INT"] == N_TICKS
    assert v1.message_counts["HEARTBEAT"] == 21
    assert v1.messages == 5 * N_TICKS + 21


def test_gcs_heartbeats_are_not_vehicles(tmp_path: Path) -> None:
    p = tmp_path / "g.tlog"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    gcs = pack(255, lambda m: m.heartbeat_encode(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0))
    pos = pack(4, lambda m: m.global_position_int_encode(0, 300000000, 1200000000, 0, 0,
                                                          0, 0, 0, 0))
    with TlogWriter(p) as w:
        w.write(0, gcs)
        w.write(1, pos)
    flight = FlightLog.load(p)
    assert flight.sysids == [4]
    assert flight.home.lat_deg == pytest.approx(30.0)


def test_servo_time_usec_not_since_boot_falls_back(tmp_path: Path) -> None:
    """A sender that fills time_usec with truncated Unix time still lands on sim time."""
    p = tmp_path / "s.tlog"
    with TlogWriter(p) as w:
        for k in range(3):
            t_ms = 1000 + 100 * k
            stamp = SIM_EPOCH_US + t_ms * 1000
            w.write(stamp, _gpi(t_ms))
            w.write(stamp, _servo(stamp % (1 << 32)))
    servo = FlightLog.load(p).vehicles[1].servo
    np.testing.assert_allclose(servo.time_s, [1.0, 1.1, 1.2])


def _gpi(t_ms: int) -> bytes:
    return pack(1, lambda m: m.global_position_int_encode(t_ms, 300000000, 1200000000, 0, 0,
                                                           0, 0, 0, 0))


def _servo(time_usec: int) -> bytes:
    return pack(1, lambda m: m.servo_output_raw_encode(time_usec, 0, 1500, 1500, 1500, 0, 0,
                                                        0, 0, 0))
