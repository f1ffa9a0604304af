"""fdm.radio: edge fan-out, seeded loss, latency in control periods, packet contents."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import fields

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm import telemetry as tm
from fdm.radio import (
    Radio,
    encode_global_positions,
    packets_from_telemetry,
    radio_edges,
    radio_for,
)
from scenarios import load_scenario
from scenarios.links import CONTROL_PERIOD_S

from .conftest import bind_block

COMPLETE_3 = [(i, j) for i in (1, 2, 3) for j in (1, 2, 3) if i != j]


def _packets(sysids: list[int], t_s: float) -> dict[int, bytes]:
    n = len(sysids)
    return encode_global_positions(
        sysids,
        t_s,
        lat_deg=np.full(n, 30.0) + 1e-5 * np.arange(n),
        lon_deg=np.full(n, 120.0),
        alt_msl_m=np.full(n, 499.0),
        relative_alt_m=np.full(n, 499.0),
        velocity_ned_mps=np.tile([18.0, 0.5, -1.0], (n, 1)),
        heading_rad=np.zeros(n),
    )


def _decode(packet: bytes) -> mavlink2.MAVLink_message:
    msgs = mavlink2.MAVLink(None).parse_buffer(packet)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


def test_loss_zero_delivers_every_edge_exactly_once() -> None:
    radio = Radio(COMPLETE_3, loss=0.0, latency_s=0.0, seed=1)
    packets = _packets([1, 2, 3], 0.0)
    radio.submit(0.0, packets)
    out = radio.due(0.0)
    got = sorted((to, _decode(p).get_srcSystem()) for to, p in out)
    assert got == sorted(COMPLETE_3)
    assert radio.due(CONTROL_PERIOD_S) == []  # nothing is delivered twice
    assert (radio.stats.submitted, radio.stats.delivered, radio.stats.dropped) == (6, 6, 0)


def test_packets_decode_as_global_position_int_from_source() -> None:
    radio = Radio([(1, 3)], loss=0.0, latency_s=0.0, seed=0)
    radio.submit(12.35, _packets([1, 2, 3], 12.35))
    [(to, packet)] = radio.due(12.35)
    msg = _decode(packet)
    assert to == 1
    assert msg.get_type() == "GLOBAL_POSITION_INT"
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (3, 1)
    assert packet[0] == 0xFD  # MAVLink 2 framing
    assert msg.time_boot_ms == 12350
    assert msg.lat == round((30.0 + 2e-5) * 1e7) and msg.lon == 1_200_000_000
    assert (msg.alt, msg.relative_alt) == (499_000, 499_000)
    assert (msg.vx, msg.vy, msg.vz) == (1800, 50, -100)
    assert msg.hdg == 0


def test_heading_wraps_into_centidegrees() -> None:
    packets = encode_global_positions(
        [7, 8],
        0.0,
        np.zeros(2),
        np.zeros(2),
        np.zeros(2),
        np.zeros(2),
        np.zeros((2, 3)),
        np.array([-math.pi / 2, 2 * math.pi - 1e-9]),
    )
    assert _decode(packets[7]).hdg == 27000
    assert _decode(packets[8]).hdg == 0


def test_loss_rate_within_binomial_bound() -> None:
    p, periods = 0.3, 2000
    radio = Radio(COMPLETE_3, loss=p, latency_s=0.0, seed=42)
    packets = _packets([1, 2, 3], 0.0)
    for k in range(periods):
        radio.submit(k * CONTROL_PERIOD_S, packets)
    n = periods * len(COMPLETE_3)
    delivered = len(radio.due(periods * CONTROL_PERIOD_S))
    dropped = n - delivered
    sigma = math.sqrt(n * p * (1 - p))
    assert abs(dropped - n * p) < 5 * sigma
    assert radio.stats.dropped == dropped and radio.stats.delivered == delivered


def test_loss_one_drops_all() -> None:
    radio = Radio(COMPLETE_3, loss=1.0, latency_s=0.0, seed=0)
    radio.submit(0.0, _packets([1, 2, 3], 0.0))
    assert radio.due(1.0) == []
    assert radio.stats.dropped == 6


@pytest.mark.parametrize(("latency_s", "periods"), [(0.0, 0), (0.05, 1), (0.1, 2), (0.12, 3)])
def test_latency_delays_by_whole_control_periods(latency_s: float, periods: int) -> None:
    radio = Radio([(2, 1)], loss=0.0, latency_s=latency_s, seed=0)
    t0 = 3 * CONTROL_PERIOD_S  # a non-zero start exercises float sums of the period
    radio.submit(t0, _packets([1], t0))
    arrivals = [k for k in range(6) if radio.due(t0 + k * CONTROL_PERIOD_S)]
    assert arrivals == [periods]


def test_same_seed_same_drops_other_seed_differs() -> None:
    def pattern(seed: int) -> list[list[int]]:
        radio = Radio(COMPLETE_3, loss=0.5, latency_s=0.0, seed=seed)
        packets = _packets([1, 2, 3], 0.0)
        seen = []
        for k in range(50):
            radio.submit(k * CONTROL_PERIOD_S, packets)
            seen.append(sorted(to * 10 + _decode(p).get_srcSystem()
                               for to, p in radio.due(k * CONTROL_PERIOD_S)))
        return seen

    assert pattern(7) == pattern(7)
    assert pattern(7) != pattern(8)


def test_missing_source_packet_is_not_relayed() -> None:
    radio = Radio(COMPLETE_3, loss=0.0, latency_s=0.0, seed=0)
    radio.submit(0.0, _packets([1], 0.0))  # only vehicle 1 has a state this period
    out = radio.due(0.0)
    assert sorted(to for to, _ in out) == [2, 3]
    assert radio.stats.submitted == 2


@pytest.mark.parametrize(("loss", "latency_s"), [(-0.1, 0.0), (1.5, 0.0), (0.0, -1.0),
                                                  (float("nan"), 0.0), (0.0, float("inf"))])
def test_rejects_bad_parameters(loss: float, latency_s: float) -> None:
    with pytest.raises(ValueError, match="radio"):
        Radio(COMPLETE_3, loss=loss, latency_s=latency_s, seed=0)


def test_radio_edges_follow_the_scenario_topology() -> None:
    scen = load_scenario("paper_three_drones")
    assert sorted(radio_edges(scen)) == sorted(COMPLETE_3)
    radio = radio_for(scen)
    assert (radio.loss, radio.latency_s, radio.seed) == (0.0, 0.0, scen.seed)
    overridden = radio_for(scen, loss=0.25, latency_ms=150.0)
    assert (overridden.loss, overridden.latency_s) == (0.25, 0.15)


def _telemetry(n: int) -> tm.FleetTelemetry:
    """A FleetTelemetry of n aircraft: zeros everywhere but a few position fields."""
    values: dict[str, object] = {}
    for f in fields(tm.FleetTelemetry):
        if f.type in ("int", int):
            values[f.name] = 0
        elif f.name in ("pos_ned_m", "vel_ned_mps", "vel_cms", "servo_us"):
            values[f.name] = np.zeros((n, 3), dtype=np.int64 if "_cms" in f.name else float)
        else:
            values[f.name] = np.zeros(n, dtype=np.int64 if "Int" in str(f.type) else float)
    tel = tm.FleetTelemetry(**values)  # type: ignore[arg-type]
    tel.time_boot_ms = 4250
    tel.lat_e7 = np.array([300_000_000 + k for k in range(n)], dtype=np.int64)
    tel.lon_e7 = np.full(n, 1_200_000_000, dtype=np.int64)
    tel.rel_alt_mm = np.full(n, 499_000, dtype=np.int64)
    tel.vel_cms = np.tile(np.array([1270, 1270, 0], dtype=np.int64), (n, 1))
    tel.hdg_cdeg = np.full(n, 4500, dtype=np.int64)
    return tel


def test_packets_from_telemetry_match_the_vehicle_fields() -> None:
    packets = packets_from_telemetry([1, 2, 3], _telemetry(3))
    for k, sysid in enumerate([1, 2, 3]):
        msg = _decode(packets[sysid])
        assert msg.get_type() == "GLOBAL_POSITION_INT"
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (sysid, 1)
        assert (msg.time_boot_ms, msg.lat, msg.relative_alt) == (4250, 300_000_000 + k, 499_000)
        assert (msg.vx, msg.vy, msg.hdg) == (1270, 1270, 4500)


def test_fdm_relays_every_neighbour_state_each_period_to_agent_links() -> None:
    """End to end through the real fdm: agent 1's link gets 2's and 3's state every 50 ms."""
    base, socks = bind_block(3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        proc = subprocess.Popen(
            [sys.executable, "-m", "fdm", "paper_three_drones", "--speedup", "4",
             "--gcs", f"127.0.0.1:{gcs.getsockname()[1]}", "--agent-base-port", str(base),
             "--loss", "0"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
        )  # fmt: skip
        try:
            relayed: dict[int, list[int]] = {2: [], 3: []}
            parser = mavlink2.MAVLink(None)
            sock = socks[0]
            sock.settimeout(0.2)
            deadline = time.monotonic() + 20
            # until 2 s of simulation time has been relayed from both neighbours
            while min((v[-1] if v else 0) for v in relayed.values()) < 2000:
                assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
                assert time.monotonic() < deadline, "no relayed states on agent 1's link"
                try:
                    data = sock.recv(65535)
                except TimeoutError:
                    continue
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_srcSystem() != 1:
                        relayed[msg.get_srcSystem()].append(msg.time_boot_ms)
        finally:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
            for s in socks:
                s.close()
    period_ms = round(CONTROL_PERIOD_S * 1000)
    for j, times in relayed.items():
        # one per control period, no gaps (loss 0), no repeats, stamped on the period grid
        assert all(t % period_ms == 0 for t in times), (j, times[:10])
        steps = np.diff(times)
        assert steps.size > 30 and np.all(steps == period_ms), (j, sorted(set(steps.tolist())))


def test_latency_keeps_the_sample_time_not_the_delivery_time() -> None:
    """A late state says how old it is: the agent propagates it by that age."""
    radio = Radio([(2, 1)], loss=0.0, latency_s=0.2, seed=0)
    t0 = 12.35
    radio.submit(t0, _packets([1], t0))
    assert radio.due(t0 + 0.15) == []
    (to_sysid, packet), = radio.due(t0 + 0.2)
    assert to_sysid == 2 and _decode(packet).time_boot_ms == 12350
