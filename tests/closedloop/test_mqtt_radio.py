"""The MQTT radio flown closed loop through a real mosquitto (tests/mosquitto.py).

- lockstep, no loss: the flight over MQTT equals the fdm radio's (positions within 1 cm at
  every sample), no neighbour ever timed out, and what the agents and `fsitl run --mqtt`'s
  bridge publish follows the schema files;
- the broker killed mid-flight (speedup) and started again: nobody crashes, every vehicle
  stays GUIDED, the formation stays clear of r_min, the agents reconnect and hear each other
  again (at the end the formation has the shape of the same flight without an outage);
- the same in lockstep: each agent waits for each silent neighbour once, not at every tick,
  and the flight runs to its end.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from gcs_tools.metrics import all_pairs, pair_distances
from gcs_tools.ports import free_udp_port
from gcs_tools.tlog import FlightLog
from scenarios import load_scenario
from scenarios.links import MODE_GUIDED
from scenarios.mqtt import SCHEMA_DIR
from tests.closedloop.proc_tools import REPO_ROOT, Lines
from tests.flights import SHIPPED_FLIGHT_S, SharedFlights
from tests.mosquitto import Mosquitto, Subscriber, free_tcp_port

pytestmark = [pytest.mark.closedloop, pytest.mark.mqtt]
# 160 lockstep periods, each waiting for the neighbours' states through the broker (the slow
# part of this file: MQTT lockstep runs far slower than the fdm radio's)
LOCKSTEP_FLIGHT_S = 8.0
PAPER_FLIGHT_S = SHIPPED_FLIGHT_S["paper_three_drones"]


def _fdm_radio_flight(shared_flights: SharedFlights) -> FlightLog:
    """The same scenario flown lockstep on the fdm's radio: the session's longer flight
    (tests/flights.py), whose first seconds are the shorter flights'. Fetched before any
    Subscriber thread runs: a flight not flown yet forks its processes here."""
    result = shared_flights.get("paper_three_drones", PAPER_FLIGHT_S)
    return FlightLog.load(result.tlog, load_scenario("paper_three_drones").home)


def _positions(flight: FlightLog) -> dict[int, np.ndarray]:
    return {s: np.column_stack([v.position.time_s, v.position.local_m()])
            for s, v in flight.vehicles.items()}


def _run(out: Path, *extra: str, duration_s: float = LOCKSTEP_FLIGHT_S,
         timeout_s: float = 600) -> None:
    # a child process, not gcs_tools.run.fly here: fly forks with a preexec_fn, which is not
    # safe while this process runs the subscriber's thread
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_tools", "run", "paper_three_drones", "--duration",
         f"{duration_s:g}", "--out", str(out), "--no-report", *extra],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _fly_through_outage(mosquitto: Mosquitto, out: Path, duration_s: float, kill_at_s: float,
                        down_wall_s: float, extra: tuple[str, ...], *,
                        under_way_timeout_s: float, exit_timeout_s: float,
                        after_restart: Callable[[], None] | None = None) -> None:
    """`fsitl run` over the MQTT radio, the broker killed once the flight passes
    ``kill_at_s`` and started again ``down_wall_s`` later; the run must end with 0."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs_tools", "run", "paper_three_drones", "--duration",
         f"{duration_s:g}", "--radio", "mqtt", "--broker", mosquitto.address, "--out",
         str(out), "--no-report", *extra],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL, text=True)
    lines = Lines(proc)
    try:
        with Subscriber(mosquitto.port, "fsitl/+/state") as sub:
            sub.wait(lambda: any(json.loads(p)["time_s"] >= kill_at_s
                                 for _, _, p in sub.snapshot()), under_way_timeout_s,
                     "the flight under way")
        mosquitto.kill()
        time.sleep(down_wall_s)  # the outage itself: wall time is what is being tested
        mosquitto.start()
        if after_restart is not None:
            after_restart()
        assert proc.wait(timeout=exit_timeout_s) == 0, lines.rest()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_lockstep_flight_over_mqtt_equals_the_fdm_radios(mosquitto: Mosquitto, tmp_path: Path,
                                                         shared_flights: SharedFlights) -> None:
    scenario = load_scenario("paper_three_drones")
    udp = _fdm_radio_flight(shared_flights)
    with Subscriber(mosquitto.port, "fsitl/#") as sub:
        _run(tmp_path / "mqtt", "--radio", "mqtt", "--broker", mosquitto.address,
             "--mqtt", mosquitto.address)
        got = sub.snapshot()
    assert (tmp_path / "mqtt" / "logs" / "mqtt-bridge.log").exists()
    a = _positions(udp)
    b = _positions(FlightLog.load(tmp_path / "mqtt" / "flight.tlog", scenario.home))
    assert sorted(a) == sorted(b) == [1, 2, 3]
    for s in a:
        # the fdm radio's flight for as long as the MQTT one: its samples up to 15 s
        a[s] = a[s][a[s][:, 0] <= LOCKSTEP_FLIGHT_S - 0.05]
        assert a[s].shape == b[s].shape and len(a[s]) >= 10 * LOCKSTEP_FLIGHT_S
        assert np.array_equal(a[s][:, 0], b[s][:, 0])  # the same sample times
        worst = float(np.max(np.linalg.norm(a[s][:, 1:] - b[s][:, 1:], axis=1)))
        assert worst <= 0.01, f"sysid {s}: {worst:.4f} m apart"
    logs = "\n".join(p.read_text() for p in (tmp_path / "mqtt" / "logs").glob("agent*.log"))
    assert "without waiting" not in logs  # no neighbour ever timed out: the run waited
    # what went over the broker: the agents' radio (20 Hz) and the bridge's feed
    schemas = {k: json.loads((SCHEMA_DIR / f"{k}.schema.json").read_text())
               for k in ("state", "event", "swarm", "online")}
    by_source: dict[str, int] = {}
    for _, topic, payload in got:
        leaf = topic.rsplit("/", 1)[-1]
        doc = json.loads(payload)
        jsonschema.validate(doc, schemas[leaf])
        if leaf == "state":
            by_source[doc["source"]] = by_source.get(doc["source"], 0) + 1
    assert by_source["agent"] >= 3 * 20 * LOCKSTEP_FLIGHT_S * 0.9
    assert by_source["bridge"] >= 3 * 2 * LOCKSTEP_FLIGHT_S * 0.9


def test_broker_killed_mid_flight_agents_fly_on_guided_and_rejoin(
        mosquitto: Mosquitto, tmp_path: Path, shared_flights: SharedFlights) -> None:
    duration_s, kill_at_s, down_wall_s = 40.0, 10.0, 3.0
    out = tmp_path / "run"
    reference = _fdm_radio_flight(shared_flights)
    assert duration_s <= PAPER_FLIGHT_S

    def every_agent_publishes_again() -> None:
        with Subscriber(mosquitto.port, "fsitl/+/state") as after:
            after.wait(lambda: {json.loads(p)["sysid"] for _, _, p in after.snapshot()}
                       == {1, 2, 3}, 30, "every agent publishing again")

    _fly_through_outage(mosquitto, out, duration_s, kill_at_s, down_wall_s,
                        ("--speedup", "2", "--gcs", f"127.0.0.1:{free_udp_port()}"),
                        under_way_timeout_s=120, exit_timeout_s=240,
                        after_restart=every_agent_publishes_again)
    scenario = load_scenario("paper_three_drones")
    flight = FlightLog.load(out / "flight.tlog", scenario.home)
    assert sorted(flight.vehicles) == [1, 2, 3]
    _all_guided_after_engaging(flight)
    assert min(v.last_time_s for v in flight.vehicles.values()) >= duration_s - 1.0
    logs = {p.stem: p.read_text() for p in (out / "logs").glob("agent*.log")}
    for name, text in logs.items():
        assert "neighbours go stale" in text and "radio: reconnected" in text, (name, text)
    # the outage in simulation time: from the last state before the kill to the reconnection
    t, d = _pair_distances(flight)
    assert float(d[t >= 5.0].min()) > scenario.apf.r_min_m  # clear of r_min throughout
    # back in formation: the shape the same flight takes without an outage (the paper's
    # triangle settles at about 3.9 / 3.9 / 4.8 m, not at its 4 m: it is a compromise), the
    # reference's same 3 s of flight
    t_ref, d_ref = _pair_distances(reference)
    end = d[t >= duration_s - 3.0].mean(axis=0)
    end_ref = d_ref[(t_ref >= duration_s - 3.0) & (t_ref <= t[-1])].mean(axis=0)
    assert np.all(np.abs(end - end_ref) <= 0.25), (end, end_ref)


def _pair_distances(flight: FlightLog) -> tuple[np.ndarray, np.ndarray]:
    """Times of vehicle 1's samples and the (T, 3) distances 1-2, 1-3, 2-3 at them."""
    t = flight.vehicles[1].position.time_s
    pos = np.stack([np.column_stack([np.interp(t, v.position.time_s, c)
                                     for c in (v.position.x_m, v.position.y_m,
                                               v.position.alt_m)])
                    for v in (flight.vehicles[s] for s in (1, 2, 3))], axis=1)
    ii, jj = all_pairs(3)
    return t, pair_distances(pos, ii, jj)


def _all_guided_after_engaging(flight: FlightLog) -> None:
    for s, v in flight.vehicles.items():
        hb = v.heartbeat
        engaged = hb.time_s >= hb.time_s[np.argmax(hb.mode == MODE_GUIDED)]
        assert np.all(hb.mode[engaged] == MODE_GUIDED), f"sysid {s} left GUIDED"


def test_broker_killed_in_lockstep_costs_one_wait_and_the_flight_ends(
        mosquitto: Mosquitto, tmp_path: Path) -> None:
    # The agents' reconnect attempts come 0.5, 1.5, 3.5 s after the kill (back-off 0.5, 1,
    # 2 s), and once a wait has timed out (1 s) lockstep flies on at the UDP pace, ~8
    # simulated s per wall s on an idle machine: a 3 s outage (reconnect at 3.5 s) let the
    # 14 s left end before the reconnection. Down 1.1 s, longer than the wait, the
    # reconnection comes at 1.5 s, about 4 simulated s later.
    duration_s, kill_at_s, down_wall_s = 20.0, 6.0, 1.1
    out = tmp_path / "run"
    _fly_through_outage(mosquitto, out, duration_s, kill_at_s, down_wall_s, (),
                        under_way_timeout_s=300, exit_timeout_s=600)
    flight = FlightLog.load(out / "flight.tlog", load_scenario("paper_three_drones").home)
    assert min(v.last_time_s for v in flight.vehicles.values()) >= duration_s - 1.0
    _all_guided_after_engaging(flight)
    for log in (out / "logs").glob("agent*.log"):
        text = log.read_text()
        # one wait per silent neighbour, then flying on (two when the broker died between
        # one neighbour's state of a tick and the other's)
        waited = [int(x) for m in re.findall(r"no state of sysid ([\d, ]+) for", text)
                  for x in m.split(",")]
        assert waited and len(waited) == len(set(waited)), text
        assert "neighbours go stale" in text and "radio: reconnected" in text, text


def test_run_without_a_broker_names_it_and_exits_1(tmp_path: Path) -> None:
    port = free_tcp_port()  # nothing listens there
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_tools", "run", "--duration", "2", "--radio", "mqtt",
         "--broker", f"127.0.0.1:{port}", "--out", str(tmp_path / "run"), "--no-report"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f"MQTT broker 127.0.0.1:{port} not reachable within 10 s" in proc.stderr
    assert "failed (exit 1)" in proc.stderr and "Traceback" not in proc.stderr
    assert "within 60 s" not in proc.stderr  # nobody blamed for a deadline never reached
