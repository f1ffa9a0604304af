"""The agent's controller stepped without a socket: inputs in, a setpoint out."""

from __future__ import annotations

import math

import numpy as np

from agent.controller import ATTITUDE_PARAMS, LIMIT_PARAMS, AgentController
from fdm.core import FleetCore
from scenarios import load_scenario

SC = load_scenario("paper_three_drones")


def _params(core: FleetCore) -> dict[str, float]:
    # float32, as PARAM_VALUE carries them
    return {name: float(np.float32(core.params.get(0, core.params.index_of(name) or 0)))
            for name in LIMIT_PARAMS + ATTITUDE_PARAMS}


def test_controller_needs_every_limit_before_it_commands() -> None:
    ctl = AgentController(SC, 2)
    core = FleetCore(SC)
    params = _params(core)
    for name in LIMIT_PARAMS[:-1]:
        ctl.set_param(name, params[name])
        assert not ctl.ready()
    ctl.set_param(LIMIT_PARAMS[-1], params[LIMIT_PARAMS[-1]])
    assert ctl.ready() and ctl.limits is not None
    assert ctl.limits.airspeed_min_mps == params["ASPD_MIN"]


def test_controller_setpoint_is_saturated_to_the_vehicle_limits() -> None:
    core = FleetCore(SC)
    tel = core.snapshot()
    ctls = {s: AgentController(SC, s) for s in SC.drone_ids}
    for k, (s, ctl) in enumerate(ctls.items()):
        for name, value in _params(core).items():
            ctl.set_param(name, value)
        ctl.own_position(tel.time_boot_ms, tel.pos_ned_m[k].copy(), tel.vel_ned_mps[k].copy())
        ctl.own_attitude(tel.time_boot_ms, 0.0, 0.0, float(tel.yaw_rad[k]))
        for j, other in enumerate(SC.drone_ids):
            if other != s:
                ctl.neighbour(other, 0.0, tel.pos_ned_m[j].copy(), tel.vel_ned_mps[j].copy())
    assert ctls[1].engage_needed() == (True, True)  # no heartbeat seen yet
    for ctl in ctls.values():
        assert ctl.ready()
        v = np.array(ctl.compute(0.0))
        assert ctl.limits is not None
        speed = float(np.linalg.norm(v))
        assert ctl.limits.airspeed_min_mps - 1e-9 <= speed <= ctl.limits.airspeed_max_mps + 1e-9
        assert all(math.isfinite(x) for x in v)
    # drones 2 and 3 start 1.98 m apart: below r_min their setpoints push them apart
    v2, v3 = np.array(ctls[2].compute(0.0)), np.array(ctls[3].compute(0.0))
    away = tel.pos_ned_m[1] - tel.pos_ned_m[2]
    assert float(np.dot(v2 - v3, away)) > 0.0


def test_a_changed_parameter_rebuilds_limits_and_gains() -> None:
    """A PARAM_VALUE after start-up (a GCS's PARAM_SET, announced by the vehicle) is flown."""
    ctl = AgentController(SC, 1, output="attitude")
    for name, value in _params(FleetCore(SC)).items():
        ctl.set_param(name, value)
    assert ctl.ready() and ctl.limits is not None and ctl.attitude is not None
    first_limits, attitude = ctl.limits, ctl.attitude
    attitude.update(18.0, 0.5, 0.0, 18.0, 0.4, 0.37, 0.05)  # initialised at 37 % thrust
    ctl.set_param("ASPD_MIN", first_limits.airspeed_min_mps)  # the same value: nothing rebuilt
    assert ctl.limits is first_limits and ctl.attitude is attitude
    ctl.set_param("ASPD_MAX", 21.0)
    assert ctl.limits.airspeed_max_mps == 21.0
    assert ctl.limits.airspeed_min_mps == first_limits.airspeed_min_mps
    ctl.set_param("YAW_KP", 0.8)
    ctl.set_param("LIM_ROLL_DEG", 30.0)
    assert ctl.attitude is not attitude
    assert ctl.attitude.heading_pid.kp == 0.8
    assert math.isclose(float(ctl.attitude.heading_pid.out_max[0]), math.radians(30.0))
    assert ctl.attitude.initialised and ctl.attitude.thrust_trim == 0.37  # no thrust step
    ctl.set_param("SOME_OTHER", 1.0)  # not one the agent flies: limits untouched
    assert ctl.limits.airspeed_max_mps == 21.0
