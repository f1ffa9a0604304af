"""scenarios.mission_items: Route <-> MISSION_ITEM_INT fields, and the refusals with reasons."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from scenarios import load_scenario
from scenarios import mission_items as mi
from scenarios.route import Route
from scenarios.schema import Home

M = mavlink2
HOME = Home(lat_deg=30.0, lon_deg=120.0, alt_m=10.0)
# 1e-7 deg is 1.1 cm of latitude; float32 altitude at 500 m is 3e-5 m
POS_TOL_M = 0.012


def _route(end: str = "hold", speeds: tuple[float, ...] = (math.nan, math.nan, math.nan),
           radius: float = 80.0) -> Route:
    pts = np.array([[0.0, 0.0, 100.0], [1000.0, 50.0, 120.0], [2000.0, -300.0, 90.5]])
    return Route(pts, np.array(speeds), end, radius)  # type: ignore[arg-type]


def _assert_close(a: Route, b: Route) -> None:
    np.testing.assert_allclose(a.points_m, b.points_m, rtol=0, atol=POS_TOL_M)
    np.testing.assert_allclose(a.speeds_mps, b.speeds_mps, rtol=1e-6, equal_nan=True)
    assert a.end == b.end
    if a.end == "loiter":
        assert a.loiter_radius_m == pytest.approx(b.loiter_radius_m, rel=1e-6)


def test_encoding_of_each_end_and_speed() -> None:
    items = mi.encode(_route("loop", (math.nan, 15.0, math.nan)), HOME)
    cmds = [it.command for it in items]
    assert cmds == [M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_NAV_WAYPOINT,
                    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_DO_JUMP]
    assert [it.seq for it in items] == list(range(5))
    speed, jump = items[1], items[4]
    assert (speed.param1, speed.param2) == (0.0, 15.0)
    assert (jump.param1, jump.param2) == (0.0, -1.0)
    wp0 = items[0]
    assert wp0.frame == M.MAV_FRAME_GLOBAL_INT
    assert (wp0.x, wp0.y) == (300000000, 1200000000)  # home itself, local (0, 0)
    assert wp0.z == pytest.approx(HOME.alt_m + 100.0, abs=1e-4)

    loiter = mi.encode(_route("loiter", radius=55.0), HOME)
    assert loiter[-1].command == M.MAV_CMD_NAV_LOITER_UNLIM
    assert loiter[-1].param3 == 55.0
    assert (loiter[-1].x, loiter[-1].y, loiter[-1].z) == (loiter[-2].x, loiter[-2].y, loiter[-2].z)
    assert [it.command for it in mi.encode(_route("hold"), HOME)] == [M.MAV_CMD_NAV_WAYPOINT] * 3


@pytest.mark.parametrize("end", ["hold", "loop", "loiter"])
def test_round_trip(end: str) -> None:
    route = _route(end, (12.0, math.nan, 20.0), 55.5)
    items = mi.encode(route, HOME)
    back = mi.decode(items, HOME)
    _assert_close(back, route)
    assert mi.encode(back, HOME) == items  # the item form is a fixed point


def test_scenario_route_round_trip() -> None:
    sc = load_scenario("paper_three_drones")
    route = Route.from_scenario(sc)
    _assert_close(mi.decode(mi.encode(route, sc.home), sc.home), route)


def test_messages_carry_items_exactly() -> None:
    items = mi.encode(_route("loiter", (12.0, math.nan, 20.0), 55.5), HOME)
    tx = M.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = M.MAVLink(None)
    for it in items:
        msg = rx.parse_char(mi.to_item_int_message(it, 255, 190).pack(tx))
        assert mi.item_from_message(msg) == it
        # legacy MISSION_ITEM: float32 degrees, ~2e-6 deg (20 cm) at these latitudes
        legacy = mi.item_from_message(rx.parse_char(mi.to_item_message(it, 255, 190).pack(tx)))
        assert abs(legacy.x - it.x) <= 40 and abs(legacy.y - it.y) <= 80
        assert dataclasses.replace(legacy, x=it.x, y=it.y) == it


def test_relative_frame_is_the_local_altitude() -> None:
    route = _route()
    items = [dataclasses.replace(it, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, z=float(p[2]))
             for it, p in zip(mi.encode(route, HOME), route.points_m, strict=True)]
    _assert_close(mi.decode(items, HOME), route)
    legacy = [dataclasses.replace(it, frame=M.MAV_FRAME_GLOBAL) for it in mi.encode(route, HOME)]
    _assert_close(mi.decode(legacy, HOME), route)


def _items() -> list[mi.MissionItem]:
    return mi.encode(_route(), HOME)


def test_point_seqs_name_the_item_of_each_route_point() -> None:
    items = mi.encode(_route("loop", (12.0, math.nan, 15.0)), HOME)  # S W W S W JUMP
    route, seqs = mi.decode_with_seqs(items, HOME)
    assert seqs == (1, 2, 4) and len(seqs) == len(route.points_m)
    loiter = mi.encode(_route("loiter"), HOME)  # W W W LOITER at the last: no extra point
    assert mi.decode_with_seqs(loiter, HOME)[1] == (0, 1, 2)
    elsewhere = [*loiter[:3], dataclasses.replace(loiter[3], x=loiter[3].x + 1000)]
    route, seqs = mi.decode_with_seqs(elsewhere, HOME)  # a loiter elsewhere adds a point
    assert seqs == (0, 1, 2, 3) and len(route.points_m) == 4


@pytest.mark.parametrize(
    ("change", "result", "words"),
    [
        (lambda its: its[:1], M.MAV_MISSION_INVALID, "at least 2"),
        (lambda its: [], M.MAV_MISSION_INVALID, "at least 2"),
        (lambda its: [its[0], dataclasses.replace(its[1], z=math.nan), its[2]],
         M.MAV_MISSION_INVALID_PARAM7, "altitude"),
        (lambda its: [its[0], dataclasses.replace(its[1], z=math.inf), its[2]],
         M.MAV_MISSION_INVALID_PARAM7, "altitude"),
        (lambda its: [dataclasses.replace(its[0], x=910_000_000), *its[1:]],
         M.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
        (lambda its: [dataclasses.replace(its[0], y=-1_810_000_000), *its[1:]],
         M.MAV_MISSION_INVALID_PARAM6_Y, "longitude"),
        (lambda its: [dataclasses.replace(its[0], x=0, y=0), *its[1:]],
         M.MAV_MISSION_INVALID_PARAM5_X, "km from home"),
        (lambda its: [dataclasses.replace(its[0], frame=M.MAV_FRAME_LOCAL_NED), *its[1:]],
         M.MAV_MISSION_UNSUPPORTED_FRAME, "MAV_FRAME_LOCAL_NED"),
        (lambda its: [dataclasses.replace(its[0], frame=77), *its[1:]],
         M.MAV_MISSION_UNSUPPORTED_FRAME, "frame 77"),
        (lambda its: [dataclasses.replace(its[0], command=M.MAV_CMD_NAV_TAKEOFF), *its[1:]],
         M.MAV_MISSION_UNSUPPORTED, "MAV_CMD_NAV_TAKEOFF"),
        (lambda its: [its[0], dataclasses.replace(its[1], seq=5), its[2]],
         M.MAV_MISSION_INVALID_SEQUENCE, "seq 5"),
    ],
)
def test_refusals_name_the_reason(change: object, result: int, words: str) -> None:
    items = change(_items())  # type: ignore[operator]
    with pytest.raises(mi.MissionDecodeError) as err:
        mi.decode(items, HOME)
    assert err.value.result == result
    assert words in str(err.value)
    assert isinstance(err.value, ValueError)


def test_structural_refusals() -> None:
    loop = mi.encode(_route("loop"), HOME)
    bad_target = [*loop[:-1], dataclasses.replace(loop[-1], param1=2.0)]
    with pytest.raises(mi.MissionDecodeError, match="DO_JUMP target"):
        mi.decode(bad_target, HOME)
    finite = [*loop[:-1], dataclasses.replace(loop[-1], param2=3.0)]
    with pytest.raises(mi.MissionDecodeError, match="forever"):
        mi.decode(finite, HOME)
    middle = [loop[0], dataclasses.replace(loop[-1], seq=1), *(
        dataclasses.replace(it, seq=it.seq + 1) for it in loop[1:-1])]
    with pytest.raises(mi.MissionDecodeError, match="last item"):
        mi.decode(middle, HOME)
    speeded = mi.encode(_route(speeds=(math.nan, math.nan, 9.0)), HOME)
    trailing = [speeded[0], speeded[1], speeded[3], speeded[2]]  # speed after the last one
    trailing = [dataclasses.replace(it, seq=k) for k, it in enumerate(trailing)]
    with pytest.raises(mi.MissionDecodeError, match="after the last waypoint"):
        mi.decode(trailing, HOME)


def test_legacy_nan_latitude_is_refused() -> None:
    it = _items()[0]
    msg = M.MAVLink_mission_item_message(1, 1, 0, M.MAV_FRAME_GLOBAL, it.command, 0, 1,
                                         0, 0, 0, 0, math.nan, 120.0, 100.0)
    with pytest.raises(mi.MissionDecodeError) as err:
        mi.item_from_message(msg)
    assert err.value.result == M.MAV_MISSION_INVALID_PARAM5_X


def test_mission_id_changes_with_the_mission_and_rides_mission_current() -> None:
    a, b = mi.encode(_route(), HOME), mi.encode(_route("loop"), HOME)
    assert mi.mission_id([]) == 0
    assert mi.mission_id(a) != mi.mission_id(b)
    assert mi.mission_id(a) == mi.mission_id(list(a))
    tx = M.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = M.MAVLink(None)
    msg = rx.parse_char(mi.mission_current_message(1, 3, M.MISSION_STATE_ACTIVE,
                                                   mi.mission_id(a)).pack(tx))
    assert (msg.seq, msg.total) == (1, 3)
    assert mi.mission_id_of(msg) == mi.mission_id(a)
    plain = rx.parse_char(M.MAVLink_mission_current_message(1, 3, 3, 0).pack(tx))
    assert mi.mission_id_of(plain) is None


_coord = st.floats(-20_000.0, 20_000.0, allow_nan=False)
_alt = st.floats(-50.0, 3_000.0, allow_nan=False)
_speed = st.one_of(st.just(math.nan), st.floats(5.0, 60.0))


@settings(max_examples=60, deadline=None)
@given(
    pts=st.lists(st.tuples(_coord, _coord, _alt), min_size=2, max_size=8),
    speeds=st.data(),
    end=st.sampled_from(["hold", "loop", "loiter"]),
    radius=st.floats(10.0, 500.0),
)
def test_round_trip_property(pts: list[tuple[float, float, float]], speeds: st.DataObject,
                             end: str, radius: float) -> None:
    v = speeds.draw(st.lists(_speed, min_size=len(pts), max_size=len(pts)))
    route = Route(np.array(pts), np.array(v), end, radius)  # type: ignore[arg-type]
    items = mi.encode(route, HOME)
    back = mi.decode(items, HOME)
    _assert_close(back, route)
    assert mi.encode(back, HOME) == items
