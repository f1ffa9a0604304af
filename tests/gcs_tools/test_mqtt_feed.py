"""The state feed's logic (gcs_tools.mqtt_feed) on scripted MAVLink, without sockets."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from mavlink_vehicle import ScriptedVehicle
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.mqtt_feed import FeedCore, Outgoing
from scenarios.links import MODE_FAILSAFE, MODE_GUIDED
from scenarios.mqtt import SwarmState, VehicleEvent, VehicleState


def feed(core: FeedCore, datagram: bytes) -> list[Outgoing]:
    parser = mavlink.MAVLink(None)
    out: list[Outgoing] = []
    for msg in parser.parse_buffer(datagram) or []:
        out += core.handle(msg)
    return out + core.flush()


def by_topic(items: list[Outgoing], topic: str) -> list[dict[str, object]]:
    return [json.loads(i.payload) for i in items if i.topic == topic]


def test_states_come_at_the_rate_of_simulation_time_with_the_vehicle_numbers() -> None:
    core = FeedCore("t", rate_hz=2.0)
    v = ScriptedVehicle(4)
    out: list[Outgoing] = []
    for k in range(41):  # 0 .. 2 s at 20 Hz
        out += feed(core, v.tick(k * 0.05, (100.0 + k, -20.0, 150.0), (18.0, 1.0, -0.5),
                                 heartbeat_mode=MODE_GUIDED if k % 20 == 0 else None))
    states = [VehicleState.model_validate(s) for s in by_topic(out, "t/4/state")]
    assert [s.time_s for s in states] == [0.0, 0.5, 1.0, 1.5, 2.0]
    last = states[-1]
    assert (last.x_m, last.y_m, last.local_alt_m) == pytest.approx((140.0, -20.0, 150.0),
                                                                  abs=1e-3)
    assert last.lat_deg == pytest.approx(30.0 + 140.0 / 110_852.0, abs=2e-6)  # degrees
    assert last.vel_ned_mps == pytest.approx((18.0, 1.0, -0.5))
    assert (last.roll_deg, last.pitch_deg, last.yaw_deg) == pytest.approx(
        (math.degrees(0.1), math.degrees(0.05), math.degrees(0.5)), abs=1e-4)
    assert last.airspeed_mps == pytest.approx(18.5)
    assert (last.mode, last.armed, last.failsafe, last.source) == ("GUIDED", True, False,
                                                                    "bridge")


def test_mode_and_failsafe_changes_and_statustext_are_events() -> None:
    core = FeedCore("t", rate_hz=1.0)
    v = ScriptedVehicle(2)
    out = feed(core, v.tick(0.0, (0.0, 0.0, 100.0), heartbeat_mode=MODE_GUIDED))
    out += feed(core, v.tick(1.0, (18.0, 0.0, 100.0), heartbeat_mode=MODE_GUIDED))  # no change
    out += feed(core, v.tick(2.0, (36.0, 0.0, 100.0), heartbeat_mode=MODE_FAILSAFE))
    out += feed(core, v.statustext("FAILSAFE on: setpoint stream lost, holding"))
    out += feed(core, v.tick(3.0, (54.0, 0.0, 100.0), heartbeat_mode=MODE_GUIDED))
    events = [VehicleEvent.model_validate(e) for e in by_topic(out, "t/2/event")]
    assert [(e.kind, e.mode, e.failsafe) for e in events] == [
        ("mode", "GUIDED", None),
        ("mode", "FAILSAFE", None), ("failsafe", None, True),
        ("statustext", None, None),
        ("mode", "GUIDED", None), ("failsafe", None, False),
    ]
    assert events[1].previous_mode == "GUIDED" and events[1].time_s == 2.0
    assert events[3].text == "FAILSAFE on: setpoint stream lost, holding"
    assert events[3].severity == mavlink.MAV_SEVERITY_WARNING


def test_swarm_names_the_closest_pair_and_the_formation_error() -> None:
    # desired 4 m between 1-2 and 1-3; flown at 5 m and 3 m: errors 1 and 1 m; 2-3 at 8 m
    core = FeedCore("t", rate_hz=1.0, pairs=[(1, 2, 4.0), (1, 3, 4.0)])
    out: list[Outgoing] = []
    for sysid, y in ((1, 0.0), (2, 5.0), (3, -3.0)):
        out += feed(core, ScriptedVehicle(sysid).tick(0.0, (0.0, y, 100.0)))
    swarm = SwarmState.model_validate(by_topic(out, "t/swarm")[0])
    assert swarm.count == 1  # due at the first datagram, when only vehicle 1 was known
    late = core.swarm()
    assert late.count == 3
    assert late.min_pair == (1, 3) and late.min_separation_m == pytest.approx(3.0, abs=1e-3)
    assert late.formation_error_rms_m == pytest.approx(1.0, abs=1e-3)
    assert late.formation_error_max_m == pytest.approx(1.0, abs=1e-3)
    assert FeedCore("t", 1.0).swarm().formation_error_rms_m is None  # no scenario: no error


def test_raw_topics_only_with_raw_and_filtered_by_type() -> None:
    v = ScriptedVehicle(1)
    plain = feed(FeedCore("t", 1.0), v.tick(0.0, (0.0, 0.0, 100.0)))
    assert not [i for i in plain if i.topic.endswith("ATTITUDE")]
    raw = feed(FeedCore("t", 1.0, raw=True, raw_types={"ATTITUDE"}), v.tick(0.1, (0, 0, 100)))
    attitude = by_topic(raw, "t/1/ATTITUDE")
    assert len(attitude) == 1 and attitude[0]["roll"] == pytest.approx(0.1)
    assert not by_topic(raw, "t/1/VFR_HUD")


@pytest.mark.parametrize(("args", "says"), [
    (["mqtt-bridge", "--broker", "nope"], "HOST:PORT"),
    (["mqtt-bridge", "--types", "HEARTBEAT"], "--types applies to --raw only"),
    (["mqtt-bridge", "--prefix", "a/#"], "--prefix 'a/#': not a topic prefix"),
    (["mqtt-bridge", "--rate", "0"], "must be > 0"),
    (["mqtt-bridge", "--scenario", "no_such_scenario"], "no_such_scenario"),
    (["agent", "--id", "1", "--broker", "127.0.0.1:1883"], "--broker applies to --radio mqtt"),
    (["agent", "--id", "1", "--radio", "mqtt", "--mqtt-prefix", "x/"], "not a topic prefix"),
    (["run", "--radio", "udp"], "invalid choice: 'udp'"),
    (["run", "--broker", "127.0.0.1:1883"], "--broker applies to --radio mqtt"),
    (["run", "--mqtt", "127.0.0.1"], "HOST:PORT"),
])
def test_bad_mqtt_arguments_exit_2_with_one_clear_line(args: list[str], says: str,
                                                       tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "gcs_tools", *args, *(
        ["--out", str(tmp_path / "run")] if args[0] == "run" else [])],
        capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_nan_field_of_a_vehicle_never_reaches_the_feed_nor_raises() -> None:
    from pymavlink.dialects.v20 import common as mavlink

    from gcs_tools.mqtt_feed import FeedCore

    mav = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
    core = FeedCore("t", 20.0)
    msgs = [mavlink.MAVLink_global_position_int_message(100, 300_000_000, 1_200_000_000,
                                                        500_000, 100, 0, 0, 0, 0),
            mavlink.MAVLink_local_position_ned_message(100, 1.0, 2.0, -3.0, 1.0, 0.0, 0.0),
            mavlink.MAVLink_vfr_hud_message(float("nan"), 0.0, 0, 0, 0.0, 0.0)]
    for msg in msgs:
        decoded = mavlink.MAVLink(None).parse_buffer(bytes(msg.pack(mav)))[0]
        core.handle(decoded)
    out = core.flush()
    assert not any(o.topic.endswith("/state") for o in out)  # refused, not NaN on the wire
    assert core.state_of(core.vehicles[4]) is None
