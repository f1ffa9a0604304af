"""The MQTT radio under attack (issue 26): real `fsitl run` flights, a real attacker process.

- The MQTT twin of tests/closedloop/test_signing.py: the signed agents fly the paper scenario
  in lockstep over a broker anyone may publish on, alone and while
  tests/closedloop/mqtt_attacker.py publishes, at a high rate, forged unsigned states
  (1.2 m ahead, one tick ahead: the issue's attack), states signed with another key, replays
  of captured genuine states, and genuine states dated 2 s ahead signed with the real key.
  Every GLOBAL_POSITION_INT of the two tlogs is identical, and every kind was dropped and
  counted (run.json). The control: the same attack with the checks off
  ($FSITL_TEST_RADIO_CHECKS_OFF=1) changes the flight.
- Bad input, flooded: oversized payloads, invalid JSON, NaN fields, a sysid not its topic's
  and unsigned copies, on every state topic during a realtime flight: all dropped and
  counted, no agent stops, the vehicles stay GUIDED, and the flight keeps >= 0.95 x real time.
- Through a locked-down broker (TLS only, password file, ACL: tests/mosquitto.py): `fsitl run
  --radio mqtt --mqtt` with a CA file and credentials in the environment; the agents'
  signed states and the bridge's feed flow, and no secret is on a command line.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from gcs_tools.ports import free_udp_port
from gcs_tools.tlog import read_tlog
from scenarios.links import MODE_GUIDED
from scenarios.modes import decode_heartbeat
from scenarios.mqtt_session import BrokerAddress, MqttAuth, MqttSettings
from tests.closedloop.proc_tools import FSITL, REPO_ROOT, live_pids_with, wait_until
from tests.mosquitto import Mosquitto, SecureMosquitto, Subscriber, acl_text

pytestmark = [pytest.mark.closedloop, pytest.mark.mqtt]

LOCKSTEP_S = "8"  # 160 lockstep ticks, each waiting for the neighbours' states via the broker
REALTIME_S = 12.0
ATTACK_RATE_HZ = "200"  # rounds a second: every kind for every sysid in each


def _fly(out: Path, broker: str, *extra: str, env: dict[str, str] | None = None,
         duration_s: str = LOCKSTEP_S) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*FSITL, "run", "paper_three_drones", "--duration", duration_s, "--radio", "mqtt",
         "--broker", broker, "--out", str(out), "--no-report", *extra],
        cwd=REPO_ROOT, stdout=(out.parent / f"{out.name}.out").open("wb"),
        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env={**os.environ, **(env or {})})


def _positions(out: Path) -> dict[tuple[int, int], tuple[int, ...]]:
    return {(msg.get_srcSystem(), msg.time_boot_ms): (msg.lat, msg.lon, msg.alt, msg.vx, msg.vy,
                                                      msg.vz, msg.hdg)
            for _, msg in read_tlog(out / "flight.tlog") if msg.get_type() == "GLOBAL_POSITION_INT"}


def _attacked(tmp: Path, name: str, broker: Mosquitto, key_file: Path, key: bytes | None,
              env: dict[str, str] | None = None, mode: str = "attack",
              extra: tuple[str, ...] = ("--lockstep",), duration_s: str = LOCKSTEP_S,
              during: Callable[[], None] | None = None) -> tuple[Path, dict[str, int]]:
    """A flight while the attacker runs; ``during``: what the test does meanwhile."""
    out = tmp / name
    run = _fly(out, broker.address, "--radio-key-file", str(key_file), *extra, env=env,
               duration_s=duration_s)
    stats_path = tmp / f"{name}-attack.json"
    attacker = subprocess.Popen(
        [sys.executable, "-m", "tests.closedloop.mqtt_attacker", "--broker", broker.address,
         "--mode", mode, "--rate", ATTACK_RATE_HZ, "--stats", str(stats_path)],
        cwd=REPO_ROOT, env={**os.environ, **({"FSITL_ATTACK_KEY": key.hex()} if key else {})},
        stdout=(tmp / f"{name}-attacker.out").open("wb"), stderr=subprocess.STDOUT)
    try:
        if during is not None:
            during()
        assert run.wait(timeout=900) == 0, (tmp / f"{name}.out").read_text()
    finally:
        attacker.send_signal(signal.SIGTERM)
        attacker.wait(timeout=10)
        if run.poll() is None:
            run.kill()
            run.wait()
    assert attacker.returncode == 0, (tmp / f"{name}-attacker.out").read_text()
    return out, json.loads(stats_path.read_text())


def _drops(out: Path) -> dict[str, int]:
    drops: dict[str, int] = json.loads((out / "run.json").read_text())["radio_drops"]
    return drops


def test_attacker_on_the_broker_changes_nothing_in_a_signed_lockstep_flight(
        mosquitto: Mosquitto, tmp_path: Path) -> None:
    key = os.urandom(32)
    key_file = tmp_path / "radio.key"
    key_file.write_text(key.hex())
    key_file.chmod(0o600)
    ref = _fly(tmp_path / "ref", mosquitto.address, "--lockstep", "--radio-key-file",
               str(key_file))
    assert ref.wait(timeout=900) == 0, (tmp_path / "ref.out").read_text()

    out, sent = _attacked(tmp_path, "attacked", mosquitto, key_file, key)
    print("attack:", sent)
    for kind in ("forged", "wrong_key", "replayed", "dated_ahead"):
        assert sent.get(kind, 0) > 300, (kind, sent)
    ref_pos, pos = _positions(tmp_path / "ref"), _positions(out)
    assert len(ref_pos) >= 3 * 8 * 10  # GLOBAL_POSITION_INT at 10 Hz on the GCS link
    assert pos == ref_pos  # the same flight, to the last bit of every position
    drops = _drops(out)
    print("dropped:", drops)
    assert drops["unsigned"] > 100 and drops["bad_tag"] > 100  # forged; wrong key, moved
    assert drops["replayed"] > 100 and drops["future"] > 100
    assert _drops(tmp_path / "ref") == dict.fromkeys(drops, 0)
    logs = "".join(p.read_text() for p in (out / "logs").glob("agent*.log"))
    assert "without waiting" not in logs  # no neighbour ever timed out: a lockstep flight

    # the control: the same attack with the checks off steers the formation
    off, _ = _attacked(tmp_path, "unchecked", mosquitto, key_file, key,
                       env={"FSITL_TEST_RADIO_CHECKS_OFF": "1"})
    off_pos = _positions(off)
    assert off_pos.keys() & ref_pos.keys()
    assert any(off_pos[k] != ref_pos[k] for k in off_pos.keys() & ref_pos.keys())


def _realtime_ratio(out: Path) -> float:
    """Simulated over wall seconds between the first and last GLOBAL_POSITION_INT of
    sysid 1 the recorder stamped (tlog timestamps: when the GCS link delivered them)."""
    stamps = [(ts, msg.time_boot_ms) for ts, msg in read_tlog(out / "flight.tlog")
              if msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == 1]
    (w0, t0), (w1, t1) = stamps[0], stamps[-1]
    return ((t1 - t0) * 1e-3) / ((w1 - w0) * 1e-6)


def test_a_flood_of_bad_states_is_dropped_and_the_flight_keeps_real_time(
        mosquitto: Mosquitto, tmp_path: Path) -> None:
    key = os.urandom(32)
    key_file = tmp_path / "radio.key"
    key_file.write_text(key.hex())
    gcs = f"127.0.0.1:{free_udp_port()}"  # the run's ground station: our fsitl monitor
    shown: list[str] = []

    def monitor() -> None:  # the counts, live, as a user sees them, once the flight is on
        tlog = tmp_path / "flooded" / "flight.tlog"
        wait_until(lambda: tlog.exists() and tlog.stat().st_size > 20_000, 120.0, "flying")
        proc = subprocess.run(
            [*FSITL, "monitor", "--listen", gcs, "--once", "3", "--mqtt", mosquitto.address,
             "--radio-key-file", str(key_file)], cwd=REPO_ROOT, capture_output=True,
            text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        shown.append(proc.stdout)

    out, sent = _attacked(tmp_path, "flooded", mosquitto, key_file, key, mode="flood",
                          extra=("--realtime", "--gcs", gcs), duration_s=f"{REALTIME_S:g}",
                          during=monitor)
    print(shown[0])
    rows = [line for line in shown[0].splitlines()
            if line.count("│") > 2 and line.split("│")[1].strip() in ("1", "2", "3")]
    assert len(rows) == 3, shown[0]
    for row in rows:  # uns/tag/rep/fut/bad: the flood's unsigned and bad ones, counted
        uns, tag, rep, fut, bad = map(int, row.split("│")[-2].strip().split("/"))
        assert uns > 0 and bad > 0 and tag == rep == fut == 0, row
    print("flood:", sent, "messages:", sum(sent.values()))
    # (the flooder, a Python process on a shared machine, reaches 500 to 3000 a second)
    assert sum(sent.values()) > 2000
    drops = _drops(out)
    print("dropped:", drops)
    for kind in ("oversized", "invalid", "wrong_topic", "unsigned"):
        assert drops[kind] > 100, (kind, drops)
    ratio = _realtime_ratio(out)
    print(f"realtime ratio under flood: {ratio:.3f}")
    assert ratio >= 0.95
    from scenarios.links import MODE_HOLD

    modes: dict[int, set[int | None]] = {}
    for _, msg in read_tlog(out / "flight.tlog"):
        if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
            modes.setdefault(msg.get_srcSystem(), set()).add(decode_heartbeat(
                msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status))
    for s in (1, 2, 3):  # HOLD until engaged, then GUIDED: never a failsafe (streams held)
        assert MODE_GUIDED in modes[s] and modes[s] <= {MODE_HOLD, MODE_GUIDED}, modes


def test_run_flies_through_a_locked_down_broker(tmp_path: Path) -> None:
    users = {"fsitl-run": "run-secret-pw", "watch": "watch-pw"}
    acl = acl_text("fsitl", {"fsitl-run": [1, 2, 3]}, watcher="watch")
    acl += "\nuser fsitl-run\n" + "".join(f"topic write fsitl/{t}\n" for t in
                                          ("+/event", "+/online", "swarm"))
    broker = SecureMosquitto(tmp_path, users, acl)
    broker.start()
    ca = broker.certs["ca.crt"]
    watch = MqttSettings(BrokerAddress("127.0.0.1", broker.port, True),
                         MqttAuth(tls=True, ca_file=ca, username="watch", password="watch-pw"))
    creds = tmp_path / "creds"
    creds.write_text("fsitl-run:run-secret-pw\n")
    creds.chmod(0o600)
    try:
        with Subscriber(broker.port, "fsitl/#", watch) as sub:
            out = tmp_path / "secure"
            run = _fly(out, broker.address, "--lockstep", "--mqtt-ca", str(ca),
                       "--mqtt-credentials-file", str(creds), "--mqtt", broker.address,
                       duration_s="4")
            scenario_yaml = str(out / "scenario.yaml")
            wait_until(lambda: len(live_pids_with(scenario_yaml)) >= 4, 120.0, "started")
            for pid in [*live_pids_with(scenario_yaml), run.pid]:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
                assert b"run-secret-pw" not in cmdline
            assert run.wait(timeout=600) == 0, (tmp_path / "secure.out").read_text()
            got = sub.snapshot()
    finally:
        broker.stop()
    states = [json.loads(p) for _, t, p in got if t.endswith("/state")]
    agents = [s for s in states if s["source"] == "agent"]
    assert {s["sysid"] for s in agents} == {1, 2, 3}
    assert all(len(s["tag"]) == 64 for s in agents)  # fsitl run's fresh key signs them
    assert {s["sysid"] for s in states if s["source"] == "bridge"} == {1, 2, 3}
    assert any(t == "fsitl/swarm" for _, t, _ in got)
    record = json.loads((out / "run.json").read_text())
    assert record["radio"]["key"] == "fresh for this run" and record["radio"]["tls"]
    assert record["radio_drops"]["unsigned"] == 0
