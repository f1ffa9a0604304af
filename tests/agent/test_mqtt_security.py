"""Securing the MQTT radio (issue 26), without a flight.

- the state signature's checks, one by one (scenarios/mqtt_auth.py);
- no neighbour table holds a sample dated past its hearer's clock, by every path a sample
  takes in: the fdm/UDP radio's GLOBAL_POSITION_INT, a host's shared columns, the MQTT radio;
- a real mosquitto locked down as the README says (TLS only, password file, ACL): a client
  without credentials, with a wrong password, in plain TCP or trusting another CA is refused;
  agent 3's states on agent 1's topic reach no one; two MqttRadios with their own
  credentials (one with a client certificate) hear each other's signed states through it;
- bad CLI input (missing CA or credentials file, bad radio key) is exit 2 and one line.
"""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from agent.mqtt_radio import MqttRadio, attach, own_state
from agent.neighbours import LOCKSTEP_AHEAD_S, HostNeighbours, NeighbourTable
from agent.process import Agent, AgentConfig
from scenarios import load_scenario
from scenarios.mqtt import VehicleState, state_topic
from scenarios.mqtt_auth import StateCheck, StateSigner, Verdict, derive_radio_key
from scenarios.mqtt_session import BrokerAddress, MqttAuth, MqttSettings, parse_broker
from tests.closedloop.proc_tools import REPO_ROOT
from tests.mosquitto import SecureMosquitto, Subscriber, acl_text, wait_readable

KEY = bytes(range(32))
TOPIC = state_topic("fsitl", 2)


def _state(sysid: int = 2, time_s: float = 10.0, **kw: object) -> VehicleState:
    return VehicleState.model_validate({
        "sysid": sysid, "source": "agent", "time_s": time_s, "lat_deg": 30.0, "lon_deg": 120.0,
        "alt_m": 50.0, "x_m": 1.0, "y_m": 2.0, "local_alt_m": 50.0, "vel_ned_mps": (18, 0, 0),
        "roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 0.0, "airspeed_mps": 18.0,
        "mode": "GUIDED", "armed": True, "failsafe": False} | kw)


def test_each_check_of_a_signed_state() -> None:
    signer, check = StateSigner(KEY), StateCheck(KEY)
    first = signer.sign(TOPIC, _state())
    assert check.check(TOPIC, first, 11.0)[0] is Verdict.OK
    assert check.check(TOPIC, first, 11.0)[0] is Verdict.REPLAYED  # the same bytes again
    ok, state = check.check(TOPIC, signer.sign(TOPIC, _state(time_s=10.05)), 11.0)
    assert ok is Verdict.OK and state is not None and state.time_s == 10.05
    assert check.check(TOPIC, _state().to_json(), 11.0)[0] is Verdict.UNSIGNED
    wrong = StateSigner(bytes(32)).sign(TOPIC, _state(time_s=10.1))
    assert check.check(TOPIC, wrong, 11.0)[0] is Verdict.BAD_TAG
    tampered = signer.sign(TOPIC, _state(time_s=10.1)).replace(b'"x_m":1.0', b'"x_m":9.0')
    assert check.check(TOPIC, tampered, 11.0)[0] is Verdict.BAD_TAG
    moved = signer.sign(state_topic("fsitl", 3), _state(time_s=10.1))  # 2's state, 3's topic
    assert check.check(TOPIC, moved, 11.0)[0] is Verdict.BAD_TAG
    # an insider's state dated past the clock, with a counter far ahead: dropped, and its
    # counter not recorded, so the genuine states after it are no "replays"
    insider = StateSigner(KEY)
    insider._counter[2] = 2**62
    assert check.check(TOPIC, insider.sign(TOPIC, _state(time_s=99.0)), 11.0)[0] \
        is Verdict.FUTURE
    assert check.check(TOPIC, signer.sign(TOPIC, _state(time_s=10.2)), 11.0)[0] is Verdict.OK
    assert check.check(TOPIC, b"{" * 5000, 11.0)[0] is Verdict.OVERSIZED
    # a sysid that is not its topic's, and what is not a state at all, signed or not
    other = signer.sign(TOPIC, _state(sysid=3, time_s=10.3))
    assert check.check(TOPIC, other, 11.0)[0] is Verdict.WRONG_TOPIC
    nan = _state(time_s=10.3).to_json().replace(b'"x_m":1.0', b'"x_m":NaN')
    assert StateCheck(None).check(TOPIC, nan, 11.0)[0] is Verdict.INVALID
    assert StateCheck(None).check(TOPIC, b"{not json", 11.0)[0] is Verdict.INVALID
    # the bridge's feed shares the topic: not the radio's
    bridge = signer.sign(TOPIC, _state(source="bridge", time_s=10.4))
    assert check.check(TOPIC, bridge, 11.0)[0] is Verdict.OTHERS
    feed = _state(source="bridge", time_s=10.4).to_json()  # the bridge signs nothing
    assert check.check(TOPIC, feed, 11.0)[0] is Verdict.OTHERS
    # the control: with the checks off, the forgery passes
    off = StateCheck(KEY, enabled=False)
    assert off.check(TOPIC, _state().to_json(), 11.0)[0] is Verdict.OK
    # a key derived from a MAVLink signing key is another key
    assert derive_radio_key(KEY) != KEY and len(derive_radio_key(KEY)) == 32


def test_a_restarted_sender_is_newer_than_its_previous_life() -> None:
    check = StateCheck(KEY)
    assert check.check(TOPIC, StateSigner(KEY).sign(TOPIC, _state()), 11.0)[0] is Verdict.OK
    time.sleep(0.001)
    again = StateSigner(KEY).sign(TOPIC, _state(time_s=10.05))  # counters start at the clock
    assert check.check(TOPIC, again, 11.0)[0] is Verdict.OK


def _sample() -> tuple[np.ndarray, np.ndarray]:
    return np.array([1.0, 2.0, -50.0]), np.array([18.0, 0.0, 0.0])


def test_no_table_holds_a_sample_from_the_future() -> None:
    pos, vel = _sample()
    table = NeighbourTable(clock_s=10.0, max_ahead_s=LOCKSTEP_AHEAD_S)
    table.update(2, 10.05, pos, vel)  # one tick ahead: a neighbour's next tick, genuine
    table.update(2, 1e6, pos, vel)  # far ahead: would hide every later genuine state
    table.update_many([2, 3], np.array([10.2, 10.0]), np.stack([pos, pos]),
                      np.stack([vel, vel]))
    assert table.future == 2
    assert list(table.ids) == [2, 3] and list(table.t_s) == [10.05, 10.0]
    table.clock_s = 10.05
    table.update(2, 10.1, pos, vel)  # the genuine next one is taken
    assert table.t_s[0] == 10.1
    # a host's shared columns: each table by its own clock
    a = NeighbourTable(clock_s=5.0, max_ahead_s=LOCKSTEP_AHEAD_S)
    b = NeighbourTable(clock_s=9.0, max_ahead_s=LOCKSTEP_AHEAD_S)
    host = HostNeighbours([a, b])
    host.rows_from(np.array([3, 3]), np.array([9000, 9000]), np.stack([pos, pos]),
                   np.stack([vel, vel]))
    host.queue(a, [0])
    host.queue(b, [1])
    host.flush()
    assert (a.future, list(a.ids), b.future, list(b.ids)) == (1, [], 0, [3])


def _gpi(sysid: int, time_boot_ms: int) -> mavlink.MAVLink_message:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    msg = mavlink.MAVLink_global_position_int_message(
        time_boot_ms, 300_093_511, 1_200_441_873, 500_508, 1_000, 1_273, 1_271, -23, 4_500)
    return mavlink.MAVLink(None).parse_buffer(bytes(msg.pack(mav)))[0]


def _agent(sysid: int, lockstep: bool = True) -> Agent:
    return Agent(AgentConfig(scenario=load_scenario("paper_three_drones"), sysid=sysid,
                             port=0, lockstep=lockstep))


def test_the_udp_radios_future_state_is_dropped_and_counted() -> None:
    agent = _agent(1)
    try:
        agent.handle(_gpi(1, 12_350))  # its own state: its clock is 12.35 s
        agent.handle(_gpi(2, 12_400))  # a neighbour one tick ahead (its next tick)
        agent.handle(_gpi(2, 3_600_000))  # an hour ahead, as a forged relay would be
        agent.handle(_gpi(2, 12_450))  # two ticks: more than lockstep allows
        nb = agent.neighbours
        assert list(nb.ids) == [2] and nb.t_s[0] == 12_400 * 1e-3 and nb.future == 2
        agent.handle(_gpi(1, 12_400))
        agent.handle(_gpi(2, 12_450))  # genuine, once the clock moved: not blocked
        assert nb.t_s[0] == 12_450 * 1e-3
        assert '"neighbour_future": 2' in agent.summary()
    finally:
        agent.link.close()


def test_parse_broker_forms() -> None:
    assert parse_broker("h:1") == BrokerAddress("h", 1, False)
    assert parse_broker("mqtt://h") == BrokerAddress("h", 1883, False)
    assert parse_broker("mqtts://h") == BrokerAddress("h", 8883, True)
    assert parse_broker("mqtts://h:9") == BrokerAddress("h", 9, True)
    assert str(parse_broker("mqtts://h:9")) == "mqtts://h:9" and str(parse_broker("h:1")) == "h:1"
    with pytest.raises(ValueError, match="scheme"):
        parse_broker("ws://h:1")


# -- a locked-down broker ------------------------------------------------------------------
USERS = {"agent1": "pw-one", "agent3": "pw-three", "bridge": "pw-bridge", "watch": "pw-watch"}


@pytest.fixture
def secure_broker(tmp_path: Path) -> SecureMosquitto:
    broker = SecureMosquitto(tmp_path, USERS, acl_text("fsitl", {"agent1": [1], "agent3": [3]},
                                                       bridge="bridge", watcher="watch"))
    broker.start()
    yield broker  # type: ignore[misc]
    broker.stop()


def _settings(broker: SecureMosquitto, user: str | None, password: str | None = None, *,
              ca: bool = True, tls: bool = True, cert: bool = False) -> MqttSettings:
    port = broker.cert_port if cert else broker.port
    return MqttSettings(BrokerAddress("127.0.0.1", port, tls), MqttAuth(
        tls=tls, ca_file=broker.certs["ca.crt"] if ca else None,
        cert_file=broker.certs["client.crt"] if cert else None,
        key_file=broker.certs["client.key"] if cert else None, username=user,
        password=USERS.get(user or "") if password is None else password))


def _connect_error(settings: MqttSettings) -> str | None:
    import aiomqtt

    async def go() -> str | None:
        try:
            async with settings.client(f"probe-{os.getpid()}", keepalive=5):
                return None
        except aiomqtt.MqttError as err:
            return str(err)

    return asyncio.run(go())


@pytest.mark.mqtt
def test_a_locked_down_broker_refuses_strangers(secure_broker: SecureMosquitto) -> None:
    assert _connect_error(_settings(secure_broker, "agent1")) is None  # the control
    refused = {
        "no credentials": _settings(secure_broker, None),
        "wrong password": _settings(secure_broker, "agent1", "guess"),
        "plain TCP": _settings(secure_broker, "agent1", tls=False),
        "another CA (the system's)": _settings(secure_broker, "agent1", ca=False),
    }
    for why, settings in refused.items():
        err = _connect_error(settings)
        assert err is not None, f"{why}: connected"
    no_creds = _connect_error(refused["no credentials"])
    assert no_creds is not None and "authori" in no_creds.lower()


@pytest.mark.mqtt
def test_acl_agent_3_cannot_publish_agent_1s_state(secure_broker: SecureMosquitto) -> None:
    watch = _settings(secure_broker, "watch")
    with Subscriber(secure_broker.port, "fsitl/#", watch) as sub:
        async def publish() -> None:
            async with _settings(secure_broker, "agent3").client("agent3") as client:
                # mosquitto drops an ACL-denied publish silently (MQTT 3.1.1 has no reason
                # code for it): what shows is that no one receives it. QoS 1, the same
                # connection: were the forgery delivered, it would arrive before the control.
                await client.publish("fsitl/1/state", _state(sysid=1).to_json(), qos=1)
                await client.publish("fsitl/3/state", _state(sysid=3).to_json(), qos=1)

        asyncio.run(publish())
        sub.wait(lambda: any(t == "fsitl/3/state" for _, t, _ in sub.snapshot()), 10.0,
                 "agent 3's own state")
        topics = [t for _, t, _ in sub.snapshot()]
    assert topics == ["fsitl/3/state"]
    # and the bridge's user may publish the feed topics only
    async def bridge() -> None:
        async with _settings(secure_broker, "bridge").client("bridge") as client:
            await client.publish("fsitl/1/command", b"{}", qos=1)  # not a feed topic
            await client.publish("fsitl/swarm", b"{}", qos=1)

    with Subscriber(secure_broker.port, "fsitl/#", watch) as sub:
        asyncio.run(bridge())
        sub.wait(lambda: len(sub.snapshot()) >= 1, 10.0, "the bridge's swarm message")
        topics = [t for _, t, _ in sub.snapshot()]
    assert topics == ["fsitl/swarm"]


@pytest.mark.mqtt
def test_radios_with_credentials_and_a_client_certificate_hear_signed_states(
        secure_broker: SecureMosquitto) -> None:
    sender, hearer = _agent(3, lockstep=False), _agent(1, lockstep=False)
    tx = MqttRadio(_settings(secure_broker, "agent3", cert=True), "fsitl", set(), "tx", key=KEY)
    rx = MqttRadio(_settings(secure_broker, "agent1"), "fsitl", {3}, "rx", key=KEY)
    try:
        tx.start(10.0)
        rx.start(10.0)
        attach([hearer], rx)
        hearer.handle(_gpi(1, 12_350))
        rx.after_pass([hearer])
        sender.handle(_gpi(3, 12_350))
        state = own_state(sender)
        assert state is not None
        tx.publish(state)
        wait_readable(rx.fileno())
        rx.deliver([hearer])
        assert list(hearer.neighbours.ids) == [3] and hearer.neighbours.t_s[0] == 12.35
        assert rx.stats.received == 1 and rx.stats.unsigned == rx.stats.bad_tag == 0
        assert '"signed": true' in rx.summary_line()
    finally:
        tx.close()
        rx.close()
        sender.link.close()
        hearer.link.close()


# -- bad CLI input: exit 2, one line, no traceback ------------------------------------------
def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=120, env={**os.environ, **(env or {})})


@pytest.mark.parametrize(("args", "env", "names"), [
    (["-m", "agent", "--id", "1", "--radio", "mqtt", "--mqtt-ca", "/nonexistent/ca.pem"], {},
     "--mqtt-ca /nonexistent/ca.pem"),
    (["-m", "agent", "--id", "1", "--radio", "mqtt", "--radio-key-file", "/nonexistent/k"],
     {}, "radio key file /nonexistent/k"),
    (["-m", "agent", "--id", "1", "--radio", "mqtt", "--radio-key", "zz"], {},
     "radio key must be hexadecimal"),
    (["-m", "agent", "--id", "1", "--radio", "mqtt"], {"FSITL_RADIO_KEY": "abc"},
     "$FSITL_RADIO_KEY"),
    (["-m", "agent", "--id", "1", "--radio", "mqtt", "--mqtt-credentials-file",
      "/nonexistent/c"], {}, "--mqtt-credentials-file /nonexistent/c"),
    (["-m", "gcs_tools", "mqtt-bridge", "--mqtt-ca", "/nonexistent/ca.pem"], {},
     "--mqtt-ca /nonexistent/ca.pem"),
    (["-m", "gcs_tools", "run", "--radio", "mqtt", "--mqtt-key", "/nonexistent/k.pem"], {},
     "--mqtt-key /nonexistent/k.pem"),
    (["-m", "gcs_tools", "run", "--radio", "fdm", "--radio-key", "00" * 32], {},
     "--radio mqtt only"),
])
def test_bad_security_input_exits_2_with_one_line(args: list[str], env: dict[str, str],
                                                  names: str) -> None:
    proc = _cli(*args, env=env)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert names in last, proc.stderr


def test_a_pem_that_is_no_certificate_is_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "ca.pem"
    bad.write_text("not a certificate\n")
    proc = _cli("-m", "gcs_tools", "mqtt-bridge", "--mqtt-ca", str(bad))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "MQTT TLS files" in proc.stderr.strip().splitlines()[-1]


def test_no_sample_bound_is_finite_by_default() -> None:
    agent = _agent(1, lockstep=False)
    try:
        assert math.isfinite(agent.neighbours.max_ahead_s)
    finally:
        agent.link.close()
