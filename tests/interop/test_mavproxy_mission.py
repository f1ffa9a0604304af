"""MAVProxy uploads a QGC WPL 110 file to an fdm vehicle (`wp load`) and reads it back.

MAVProxy 1.8.75 answers the vehicle's MISSION_REQUEST_INT with MISSION_ITEM_INT carrying the
file's frame (here 3, MAV_FRAME_GLOBAL_RELATIVE_ALT) and lat / lon truncated to 1e-7 deg
ints. The GCS link runs through the recording relay, so the fdm's own MISSION_ACK,
MISSION_ITEM_INT (of the `wp save` download), MISSION_CURRENT and SYS_STATUS are checked as
sent. Bad files (one item, a NaN altitude, an unknown frame) must be refused with the
matching MISSION_ACK error, counted (SYS_STATUS errors_count4) and leave the mission as it
was (MISSION_CURRENT.mission_id unchanged). MAVProxy is driven as in test_mavproxy.py.
"""

from __future__ import annotations

import math
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_tools.ports import free_udp_port
from scenarios import load_scenario
from scenarios import mission_items as mi
from scenarios.route import Route

from .conftest import FdmProcess, GcsRelay, wait_until
from .test_mavproxy import MAVPROXY, Console, start_mavproxy

pytestmark = [pytest.mark.interop, pytest.mark.timeout(180)]
M = mavlink2
SCENARIO = load_scenario("paper_three_drones")
HOME = SCENARIO.home


def _route() -> Route:
    pts = np.array([[1000.0, 4000.0, 480.0], [3000.0, 4200.0, 510.0], [3200.0, 6000.0, 495.5]])
    return Route(pts, np.array([math.nan, 21.0, math.nan]), "loiter", 150.0)


def _wpl(items: list[mi.MissionItem], path: Path, relative: bool = True) -> Path:
    """A QGC WPL 110 file of the items; position items in the relative-altitude frame."""
    local = {}
    route = _route()
    positions = [it for it in items if it.command in mi.POSITION_COMMANDS]
    for it, k in zip(positions, [0, 1, 2, 2][: len(positions)], strict=True):
        local[it.seq] = route.points_m[k, 2]
    lines = ["QGC WPL 110"]
    for it in items:
        frame, z = it.frame, it.z
        if relative and it.command in mi.POSITION_COMMANDS:
            frame, z = M.MAV_FRAME_GLOBAL_RELATIVE_ALT, local[it.seq]
        x = it.x / 1e7 if it.command in mi.POSITION_COMMANDS else it.x
        y = it.y / 1e7 if it.command in mi.POSITION_COMMANDS else it.y
        lines.append("\t".join(str(v) for v in (
            it.seq, it.current, frame, it.command, it.param1, it.param2, it.param3, it.param4,
            f"{x:.8f}", f"{y:.8f}", z, it.autocontinue)))
    path.write_text("\n".join(lines) + "\n")
    return path


class Session:
    def __init__(self, console: Console, relay: GcsRelay, fdm: FdmProcess) -> None:
        self.console, self.relay, self.fdm = console, relay, fdm

    def latest_after(self, msg_type: str, wall_s: float, timeout_s: float = 15.0,
                     pred: Callable[[mavlink2.MAVLink_message], bool] = lambda m: True,
                     ) -> mavlink2.MAVLink_message:
        found: list[mavlink2.MAVLink_message] = []

        def seen() -> bool:
            found[:] = [s.msg for s in self.relay.recent(1, msg_type)
                        if s.wall_s > wall_s and pred(s.msg)]
            return bool(found)

        wait_until(seen, timeout_s, f"{msg_type} from vehicle 1", self.fdm)
        return found[-1]

    def mission_id(self, after_wall_s: float) -> int | None:
        return mi.mission_id_of(self.latest_after("MISSION_CURRENT", after_wall_s))

    def load(self, path: Path) -> mavlink2.MAVLink_message:
        mark = time.monotonic()
        self.console.send(f"wp load {path}")
        return self.latest_after("MISSION_ACK", mark)


@pytest.fixture
def session(
    tmp_path: Path,
    start_fdm: Callable[..., FdmProcess],
    make_relay: Callable[..., GcsRelay],
    stop_process: Callable[[subprocess.Popen[bytes]], None],
) -> Session:
    if MAVPROXY is None:
        pytest.skip("mavproxy.py not on PATH")
    mp = start_mavproxy(tmp_path, stop_process, "--target-system=1")
    console, client_port = mp.console, mp.client_port
    gcs_port = free_udp_port()
    relay = make_relay(gcs_port, client_port)
    fdm = start_fdm(gcs_port=gcs_port)
    console.wait_for(r"Detected vehicle 1:1 on link", 30, fdm)
    return Session(console, relay, fdm)


def test_wp_load_then_download_gives_the_route(session: Session, tmp_path: Path) -> None:
    s = session
    start_id = s.mission_id(0.0)
    assert start_id == mi.mission_id(mi.encode(Route.from_scenario(SCENARIO), HOME))
    items = mi.encode(_route(), HOME)
    ack = s.load(_wpl(items, tmp_path / "mission.txt"))
    assert ack.type == M.MAV_MISSION_ACCEPTED
    s.console.wait_for(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 10, s.fdm)
    mark = time.monotonic()
    new_id = s.mission_id(mark)
    assert new_id not in (None, 0, start_id)

    # MAVProxy downloads it again (MISSION_REQUEST_LIST / _INT) and saves it
    saved = tmp_path / "saved.txt"
    s.console.send(f"wp save {saved}")
    s.console.wait_for(rf"Saved {len(items)} waypoints", 20, s.fdm)
    served_items = {x.msg.seq: mi.item_from_message(x.msg)
                    for x in s.relay.recent(1, "MISSION_ITEM_INT")}
    assert sorted(served_items) == list(range(len(items)))
    back = mi.decode([served_items[k] for k in range(len(items))], HOME)
    route = _route()
    # 1e-7 deg truncation by MAVProxy plus our rounding: within 2 cm
    np.testing.assert_allclose(back.points_m, route.points_m, rtol=0, atol=0.02)
    np.testing.assert_allclose(back.speeds_mps, route.speeds_mps, equal_nan=True)
    assert (back.end, back.loiter_radius_m) == ("loiter", 150.0)
    rows = [ln.split("\t") for ln in saved.read_text().splitlines()[1:]]
    assert [int(r[3]) for r in rows] == [it.command for it in items]


@pytest.mark.parametrize(
    ("kind", "result"),
    [("one item", M.MAV_MISSION_INVALID), ("nan altitude", M.MAV_MISSION_INVALID_PARAM7),
     ("unknown frame", M.MAV_MISSION_UNSUPPORTED_FRAME)],
)
def test_bad_mission_is_refused_counted_and_old_one_kept(
    session: Session, tmp_path: Path, kind: str, result: int
) -> None:
    s = session
    start_id = s.mission_id(0.0)
    items = mi.encode(_route(), HOME)
    path = _wpl(items, tmp_path / "bad.txt")
    lines = path.read_text().splitlines()
    if kind == "one item":
        lines = lines[:2]
    elif kind == "nan altitude":
        cols = lines[1].split("\t")  # seq 0, a waypoint
        cols[10] = "nan"
        lines[1] = "\t".join(cols)
    else:
        cols = lines[1].split("\t")
        cols[2] = "42"  # not a MAV_FRAME
        lines[1] = "\t".join(cols)
    path.write_text("\n".join(lines) + "\n")
    ack = s.load(path)
    assert ack.type == result
    mark = time.monotonic()
    status = s.latest_after("SYS_STATUS", mark)
    assert status.errors_count4 == 1
    assert s.mission_id(mark) == start_id
    texts = [x.msg.text for x in s.relay.recent(1, "STATUSTEXT")]
    assert any("Mission rejected" in t for t in texts), texts
