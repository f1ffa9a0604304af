"""The leader's agent reads its mission from its vehicle and flies it (agent/process.py).

A pymavlink GCS uploads a new mission on the GCS link while the formation flies; the leader's
agent downloads it (MISSION_CURRENT's mission_id changed) and turns onto it, and reports its
leg with MISSION_SET_CURRENT. (1) the agent in this process against an fdm process (speedup:
the agent's state is inspected directly); (2) `fsitl run` in lockstep with the GCS link
forwarded to the test, the leader's track read back from the recorded tlog.
"""

from __future__ import annotations

import contextlib
import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from agent.process import same_mission
from gcs_tools.tlog import FlightLog, read_tlog
from scenarios import load_scenario
from scenarios import mission_items as mi
from scenarios.frames import geodetic_to_local
from scenarios.route import Route
from tests.closedloop.proc_tools import agent_against_fdm
from tests.fdm.conftest import REPO_ROOT, MavClient

pytestmark = pytest.mark.closedloop

M = mavlink2
SC = load_scenario("paper_three_drones")  # leader flies north-east (45 deg), 3 drones
NEW_COURSE_RAD = math.radians(135.0)  # the uploaded mission's first leg: south-east
NEW_FIRST_ITEM_SEQ = 2  # WP0, DO_CHANGE_SPEED, WP1 (leg 0 flies to WP1), WP2


def _gcs() -> MavClient:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return MavClient(sock)


def _leader_local(gcs: MavClient) -> np.ndarray:
    gpi = gcs.wait_type("GLOBAL_POSITION_INT", 1)
    lla = np.array([[gpi.lat * 1e-7, gpi.lon * 1e-7, gpi.alt * 1e-3]])
    return np.asarray(geodetic_to_local(lla, SC.home)).reshape(3)


def _new_route(start_local: np.ndarray) -> Route:
    """From where the leader is, 1.5 km south-east at 19 m/s, then 1.5 km north-east."""
    p0 = np.array([start_local[0], start_local[1], 499.0])
    d1 = 1500.0 * np.array([math.cos(NEW_COURSE_RAD), math.sin(NEW_COURSE_RAD), 0.0])
    d2 = 1500.0 * np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0])
    return Route(np.stack([p0, p0 + d1, p0 + d1 + d2]), np.array([math.nan, 19.0, math.nan]))


def _upload(gcs: MavClient, route: Route) -> list[mi.MissionItem]:
    items = mi.encode(route, SC.home)
    assert items[NEW_FIRST_ITEM_SEQ].command == M.MAV_CMD_NAV_WAYPOINT
    reply = gcs.upload_mission(1, items, 10.0)
    assert reply.type == M.MAV_MISSION_ACCEPTED
    return items


def _course_error_rad(v_north: float, v_east: float, course_rad: float) -> float:
    return abs(math.remainder(math.atan2(v_east, v_north) - course_rad, math.tau))


def _wait_for(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_leader_agent_switches_to_an_uploaded_mission(tmp_path: Path) -> None:
    gcs = _gcs()
    with contextlib.closing(gcs.sock), agent_against_fdm(
            tmp_path, gcs.sock.getsockname()[1], speedup=4, heartbeat_timeout_s=2.0) as agent:
        # The initial download equals the scenario's route: the tracker is left alone.
        _wait_for(lambda: agent.mission.downloads >= 1 and agent.guidance.tracker is not None,
                  20.0, "the initial download")
        scenario_route = Route.from_scenario(SC)
        assert agent.mission.route is not None
        assert same_mission(agent.mission.route, scenario_route)
        assert agent.mission_switches == 0
        tracker = agent.guidance.tracker
        assert tracker is not None and tracker.route == scenario_route
        # leg 0 flies to the route's second waypoint: item 1 (no speed items)
        gcs.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.get_srcSystem() == 1
                 and m.seq == 1, 10.0, "MISSION_CURRENT seq 1")

        items = _upload(gcs, _new_route(_leader_local(gcs)))
        _wait_for(lambda: agent.mission_switches == 1, 20.0, "the switch to the upload")
        _wait_for(lambda: agent.guidance.tracker is not None, 5.0, "the new tracker")
        tracker = agent.guidance.tracker
        assert tracker is not None and tracker.leg == 0
        assert tracker.route.end == "hold"
        assert same_mission(tracker.route, mi.decode(items, SC.home))
        gcs.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.get_srcSystem() == 1
                 and m.seq == NEW_FIRST_ITEM_SEQ and mi.mission_id_of(m) == mi.mission_id(items),
                 10.0, f"MISSION_CURRENT seq {NEW_FIRST_ITEM_SEQ} of the new mission")

        def heads_down_the_new_leg() -> bool:
            sp = agent.last_setpoint
            return sp is not None and _course_error_rad(
                sp[1][0], sp[1][1], NEW_COURSE_RAD) < math.radians(30.0)

        # from 90 deg off: the turn-rate-limited command swings onto the new leg
        _wait_for(heads_down_the_new_leg, 20.0, "a command along the new first leg")
        assert agent.guidance.tracker is not None and agent.guidance.tracker.leg == 0


# The leader turns onto the new first leg at the formation's turn rate (0.15 rad/s for the
# article's slotless formation: a 120 m radius, so it ends ~120 m off the new line, which the
# line law closes in ~20 s): 45 s leaves it time to settle on the line.
FLIGHT_S = 45.0
UPLOAD_AT_S = 4.0


def test_lockstep_flight_leader_turns_onto_an_uploaded_mission(tmp_path: Path) -> None:
    gcs = _gcs()
    out = tmp_path / "run"
    log = (tmp_path / "run.log").open("wb")
    run = subprocess.Popen(
        [sys.executable, "-m", "gcs_tools", "run", "paper_three_drones", "--duration",
         f"{FLIGHT_S:g}", "--out", str(out), "--no-report", "--gcs",
         f"127.0.0.1:{gcs.sock.getsockname()[1]}"],
        stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    try:
        # In lockstep the GCS link is served while the fdm waits for its agents: an upload
        # lands between ticks, at whatever simulation time it arrives.
        gcs.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 1
                 and m.time_boot_ms >= UPLOAD_AT_S * 1000, 60.0, "the flight under way")
        start = _leader_local(gcs)
        items = _upload(gcs, _new_route(start))
        uploaded_at_s = gcs.sim_time_s
        assert uploaded_at_s < FLIGHT_S - 20.0, "the upload came too late to see the turn"
        rc = run.wait(timeout=180)
        assert rc == 0, (tmp_path / "run.log").read_text(errors="replace")
    finally:
        if run.poll() is None:
            run.terminate()
            run.wait(timeout=10)
        log.close()
        gcs.sock.close()

    flight = FlightLog.load(out / "flight.tlog", SC.home)
    pos = flight.vehicles[1].position
    t = pos.time_s - pos.time_s[0]
    xy = np.stack([pos.x_m, pos.y_m], axis=1)

    def course_rad(t0: float, t1: float) -> float:
        i, j = np.searchsorted(t, [t0, t1])
        d = xy[min(j, len(t) - 1)] - xy[i]
        return math.atan2(float(d[1]), float(d[0]))

    # before the upload along the scenario's route (north-east), at the end along the new leg
    assert abs(math.remainder(course_rad(1.0, UPLOAD_AT_S - 1.0) - math.pi / 4,
                              math.tau)) < math.radians(5.0)
    assert abs(math.remainder(course_rad(t[-1] - 5.0, t[-1]) - NEW_COURSE_RAD,
                              math.tau)) < math.radians(10.0)
    # and on its line: cross-track from the new first leg's line within 15 m
    leg = np.array([math.cos(NEW_COURSE_RAD), math.sin(NEW_COURSE_RAD)])
    rel = xy[-1] - start[:2]
    assert abs(float(leg[0] * rel[1] - leg[1] * rel[0])) < 15.0
    # the vehicle reports the leader's leg: item 2 of the uploaded mission
    last_current = None
    for _, msg in read_tlog(out / "flight.tlog"):
        if msg.get_type() == "MISSION_CURRENT" and msg.get_srcSystem() == 1:
            last_current = msg
    assert last_current is not None
    assert mi.mission_id_of(last_current) == mi.mission_id(items)
    assert last_current.seq == NEW_FIRST_ITEM_SEQ
