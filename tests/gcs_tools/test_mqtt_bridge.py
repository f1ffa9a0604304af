"""`fsitl mqtt-bridge` against a real mosquitto on a free port (tests/mosquitto.py), fed by
scripted vehicles over real UDP: payloads against the schema files, presence and its last
will, and a broker restart mid-run."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
from mavlink_vehicle import ScriptedVehicle

from gcs_tools.ports import free_udp_port
from scenarios.links import MODE_FAILSAFE, MODE_GUIDED
from scenarios.mqtt import SCHEMA_DIR
from tests.closedloop.proc_tools import Lines
from tests.mosquitto import Mosquitto, Subscriber

pytestmark = pytest.mark.mqtt
SCHEMAS = {name: json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())
           for name in ("state", "event", "swarm", "online")}


def _bridge(udp_port: int, broker: Mosquitto, *extra: str) -> tuple[subprocess.Popen[str], Lines]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs_tools", "mqtt-bridge", "--listen", f"127.0.0.1:{udp_port}",
         "--broker", broker.address, "--prefix", "t", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    return proc, Lines(proc)


def _stop(proc: subprocess.Popen[str], lines: Lines) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    proc.wait(timeout=10)
    return lines.rest()


def _payloads(sub: Subscriber, topic: str) -> list[dict[str, object]]:
    return [json.loads(p) for _, t, p in sub.snapshot() if t == topic]


def test_feed_payloads_follow_the_schema_files(mosquitto: Mosquitto, tmp_path: Path) -> None:
    udp = free_udp_port()
    vehicles = {s: ScriptedVehicle(s) for s in (1, 2, 3)}
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with Subscriber(mosquitto.port, "t/#") as sub:
        proc, lines = _bridge(udp, mosquitto, "--rate", "10", "--raw", "--types", "HEARTBEAT",
                              "--scenario", "paper_three_drones")
        try:
            lines.wait_for("swarm: connected", 30)
            for k in range(61):  # 3 s of a scripted flight at 20 Hz; 1 -> FAILSAFE at 2 s
                t = k * 0.05
                for s, v in vehicles.items():
                    mode = (MODE_FAILSAFE if s == 1 and t >= 2.0 else MODE_GUIDED)
                    sender.sendto(v.tick(t, (18.0 * t, {1: 0.0, 2: 4.0, 3: 9.5}[s], 100.0),
                                         heartbeat_mode=mode if k % 20 == 0 else None),
                                  ("127.0.0.1", udp))
                if k == 40:
                    sender.sendto(vehicles[1].statustext("FAILSAFE on: setpoint stream lost"),
                                  ("127.0.0.1", udp))
                time.sleep(0.005)
            sub.wait(lambda: any(p["time_s"] == 3.0 for p in _payloads(sub, "t/3/state")), 20,
                     "the last state of sysid 3")
        finally:
            out = _stop(proc, lines)
            sender.close()
        sub.wait(lambda: any(p["online"] is False for p in _payloads(sub, "t/1/online")), 10,
                 f"online false after the bridge stopped; it said: {out}")
        got = sub.snapshot()
    assert proc.returncode == 0, out
    kinds: dict[str, int] = {}
    for _, topic, payload in got:
        leaf = topic.rsplit("/", 1)[-1]
        kind = leaf if leaf in SCHEMAS else "raw"
        kinds[kind] = kinds.get(kind, 0) + 1
        if kind != "raw":
            jsonschema.validate(json.loads(payload), SCHEMAS[kind])
    assert set(kinds) == {"state", "event", "swarm", "online", "raw"}, kinds
    times = [p["time_s"] for p in _payloads(sub, "t/1/state")]
    assert times == [round(0.1 * k, 10) for k in range(31)]  # --rate 10 of sim time
    last = _payloads(sub, "t/2/state")[-1]
    assert last["x_m"] == pytest.approx(54.0, abs=1e-3) and last["y_m"] == pytest.approx(4.0)
    assert last["lat_deg"] == pytest.approx(30.0 + 54.0 / 110_852.0, abs=2e-6)
    events = _payloads(sub, "t/1/event")
    assert [(e["kind"], e["time_s"]) for e in events] == [
        ("mode", 0.0), ("mode", 2.0), ("failsafe", 2.0), ("statustext", 2.0)]
    assert events[2]["failsafe"] is True and events[3]["text"].startswith("FAILSAFE on")
    swarm = _payloads(sub, "t/swarm")[-1]
    assert swarm["count"] == 3 and swarm["min_pair"] == [1, 2]
    assert swarm["min_separation_m"] == pytest.approx(4.0, abs=1e-3)
    assert swarm["formation_error_rms_m"] is not None
    assert [p["online"] for p in _payloads(sub, "t/1/online")] == [True, False]
    assert "t/1/HEARTBEAT" in {t for _, t, _ in got} and "t/1/ATTITUDE" not in {
        t for _, t, _ in got}


def test_a_killed_bridge_goes_offline_by_its_last_will(mosquitto: Mosquitto) -> None:
    udp = free_udp_port()
    v = ScriptedVehicle(7)
    with Subscriber(mosquitto.port, "t/+/online") as sub:
        proc, lines = _bridge(udp, mosquitto)
        try:
            lines.wait_for("swarm: connected", 30)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
                sender.sendto(v.tick(0.0, (0.0, 0.0, 100.0)), ("127.0.0.1", udp))
            sub.wait(lambda: _payloads(sub, "t/7/online"), 10, "online true")
            proc.kill()
            proc.wait(timeout=5)
            sub.wait(lambda: len(_payloads(sub, "t/7/online")) == 2, 10, "the last will")
        finally:
            _stop(proc, lines)
    first, will = _payloads(sub, "t/7/online")
    assert first["online"] is True
    assert will == {"sysid": 7, "online": False, "reason": "bridge lost (last will)"}
    # retained: a subscriber arriving now learns the vehicle is offline
    with Subscriber(mosquitto.port, "t/7/online") as late:
        late.wait(lambda: late.snapshot(), 5, "the retained presence")
        assert json.loads(late.snapshot()[0][2])["online"] is False


def test_broker_restart_loses_only_what_was_published_while_it_was_down(
        mosquitto: Mosquitto) -> None:
    udp = free_udp_port()
    v = ScriptedVehicle(1)
    sent: list[tuple[float, float]] = []  # (wall, sim time) of each tick sent
    frames = 0
    stop = threading.Event()

    def pump() -> None:
        nonlocal frames
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            k = 0
            while not stop.is_set():
                t = round(k * 0.05, 3)
                sender.sendto(v.tick(t, (18.0 * t, 0.0, 100.0)), ("127.0.0.1", udp))
                sent.append((time.monotonic(), t))
                frames += 4
                k += 1
                time.sleep(0.02)

    with Subscriber(mosquitto.port, "t/1/state") as sub:
        proc, lines = _bridge(udp, mosquitto, "--rate", "20")
        thread = threading.Thread(target=pump, daemon=True)
        try:
            lines.wait_for("swarm: connected", 30)
            thread.start()
            sub.wait(lambda: len(sub.snapshot()) >= 40, 20, "states before the outage")
            killed_wall = time.monotonic()
            mosquitto.kill()
            lines.wait_for("sysid 1: broker", 20)  # the bridge noticed, and waits its backoff
            mosquitto.start()
            sub.wait(lambda: sub.subscriptions >= 2, 10, "the test's subscriber back")
            lines.wait_for(f"sysid 1: connected to {mosquitto.address} (connection 2)", 20)
            back_wall = time.monotonic()
            n_back = len(sub.snapshot())
            sub.wait(lambda: len(sub.snapshot()) >= n_back + 40, 20, "states after the restart")
        finally:
            stop.set()
            thread.join(timeout=5)
            out = _stop(proc, lines)
    assert proc.returncode == 0, out
    got = sorted({json.loads(p)["time_s"] for _, _, p in sub.snapshot()})
    wall_of = dict((t, w) for w, t in sent)
    missing = [t for _, t in sent if t not in set(got) and t <= got[-1]]
    assert missing, "the outage lost nothing: the broker was not down"
    # one contiguous gap, and only ticks sent between the kill and the reconnection
    gap = [t for _, t in sent if missing[0] <= t <= missing[-1]]
    assert gap == missing, "messages lost outside one contiguous outage"
    assert wall_of[missing[0]] >= killed_wall - 0.5
    assert wall_of[missing[-1]] <= back_wall + 0.5
    # the bridge read every MAVLink frame meanwhile: it never stopped reading the link
    stats = re.search(r"(\d+) received, (\d+) published, (\d+) dropped", out)
    assert stats is not None, out
    assert int(stats.group(1)) == frames
    assert int(stats.group(3)) > 0
