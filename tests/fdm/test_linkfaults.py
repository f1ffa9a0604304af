"""Link faults on the agent -> vehicle links and setpoints that arrive out of order (issue 11).

The fault model is the radio's (fdm/radio.py), generalised with duplication and reordering:
seeded, and without them the same draws as before. In process, a real Sim (its sockets on
loopback) gets setpoints from a real UDP socket: latency moves a setpoint's effect by whole
control periods while the lockstep answer is taken on arrival, and a setpoint older than
the applied one (a duplicate overtaken, or reordered) is ignored and counted.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm.linkfaults import LinkFaults, UplinkFaults
from fdm.radio import Radio
from fdm.sim import Sim, SimConfig
from scenarios import load_scenario
from scenarios.links import MODE_GUIDED

from .conftest import bind_block, velocity_setpoint

EDGES = [(1, 2), (2, 1), (1, 3)]


def _deliveries(radio: Radio[int], ticks: int) -> list[list[tuple[int, int]]]:
    out = []
    for k in range(ticks):
        t = 0.05 * k
        radio.submit(t, {1: 10_000 + k, 2: 20_000 + k, 3: 30_000 + k})  # source, period
        out.append(radio.due(t))
    return out


def test_without_duplication_or_reordering_the_draws_are_the_radios_own() -> None:
    radio: Radio[int] = Radio(EDGES, loss=0.3, latency_s=0.1, seed=7)
    plain = [*_deliveries(radio, 200), radio.due(100.0)]
    again: Radio[int] = Radio(EDGES, loss=0.3, latency_s=0.1, seed=7, duplicate=0.0, jitter_s=0.0)
    assert plain == [*_deliveries(again, 200), again.due(100.0)]
    # with them, the loss draws are still the same: the same packets get through
    faulty: Radio[int] = Radio(EDGES, loss=0.3, latency_s=0.1, seed=7, duplicate=0.5, jitter_s=0.2)
    got = [*_deliveries(faulty, 200), faulty.due(100.0)]
    assert {p for tick in got for p in tick} == {p for tick in plain for p in tick}
    assert sum(map(len, got)) > sum(map(len, plain))  # and some twice


def test_duplication_and_reordering_are_seeded() -> None:
    def run(seed: int) -> tuple[list[list[tuple[int, int]]], Radio[int]]:
        radio: Radio[int] = Radio(EDGES, loss=0.0, latency_s=0.05, seed=seed, duplicate=0.3,
                                  jitter_s=0.15)
        return _deliveries(radio, 400), radio

    a, radio = run(3)
    b, _ = run(3)
    c, _ = run(4)
    assert a == b and a != c
    flat = [p for tick in a for p in tick]
    assert radio.stats.duplicated > 0.2 * radio.stats.submitted
    assert len(flat) + radio.in_flight == radio.stats.submitted + radio.stats.duplicated
    # reordered: on some edge a later packet arrives before an earlier one
    per_edge: dict[int, list[int]] = {}
    for to, packet in flat:
        per_edge.setdefault(to * 10 + packet // 10_000, []).append(packet)
    assert any(seq != sorted(seq) for seq in per_edge.values())
    # a packet is delivered no earlier than its latency, no later than latency + jitter
    for k, tick in enumerate(a):
        for _, packet in tick:
            sent_k = packet % 10_000
            assert 1 <= k - sent_k <= 1 + math.ceil(0.15 / 0.05)


def test_uplink_draws_once_per_period_whatever_arrives() -> None:
    faults = LinkFaults(loss=0.5)
    a: UplinkFaults[str] = UplinkFaults(faults, sysid=2, seed=11)
    b: UplinkFaults[str] = UplinkFaults(faults, sysid=2, seed=11)
    got_a, got_b = [], []
    for k in range(100):
        a.arrive(f"sp{k}")
        if k % 3 == 0:  # b also receives retried commands in some periods
            b.arrive(f"cmd{k}")
        b.arrive(f"sp{k}")
        got_a += [x for x in a.release(0.05 * k) if x.startswith("sp")]
        got_b += [x for x in b.release(0.05 * k) if x.startswith("sp")]
    assert got_a == got_b  # the same setpoints survive: draws do not depend on traffic
    assert 25 < len(got_a) < 75


# -- in process: a Sim on loopback and an agent's socket ------------------------------------
@pytest.fixture
def sim_factory() -> Iterator[object]:
    made: list[tuple[Sim, list[socket.socket]]] = []

    def make(faults: LinkFaults | None) -> tuple[Sim, socket.socket]:
        base, socks = bind_block(3)
        sim = Sim(SimConfig(scenario=load_scenario("paper_three_drones"), clock_mode="lockstep",
                            agent_base_port=base, gcs=("127.0.0.1", 9), link_faults=faults))
        made.append((sim, socks))
        for s in socks:
            s.settimeout(2.0)
        sim.core.set_mode(0, MODE_GUIDED, "test")
        sim._send_tick()  # the vehicles' first datagrams tell the agent socket their port
        return sim, socks[0]

    yield make
    for sim, socks in made:
        sim.close()
        for s in socks:
            s.close()


def _vehicle_port(agent: socket.socket) -> int:
    _, addr = agent.recvfrom(65535)
    return int(addr[1])


def _send(agent: socket.socket, port: int, *msgs: object) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    agent.sendto(b"".join(m.pack(mav) for m in msgs), ("127.0.0.1", port))  # type: ignore[attr-defined]


def _serve_until(sim: Sim, cond: object) -> None:
    for _ in range(200):
        sim.serve(0.01)
        if cond():  # type: ignore[operator]
            return
    raise AssertionError("the vehicle did not read the setpoint")


def _period(sim: Sim) -> None:
    for v in sim.vehicles:
        v.release_uplink()
    sim.core.step()


def test_latency_applies_a_setpoint_whole_periods_later(sim_factory: object) -> None:
    sim, agent = sim_factory(LinkFaults(latency_ms=100.0))  # type: ignore[operator]
    port = _vehicle_port(agent)
    t_ms = sim.core.time_boot_ms
    _send(agent, port, velocity_setpoint(1, t_ms, 0.0, 18.0, 0.0))  # east
    _serve_until(sim, lambda: sim.core.control.answer_ms[0] == t_ms)  # lockstep answer now
    east = math.pi / 2
    headings = []
    for _ in range(3):
        headings.append(float(sim.core.control.sp_heading_rad[0]))
        _period(sim)
    headings.append(float(sim.core.control.sp_heading_rad[0]))
    assert headings[0] != pytest.approx(east, abs=1e-3)
    assert headings[1] == headings[0]  # released at the end of period 0: not yet due
    assert headings[2] == headings[0]  # 50 ms later: not yet
    assert headings[3] == pytest.approx(east, abs=1e-9)  # 100 ms: applied


def test_an_older_setpoint_is_ignored_and_counted(sim_factory: object) -> None:
    sim, agent = sim_factory(None)  # type: ignore[operator]
    port = _vehicle_port(agent)
    rejected0 = int(sim.core.control.rejected_setpoints[0])
    t_ms = sim.core.time_boot_ms + 1000
    # the newer one first, then an older one (reordered), then a duplicate of the newer one
    _send(agent, port, velocity_setpoint(1, t_ms, 0.0, 18.0, 0.0),
          velocity_setpoint(1, t_ms - 50, 18.0, 0.0, 0.0),
          velocity_setpoint(1, t_ms, 0.0, 18.0, 0.0))
    _serve_until(sim, lambda: sim.core.control.rejected_setpoints[0] > rejected0)
    sim.serve(0.05)
    assert int(sim.core.control.rejected_setpoints[0]) == rejected0 + 1  # the older only
    assert float(sim.core.control.sp_heading_rad[0]) == pytest.approx(math.pi / 2)
    # another sender's clock is its own: its setpoint stamped earlier still applies
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    agent.sendto(velocity_setpoint(1, 5, 18.0, 0.0, 0.0).pack(mav), ("127.0.0.1", port))
    _serve_until(sim, lambda: abs(float(sim.core.control.sp_heading_rad[0])) < 1e-6)
    assert np.isclose(float(sim.core.control.sp_heading_rad[0]), 0.0)
