"""The MQTT radio (agent.mqtt_radio): the lockstep gate's rule, and states through a real
mosquitto landing in the neighbour table exactly as the fdm radio's GLOBAL_POSITION_INT does."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from agent.mqtt_radio import LockstepGate, MqttRadio, RadioError, attach, own_state
from agent.process import Agent, AgentConfig
from scenarios import load_scenario
from scenarios.mqtt import VehicleState, state_topic
from tests.mosquitto import Mosquitto, free_tcp_port, wait_readable


def test_gate_waits_for_each_neighbours_tick_state_then_for_its_timeout() -> None:
    gate = LockstepGate(1, frozenset({2, 3}), wait_s=1.0)
    assert not gate.ready(100, {2: 100}, now_wall=10.0)  # 3 not in yet
    assert not gate.ready(100, {2: 100, 3: 50}, now_wall=10.5)  # 3's state is older
    assert gate.ready(100, {2: 100, 3: 100}, now_wall=10.6)
    # tick 150: 3 silent; the wait counts from the tick's first call
    assert not gate.ready(150, {2: 150, 3: 100}, now_wall=20.0)
    assert not gate.ready(150, {2: 150, 3: 100}, now_wall=20.99)
    assert gate.ready(150, {2: 150, 3: 100}, now_wall=21.0)
    assert gate.absent == {3}
    # an absent neighbour is not waited for: the next tick needs only 2
    assert gate.ready(200, {2: 200, 3: 100}, now_wall=21.1)
    assert not gate.ready(250, {2: 200, 3: 100}, now_wall=21.2)  # but 2 still is
    gate.heard(3)  # 3 is back: waited for again
    assert not gate.ready(300, {2: 300, 3: 250}, now_wall=22.0)
    assert gate.ready(300, {2: 300, 3: 300}, now_wall=22.1)


def test_gate_waits_longer_for_a_neighbour_never_heard_its_host_may_be_starting() -> None:
    gate = LockstepGate(1, frozenset({2, 3}), wait_s=1.0, start_wait_s=30.0)
    # tick 0: 3 never heard (its host still loading): the start wait, not the loss wait
    assert not gate.ready(0, {2: 0}, now_wall=100.0)
    assert not gate.ready(0, {2: 0}, now_wall=101.5)
    assert gate.deadline_wall() == 130.0
    assert gate.ready(0, {2: 0, 3: 0}, now_wall=104.0)
    # once heard, its silence is a loss: the one-second wait
    assert not gate.ready(50, {2: 50, 3: 0}, now_wall=105.0)
    assert gate.deadline_wall() == 106.0
    assert gate.ready(50, {2: 50, 3: 0}, now_wall=106.0) and gate.absent == {3}
    # a neighbour never heard at all is given up after the start wait, then not waited for
    late = LockstepGate(1, frozenset({2}), wait_s=1.0, start_wait_s=30.0)
    assert not late.ready(0, {}, now_wall=0.0)
    assert not late.ready(0, {}, now_wall=29.9)
    assert late.ready(0, {}, now_wall=30.0) and late.absent == {2}
    assert late.ready(50, {}, now_wall=30.1)


def _gpi(sysid: int) -> mavlink.MAVLink_message:
    """A GLOBAL_POSITION_INT of ``sysid`` at t = 12.35 s (a hearer's own one sets its clock:
    no table takes a sample dated past it, agent/neighbours.py)."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    msg = mavlink.MAVLink_global_position_int_message(
        12_350, 300_093_511, 1_200_441_873, 500_508, 1_000, 1_273, 1_271, -23, 4_500)
    return mavlink.MAVLink(None).parse_buffer(bytes(msg.pack(mav)))[0]


def _agent(sysid: int) -> Agent:
    return Agent(AgentConfig(scenario=load_scenario("paper_three_drones"), sysid=sysid, port=0))


@pytest.mark.mqtt
def test_a_state_through_the_broker_is_the_link_radios_state_bit_for_bit(
        mosquitto: Mosquitto) -> None:
    sender, via_mqtt, via_link = _agent(2), _agent(1), _agent(1)
    assert 2 in via_mqtt.hears
    broker = ("127.0.0.1", mosquitto.port)
    radio_tx = MqttRadio(broker, "t", set(), name="tx")
    radio_rx = MqttRadio(broker, "t", {2}, name="rx")
    try:
        radio_tx.start(10.0)
        radio_rx.start(10.0)
        attach([via_mqtt], radio_rx)
        for hearer in (via_mqtt, via_link):
            hearer.handle(_gpi(1))  # their own clock: 12.35 s
        radio_rx.after_pass([via_mqtt])  # the host's clock, which the radio dates states by
        msg = _gpi(2)
        sender.handle(msg)
        via_link.handle(msg)  # the fdm radio's path: a GLOBAL_POSITION_INT of sysid 2
        via_mqtt.handle(msg)  # a stray relayed one is ignored once the MQTT radio is attached
        assert len(via_mqtt.neighbours.ids) == 0
        state = own_state(sender)
        assert state is not None and state.sysid == 2 and state.source == "agent"
        radio_tx.publish(state)
        wait_readable(radio_rx.fileno())
        radio_rx.deliver([via_mqtt])
        a, b = via_mqtt.neighbours, via_link.neighbours
        assert list(a.ids) == list(b.ids) == [2]
        assert np.array_equal(a.t_s, b.t_s)
        assert np.array_equal(a.pos_ned_m, b.pos_ned_m)  # bit-identical, not just close
        assert np.array_equal(a.vel_ned_mps, b.vel_ned_mps)
        assert radio_rx.stats.received == 1 and radio_rx.stats.bad == 0
    finally:
        radio_tx.close()
        radio_rx.close()
        for agent in (sender, via_mqtt, via_link):
            agent.link.close()


@pytest.mark.mqtt
def test_bad_payloads_and_the_bridges_states_are_not_delivered(mosquitto: Mosquitto) -> None:
    import aiomqtt

    radio = MqttRadio(("127.0.0.1", mosquitto.port), "t", {2, 3}, name="rx")
    agent = _agent(1)
    try:
        radio.start(10.0)
        attach([agent], radio)
        agent.handle(_gpi(1))
        radio.after_pass([agent])
        good = VehicleState.model_validate_json(_state_json(3))

        async def send() -> None:
            async with aiomqtt.Client("127.0.0.1", mosquitto.port) as client:
                await client.publish(state_topic("t", 2), b"{not json")
                await client.publish(state_topic("t", 2), good.to_json())  # sysid 3 on 2's topic
                await client.publish(state_topic("t", 3), bridge.to_json())  # not the radio's
                await client.publish(state_topic("t", 3), good.to_json())

        bridge = good.model_copy(update={"source": "bridge", "time_s": 99.0})
        asyncio.run(send())
        deadline = time.monotonic() + 10
        while radio.stats.received + radio.stats.bad < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        radio.deliver([agent])
        assert (radio.stats.bad, radio.stats.others, radio.stats.received) == (2, 1, 1)
        assert agent.neighbours.t_s[0] == good.time_s
        assert list(agent.neighbours.ids) == [3]
    finally:
        radio.close()
        agent.link.close()


def _state_json(sysid: int) -> bytes:
    sender = _agent(sysid)
    try:
        sender.handle(_gpi(sysid))
        state = own_state(sender)
        assert state is not None
        return state.to_json()
    finally:
        sender.link.close()


def test_no_broker_is_a_clear_error_within_the_timeout() -> None:
    port = free_tcp_port()  # nothing listens there
    radio = MqttRadio(("127.0.0.1", port), "t", {2}, name="rx")
    t0 = time.monotonic()
    with pytest.raises(RadioError, match=f"127.0.0.1:{port} not reachable within 1 s"):
        radio.start(1.0)
    assert time.monotonic() - t0 < 5.0
