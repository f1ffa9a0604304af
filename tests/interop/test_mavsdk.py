"""MAVSDK (native 4.x binding) sees every fdm vehicle and reads what the fdm flies.

How several systems are seen: mavsdk 4.x is no longer the gRPC wrapper (no `System(port=)`,
no mavsdk_server); it binds the C++ library with ctypes. One `Mavsdk` instance with a single
`udpin://` connection discovers every sysid that sends heartbeats to it, and
`Mavsdk.get_systems()` returns one `System` per sysid, each with its own Telemetry plugin.
So the fdm's GCS link goes to one port, through a recording relay (conftest.GcsRelay), to
MAVSDK; the relay's copy of the fdm's own GLOBAL_POSITION_INT / ATTITUDE is the reference.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from gcs_tools.ports import free_udp_port
from scenarios import load_scenario
from scenarios.frames import local_to_geodetic

from .conftest import PAPER_SYSIDS, FdmProcess, GcsRelay, wait_until

mavsdk = pytest.importorskip("mavsdk")
telemetry_mod = pytest.importorskip("mavsdk.plugins.telemetry")

pytestmark = [pytest.mark.interop, pytest.mark.timeout(90)]

EARTH_RADIUS_M = 6_371_000.0


def _horizontal_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Equirectangular distance: exact enough over metres."""
    dn = math.radians(lat2 - lat1) * EARTH_RADIUS_M
    de = math.radians(lon2 - lon1) * EARTH_RADIUS_M * math.cos(math.radians(lat1))
    return math.hypot(dn, de)


StartFdm = Callable[..., FdmProcess]
MakeRelay = Callable[..., GcsRelay]


def _start_through_relay(
    sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay
) -> tuple[FdmProcess, GcsRelay]:
    client_port = free_udp_port()
    result = sdk.add_any_connection(f"udpin://127.0.0.1:{client_port}")
    assert result == mavsdk.ConnectionResult.SUCCESS, result
    gcs_port = free_udp_port()
    relay = make_relay(gcs_port, client_port)
    fdm = start_fdm(gcs_port=gcs_port)
    return fdm, relay


def test_mavsdk_discovers_three_vehicles_and_reads_position_attitude(
    sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay
) -> None:
    fdm, relay = _start_through_relay(sdk, start_fdm, make_relay)
    t_start = time.monotonic()

    def discovered() -> set[int]:
        return {s.get_system_id() for s in sdk.get_systems()}

    wait_until(lambda: discovered() >= set(PAPER_SYSIDS), 20, "MAVSDK to discover 1, 2, 3", fdm)
    systems = {s.get_system_id(): s for s in sdk.get_systems()}
    assert set(systems) == set(PAPER_SYSIDS)

    for sysid in PAPER_SYSIDS:
        system = systems[sysid]
        wait_until(system.is_connected, 10, f"system {sysid} connected", fdm)
        assert system.has_autopilot()
        assert system.component_ids() == [1]
        assert system.vehicle_type() == mavsdk.Vehicle.FIXED_WING

        tel = telemetry_mod.Telemetry(system)

        def has_fix(tel: Any = tel) -> bool:
            return math.isfinite(tel.position().latitude_deg) and math.isfinite(
                tel.attitude_euler().roll_deg
            )

        wait_until(
            has_fix,
            10,
            f"MAVSDK position and attitude of {sysid}",
            fdm,
        )
        pos = tel.position()
        att = tel.attitude_euler()
        # the relay saw every packet MAVSDK saw; MAVSDK's value is one of the last few
        gpis = relay.recent(sysid, "GLOBAL_POSITION_INT")
        atts = relay.recent(sysid, "ATTITUDE")
        assert gpis and atts, f"relay saw no position/attitude from {sysid}"
        err_m = min(
            _horizontal_m(pos.latitude_deg, pos.longitude_deg, g.msg.lat / 1e7, g.msg.lon / 1e7)
            for g in gpis
        )
        assert err_m < 5.0, f"sysid {sysid}: MAVSDK lat/lon {err_m:.1f} m from the fdm's"
        assert min(abs(pos.absolute_altitude_m - g.msg.alt / 1e3) for g in gpis) < 1.0
        assert min(abs(pos.relative_altitude_m - g.msg.relative_alt / 1e3) for g in gpis) < 1.0
        assert min(
            abs(att.roll_deg - math.degrees(a.msg.roll))
            + abs(att.pitch_deg - math.degrees(a.msg.pitch))
            for a in atts
        ) < 1.0
        # and where the scenario starts it: at most cruise speed x elapsed sim time away
        scenario = load_scenario("paper_three_drones")
        start = scenario.drone(sysid).start
        lat0, lon0, _ = local_to_geodetic(
            np.array([start.x_m, start.y_m, start.alt_m]), scenario.home
        )
        matched = min(
            gpis,
            key=lambda g: _horizontal_m(
                pos.latitude_deg, pos.longitude_deg, g.msg.lat / 1e7, g.msg.lon / 1e7
            ),
        )
        sim_t_s = matched.msg.time_boot_ms / 1000.0
        from_start_m = _horizontal_m(lat0, lon0, pos.latitude_deg, pos.longitude_deg)
        assert from_start_m < 5.0 + 1.2 * scenario.cruise_speed_mps * sim_t_s, (
            f"sysid {sysid}: {from_start_m:.1f} m from its scenario start after {sim_t_s} s"
        )
        assert abs(pos.relative_altitude_m - start.alt_m) < 5.0 + 3.0 * sim_t_s, pos
        # a few seconds after start, with no agent, the vehicle holds course and altitude
        elapsed_s = time.monotonic() - t_start
        if elapsed_s < 15.0:
            assert abs(att.roll_deg) < 10.0, att
            assert abs(att.pitch_deg) < 15.0, att


def test_mavsdk_flight_is_moving_like_the_fdm(
    sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay
) -> None:
    """Over a second, MAVSDK's position of vehicle 1 advances as the fdm's does."""
    fdm, relay = _start_through_relay(sdk, start_fdm, make_relay)
    wait_until(lambda: 1 in {s.get_system_id() for s in sdk.get_systems()},
               20, "MAVSDK to discover vehicle 1", fdm)
    system = next(s for s in sdk.get_systems() if s.get_system_id() == 1)
    tel = telemetry_mod.Telemetry(system)
    wait_until(lambda: math.isfinite(tel.position().latitude_deg), 10, "first position", fdm)
    p0 = tel.position()
    first = relay.latest(1, "GLOBAL_POSITION_INT")
    assert first is not None
    t0_ms = first.msg.time_boot_ms

    def one_sim_second_later() -> bool:
        seen = relay.latest(1, "GLOBAL_POSITION_INT")
        return seen is not None and seen.msg.time_boot_ms >= t0_ms + 1000

    wait_until(one_sim_second_later, 10, "1 s of simulation time", fdm)
    p1 = tel.position()
    moved_m = _horizontal_m(p0.latitude_deg, p0.longitude_deg, p1.latitude_deg, p1.longitude_deg)
    velocity = relay.latest(1, "GLOBAL_POSITION_INT")
    assert velocity is not None
    ground_speed_mps = math.hypot(velocity.msg.vx, velocity.msg.vy) / 100.0
    assert ground_speed_mps > 5.0, "a fixed wing at cruise moves"
    # about 1 s of flight at the fdm's ground speed (wide: MAVSDK and relay sample apart)
    assert 0.4 * ground_speed_mps < moved_m < 2.0 * ground_speed_mps
