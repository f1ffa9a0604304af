"""`fsitl airframe-check`: fsitl's airframe and inner loops against ArduPlane SITL's.

One command sequence (``SEQUENCE``: attitude targets only, roll / pitch / throttle held per
phase) is flown twice from a trimmed start (level, wings level, each vehicle's trim
throttle, about its cruise speed):

- **ArduPlane**: one SITL instance (``gcs_tools.ardupilot``'s spawn and take-off, climbed to
  ``CHECK_ALT_M``, handed over in GUIDED), SET_ATTITUDE_TARGET sent on each ATTITUDE it
  sends, for its own time_boot_ms (its clock is synthetic: the sequence runs in vehicle
  time whatever the CPU load); ATTITUDE, VFR_HUD and GLOBAL_POSITION_INT recorded.
- **fsitl**: the fdm's FleetCore (the physics and loops `fsitl fdm` and the batch engine fly)
  in-process, one vehicle in GUIDED, the same targets through ``FleetCore.set_attitude``.

Both are resampled onto one grid (``Response``) and measured the same way (``measure``):
roll / pitch 63 % time constants and overshoot, steady turn rate against g tan(phi) / V,
climb rate against pitch, steady airspeed and climb at each throttle. Output in DIR:
``airframe-check.md`` (fsitl vs ArduPlane, ratio), ``airframe-check.json``, PNGs.

Interface: ``Phase``, ``SEQUENCE``, ``Response``, ``step_response(t, y, t_step)``,
``turn_rate_rps(t, course)``, ``measure(resp, seq) -> dict[str, float]``,
``fly_fsitl(seq, airframe_name)``, ``fly_arduplane(seq, binary, defaults, workdir)``,
``table_markdown(...)``, ``configure`` / ``run`` (the command).
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fdm.airframe import GRAVITY_MPS2, Airframe

FloatArray = NDArray[np.float64]

CHECK_ALT_M = 150.0  # ArduPlane's take-off climb: room for the descents at low throttle
SAMPLE_DT_S = 0.02  # the common grid
STREAM_HZ = 25.0  # ArduPlane's ATTITUDE, VFR_HUD, GLOBAL_POSITION_INT
ARDUPLANE_TRIM_THROTTLE = 0.5  # plane.parm TRIM_THROTTLE 50 (at AIRSPEED_CRUISE 22)
ARDUPLANE_SPEEDUP = 5.0
STEADY_S = 2.0  # a phase's steady value: the mean over its last seconds
# Bank limit of the turn: fsitl's LIM_ROLL_DEG (DEFAULT_AIRFRAME.roll_limit_rad), flown by both
TURN_BANK_DEG = 40.0
TRIM = math.nan  # a phase throttle of TRIM: the vehicle's own trim throttle


@dataclass(frozen=True)
class Phase:
    name: str
    duration_s: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    throttle: float = TRIM


SEQUENCE: tuple[Phase, ...] = (
    Phase("trim", 10.0),
    Phase("roll+20", 6.0, roll_deg=20.0),
    Phase("roll0", 6.0),
    Phase("roll-30", 6.0, roll_deg=-30.0),
    Phase("roll0b", 6.0),
    Phase("pitch+5", 10.0, pitch_deg=5.0),
    Phase("pitch0", 8.0),
    Phase("thr50", 15.0, throttle=0.5),
    Phase("thr80", 25.0, throttle=0.8),
    Phase("thr30", 25.0, throttle=0.3),
    Phase("level", 8.0),
    Phase(f"turn{TURN_BANK_DEG:g}", 20.0, roll_deg=TURN_BANK_DEG),
    Phase("end", 4.0),
)
# A reduced sequence for the closed-loop test: one roll step and the turn
SHORT_SEQUENCE: tuple[Phase, ...] = (
    Phase("trim", 6.0),
    Phase("roll+20", 5.0, roll_deg=20.0),
    Phase("level", 4.0),
    Phase(f"turn{TURN_BANK_DEG:g}", 12.0, roll_deg=TURN_BANK_DEG),
)


def phase_starts_s(seq: tuple[Phase, ...]) -> list[float]:
    return [float(x) for x in np.cumsum([0.0] + [p.duration_s for p in seq[:-1]])]


def duration_s(seq: tuple[Phase, ...]) -> float:
    return float(sum(p.duration_s for p in seq))


def setpoint_at(seq: tuple[Phase, ...], t_s: float, trim_throttle: float
                ) -> tuple[float, float, float]:
    """(roll rad, pitch rad, throttle 0..1) commanded at ``t_s`` of the sequence."""
    t0 = 0.0
    ph = seq[-1]
    for p in seq:
        if t_s < t0 + p.duration_s:
            ph = p
            break
        t0 += p.duration_s
    thr = trim_throttle if math.isnan(ph.throttle) else ph.throttle
    return math.radians(ph.roll_deg), math.radians(ph.pitch_deg), thr


@dataclass
class Response:
    """A flight resampled on the grid ``t_s`` (sequence time, 0 at its start)."""

    t_s: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    airspeed_mps: FloatArray
    groundspeed_mps: FloatArray  # horizontal
    climb_mps: FloatArray
    course_rad: FloatArray  # unwrapped ground course
    throttle: FloatArray  # 0..1 as the vehicle reports it

    def to_json(self) -> dict[str, list[float]]:
        return {k: [round(float(x), 5) for x in getattr(self, k)]
                for k in ("t_s", "roll_rad", "pitch_rad", "airspeed_mps", "groundspeed_mps",
                          "climb_mps", "course_rad", "throttle")}


# ----- metrics (no sockets) --------------------------------------------------------------

@dataclass(frozen=True)
class StepMetrics:
    tau_s: float  # 63 % rise time of the change from y0 to the steady value
    overshoot: float  # (peak beyond the steady value) / change, 0 when none
    y0: float
    y_steady: float


def step_response(t_s: FloatArray, y: FloatArray, t_step_s: float, t_end_s: float,
                  steady_s: float = STEADY_S) -> StepMetrics:
    """A step at ``t_step_s``: y0 = mean of the last 0.5 s before it, the steady value = the
    mean of the last ``steady_s`` before ``t_end_s``; tau where y first crosses 63.2 % of
    the change (linear interpolation between samples)."""
    before = (t_s >= t_step_s - 0.5) & (t_s < t_step_s)
    steady = (t_s >= t_end_s - steady_s) & (t_s < t_end_s)
    after = (t_s >= t_step_s) & (t_s < t_end_s)
    if not before.any() or not steady.any() or not after.any():
        return StepMetrics(math.nan, math.nan, math.nan, math.nan)
    y0, y1 = float(np.mean(y[before])), float(np.mean(y[steady]))
    change = y1 - y0
    if abs(change) < 1e-9:
        return StepMetrics(math.nan, math.nan, y0, y1)
    frac = (y[after] - y0) / change
    ta = t_s[after]
    k = np.flatnonzero(frac >= 1.0 - math.exp(-1.0))
    if k.size == 0:
        tau = math.nan
    elif k[0] == 0:
        tau = float(ta[0] - t_step_s)
    else:
        j = int(k[0])
        f0, f1 = float(frac[j - 1]), float(frac[j])
        tau = float(ta[j - 1] + (ta[j] - ta[j - 1]) * (1.0 - math.exp(-1.0) - f0) / (f1 - f0)
                    - t_step_s)
    overshoot = max(0.0, float(np.max(frac)) - 1.0)
    return StepMetrics(tau, overshoot, y0, y1)


def turn_rate_rps(t_s: FloatArray, course_rad: FloatArray) -> float:
    """Least-squares slope of the unwrapped course."""
    if t_s.size < 2:
        return math.nan
    return float(np.polyfit(t_s, np.unwrap(course_rad), 1)[0])


def _window(resp: Response, t0_s: float, t1_s: float) -> NDArray[np.bool_]:
    return (resp.t_s >= t0_s) & (resp.t_s < t1_s)


def _mean(x: FloatArray, m: NDArray[np.bool_]) -> float:
    return float(np.mean(x[m])) if m.any() else math.nan


def measure(resp: Response, seq: tuple[Phase, ...]) -> dict[str, float]:
    """The comparison's figures of one flight (keys: the table's rows)."""
    out: dict[str, float] = {}
    starts = phase_starts_s(seq)
    by_name = {p.name: (starts[k], p) for k, p in enumerate(seq)}

    def step(name: str, signal: FloatArray, key: str, scale: float) -> None:
        if name not in by_name:
            return
        t0, p = by_name[name]
        m = step_response(resp.t_s, signal * scale, t0, t0 + p.duration_s)
        out[f"{key}: tau_s"] = m.tau_s
        out[f"{key}: overshoot_pct"] = 100.0 * m.overshoot
        out[f"{key}: steady_deg"] = m.y_steady

    step("roll+20", resp.roll_rad, "roll 0->20 deg", math.degrees(1.0))
    step("roll0", resp.roll_rad, "roll 20->0 deg", math.degrees(1.0))
    step("roll-30", resp.roll_rad, "roll 0->-30 deg", math.degrees(1.0))
    step("pitch+5", resp.pitch_rad, "pitch 0->5 deg", math.degrees(1.0))
    for t0, ph in by_name.values():
        if abs(ph.roll_deg) < 1.0:
            continue
        # the steady turn: the phase's second half (the roll-in is over)
        m = _window(resp, t0 + ph.duration_s / 2, t0 + ph.duration_s)
        rate = turn_rate_rps(resp.t_s[m], resp.course_rad[m])
        phi, v = _mean(resp.roll_rad, m), _mean(resp.groundspeed_mps, m)
        ideal = GRAVITY_MPS2 * math.tan(phi) / v
        out[f"turn at {ph.roll_deg:g} deg: bank_deg"] = math.degrees(phi)
        out[f"turn at {ph.roll_deg:g} deg: rate_dps"] = math.degrees(rate)
        out[f"turn at {ph.roll_deg:g} deg: rate / (g tan(phi)/V)"] = rate / ideal
    if "pitch+5" in by_name:
        t0, ph = by_name["pitch+5"]
        m = _window(resp, t0 + ph.duration_s - STEADY_S, t0 + ph.duration_s)
        before = _window(resp, t0 - STEADY_S, t0)
        climb, v = _mean(resp.climb_mps, m), _mean(resp.airspeed_mps, m)
        d_pitch = _mean(resp.pitch_rad, m) - _mean(resp.pitch_rad, before)
        out["pitch 5 deg: climb_mps"] = climb
        # the climb the pitch change bought, against the flight path following the pitch
        out["pitch 5 deg: d(climb) / (V sin(d pitch))"] = (
            (climb - _mean(resp.climb_mps, before)) / (v * math.sin(d_pitch)))
        out["pitch 5 deg: airspeed_mps"] = v
    for name in ("trim", "thr50", "thr80", "thr30"):
        if name not in by_name:
            continue
        t0, ph = by_name[name]
        m = _window(resp, t0 + ph.duration_s - 5.0, t0 + ph.duration_s)
        label = "trim" if name == "trim" else f"throttle {name[3:]} %"
        out[f"{label}: throttle_pct"] = 100.0 * _mean(resp.throttle, m)
        out[f"{label}: airspeed_mps"] = _mean(resp.airspeed_mps, m)
        out[f"{label}: climb_mps"] = _mean(resp.climb_mps, m)
        # airspeed still changing at the phase's end: its rate over the last 5 s
        out[f"{label}: airspeed_rate_mps2"] = (
            float(np.polyfit(resp.t_s[m], resp.airspeed_mps[m], 1)[0]) if m.sum() > 1
            else math.nan)
    return out


def table_markdown(fsitl: dict[str, float], ardupilot: dict[str, float],
                   fsitl_label: str = "fsitl") -> str:
    rows = [f"| figure | {fsitl_label} | ArduPlane | {fsitl_label} / ArduPlane |",
            "|---|---:|---:|---:|"]
    for key in ardupilot:
        a, f = ardupilot[key], fsitl.get(key, math.nan)
        ratio = f / a if math.isfinite(a) and math.isfinite(f) and abs(a) > 1e-9 else math.nan
        rows.append(f"| {key} | {_fmt(f)} | {_fmt(a)} | {_fmt(ratio)} |")
    return "\n".join(rows) + "\n"


def _fmt(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.3g}" if abs(x) < 100 else f"{x:.0f}"


def _resample(t_ms: list[int], values: list[tuple[float, ...]], grid_s: FloatArray,
              t0_ms: int) -> FloatArray:
    t = (np.asarray(t_ms, dtype=np.float64) - t0_ms) / 1e3
    v = np.asarray(values, dtype=np.float64).reshape(len(t_ms), -1)
    return np.stack([np.interp(grid_s, t, v[:, k]) for k in range(v.shape[1])])


# ----- fsitl's side ----------------------------------------------------------------------

def _check_scenario(airframe_name: str) -> Any:
    from fdm.airframe import airframe_named
    from scenarios.loader import parse_scenario

    af = airframe_named(airframe_name)
    start = {"x_m": 0.0, "y_m": 0.0, "alt_m": CHECK_ALT_M}
    return parse_scenario({
        "name": "airframe_check", "duration_s": duration_s(SEQUENCE), "seed": 0,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 0.0},
        "cruise_speed_mps": af.airspeed_cruise_mps,
        "vehicle": {"airframe": airframe_name},
        "drones": [{"id": 1, "role": "leader", "start": start, "heading_deg": 0.0}],
        "route": [start, {"x_m": 10000.0, "y_m": 0.0, "alt_m": CHECK_ALT_M}],
    }, "airframe-check")


def fly_fsitl(seq: tuple[Phase, ...], airframe_name: str = "default",
              airframe: Airframe | None = None) -> Response:
    """The sequence through fsitl's FleetCore: one vehicle, GUIDED, attitude targets
    (``airframe``: fly that one instead of the named one, started trimmed; the fit's)."""
    from agent.link import euler_to_quaternion
    from fdm.core import FleetCore
    from fdm.model import Actuators, initial_state, trim_throttle
    from scenarios.links import MODE_GUIDED

    core = FleetCore(_check_scenario(airframe_name))
    if airframe is not None:
        core.loops.airframe = airframe
        st = core.state
        core.state = initial_state(st.pos_ned_m, st.heading_rad, airframe.airspeed_cruise_mps,
                                   airframe)
        core.act = Actuators(np.zeros(1), np.zeros(1), core.state.throttle.copy())
    trim = float(trim_throttle(core.airframe.airspeed_cruise_mps, core.airframe))
    core.request_mode(0, MODE_GUIDED)
    rows: list[tuple[float, ...]] = []
    t_ms: list[int] = []
    end_s = duration_s(seq)
    while core.t_s <= end_s + 0.1:
        roll, pitch, thr = setpoint_at(seq, core.t_s, trim)
        core.set_attitude(0, euler_to_quaternion(roll, pitch, 0.0), thr)
        s = core.state
        v, g = float(s.airspeed_mps[0]), float(s.flight_path_rad[0])
        rows.append((float(s.roll_rad[0]), float(s.pitch_rad[0]), v, v * math.cos(g),
                     v * math.sin(g), float(s.heading_rad[0]), float(s.throttle[0])))
        t_ms.append(core.time_boot_ms)
        core.step()
    return _response(t_ms, rows, seq, 0)


def _response(t_ms: list[int], rows: list[tuple[float, ...]], seq: tuple[Phase, ...],
              t0_ms: int) -> Response:
    grid = np.arange(0.0, duration_s(seq), SAMPLE_DT_S)
    data = np.asarray(rows, dtype=np.float64)
    data[:, 5] = np.unwrap(data[:, 5])  # the course, unwrapped before interpolation
    r = _resample(t_ms, [tuple(x) for x in data], grid, t0_ms)
    return Response(grid, r[0], r[1], r[2], r[3], r[4], r[5], r[6])


# ----- ArduPlane's side ------------------------------------------------------------------

@dataclass
class _Recorder:
    """What one ArduPlane sends, kept by its time_boot_ms; sends each target on ATTITUDE."""

    seq: tuple[Phase, ...]
    send_target: Any  # (time_boot_ms, roll, pitch, throttle) -> None
    t0_ms: int | None = None  # the sequence's start (None: not handed over yet)
    att: list[tuple[int, float, float]] = field(default_factory=list)
    hud: list[tuple[int, float, float, float]] = field(default_factory=list)
    gpi: list[tuple[int, float, float, float]] = field(default_factory=list)
    last_ms: int = 0
    sent_ms: int = -1

    def __call__(self, _v: object, msg: Any) -> None:
        kind = msg.get_type()
        if kind in ("ATTITUDE", "GLOBAL_POSITION_INT"):
            self.last_ms = msg.time_boot_ms
            if self.t0_ms is not None and self.last_ms > self.sent_ms:
                # a target for each new vehicle time heard (ATTITUDE and GLOBAL_POSITION_INT
                # come at 25 Hz each, not in step)
                t = (self.last_ms - self.t0_ms) / 1e3
                self.send_target(self.last_ms, *setpoint_at(self.seq, t,
                                                            ARDUPLANE_TRIM_THROTTLE))
                self.sent_ms = self.last_ms
        if self.t0_ms is None:
            return
        if kind == "ATTITUDE":
            self.att.append((msg.time_boot_ms, msg.roll, msg.pitch))
        elif kind == "VFR_HUD":  # no time of its own: the latest ATTITUDE's
            self.hud.append((self.last_ms, msg.airspeed, msg.climb, msg.throttle / 100.0))
        elif kind == "GLOBAL_POSITION_INT":
            self.gpi.append((msg.time_boot_ms, msg.vx / 100.0, msg.vy / 100.0,
                             -msg.vz / 100.0))

    def response(self) -> Response:
        if self.t0_ms is None or len(self.att) < 10 or len(self.gpi) < 10 or len(self.hud) < 10:
            raise RuntimeError("ArduPlane sent too few ATTITUDE / VFR_HUD / "
                               "GLOBAL_POSITION_INT messages")
        grid = np.arange(0.0, duration_s(self.seq), SAMPLE_DT_S)
        att = _resample([a[0] for a in self.att], [a[1:] for a in self.att], grid, self.t0_ms)
        hud = _resample([h[0] for h in self.hud], [h[1:] for h in self.hud], grid, self.t0_ms)
        vx = np.array([g[1] for g in self.gpi])
        vy = np.array([g[2] for g in self.gpi])
        course = np.unwrap(np.arctan2(vy, vx))
        gpi = _resample([g[0] for g in self.gpi],
                        [(math.hypot(a, b), c, d) for a, b, c, d in
                         zip(vx, vy, course, (g[3] for g in self.gpi), strict=True)],
                        grid, self.t0_ms)
        # climb: GLOBAL_POSITION_INT's (EKF) vertical speed; VFR_HUD's is the same estimate
        return Response(grid, att[0], att[1], hud[0], gpi[0], gpi[2], gpi[1], hud[2])


def fly_arduplane(seq: tuple[Phase, ...], binary: Path, defaults: Path | None,
                  workdir: Path, speedup: float = ARDUPLANE_SPEEDUP) -> Response:
    """The sequence through one ArduPlane SITL instance (module doc)."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from gcs_tools import ardupilot as ap
    from gcs_tools.ports import free_udp_port
    from gcs_tools.run import RunResult, _stop_all

    workdir.mkdir(parents=True, exist_ok=True)
    overlay = workdir / "airframe-check.parm"
    overlay.write_text(f"TKOFF_ALT {CHECK_ALT_M:g}\n")
    parms = ([defaults.resolve()] if defaults is not None else []) + [overlay.resolve()]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", free_udp_port()))
    sock.setblocking(False)
    # serial0 (the agent's link in `fsitl run`) goes to a port nobody reads
    proc = ap._spawn_instance(binary, parms, workdir / "instance", 1,
                              (30.0, 120.0, 0.0, 0.0), speedup, free_udp_port(),
                              sock.getsockname()[1], free_udp_port())
    procs = {"arduplane1": proc}
    vehicle = ap._Vehicle(1, proc)
    fleet = ap._Fleet({1: vehicle}, sock, speedup, {1: 0}, {})
    # 25 Hz: ArduPlane's 50 Hz main loop did not send ATTITUDE at an asked 50 Hz (1 Hz came)
    fleet.streams_hz = {apm.MAVLINK_MSG_ID_ATTITUDE: STREAM_HZ,
                        apm.MAVLINK_MSG_ID_VFR_HUD: STREAM_HZ,
                        apm.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: STREAM_HZ,
                        apm.MAVLINK_MSG_ID_SYS_STATUS: 1.0}  # its pre-arm bit: the take-off

    def send_target(t_ms: int, roll: float, pitch: float, thr: float) -> None:
        from agent.link import euler_to_quaternion

        q = euler_to_quaternion(roll, pitch, 0.0)  # ArduPlane reads yaw as rudder: 0
        fleet.send(vehicle, fleet.mav.set_attitude_target_encode(
            t_ms, 1, 1, 0b00000111, q, 0.0, 0.0, 0.0, thr))

    rec = _Recorder(seq, send_target)
    fleet.listener = rec
    result = RunResult(out_dir=workdir, tlog=workdir / "none.tlog")
    try:
        ap._take_off(fleet, procs, result, alt_m=CHECK_ALT_M)
        if result.failed:
            raise RuntimeError("ArduPlane take-off failed: " + "; ".join(
                f"{n}: {result.reasons.get(n, 'exited')}" for n in result.failed))
        rec.t0_ms = rec.last_ms
        end_ms = rec.t0_ms + duration_s(seq) * 1e3 + 200
        while rec.last_ms < end_ms:
            fleet.pump(0.05)
            if proc.poll() is not None:
                raise RuntimeError(f"arduplane exited ({proc.returncode}) during the sequence")
    finally:
        _stop_all(procs)
        sock.close()
        (workdir / "statustext.log").write_text("\n".join(fleet.statustext) + "\n")
    return rec.response()


# ----- the fit (how ARDUPLANE_AIRFRAME's numbers were found) -----------------------------

# ArduPlane SITL's plane (libraries/SITL/SIM_Plane: mass 2 kg, the last_letter wing's
# S 0.45 m^2, b 1.88 m) with plane.parm's airspeeds; the rest is fitted to its responses
ARDUPLANE_GEOMETRY = {"mass_kg": 2.0, "wing_area_m2": 0.45, "span_m": 1.88,
                      "airspeed_min_mps": 10.0, "airspeed_cruise_mps": 22.0,
                      "airspeed_max_mps": 30.0}


def level_speed_mps(throttle: float, af: Airframe) -> float:
    """fsitl's steady level, wings-level airspeed at ``throttle`` (thrust = drag)."""
    from scipy.optimize import brentq

    from fdm.model import airspeed_rate_mps2

    def rate(v: float) -> float:
        return float(airspeed_rate_mps2(throttle, v, 0.0, 0.0, af))

    hi = af.prop_zero_thrust_speed_mps * 0.999
    return float(brentq(rate, 5.0, hi)) if rate(5.0) > 0 > rate(hi) else math.nan


def fit_airframe(ap: dict[str, float], base: Airframe) -> Airframe:
    """``base`` with its drag, thrust and rate-loop numbers fitted to ArduPlane's figures
    ``ap`` (measure's keys): level speed at 30 / 50 / 80 % throttle (cd0, thrust_max_n,
    prop_zero_thrust_speed_mps), then roll and pitch 0 -> step tau and overshoot (the rate
    lags' tau and maximum rate, under the scenario's default Table 2 gains)."""
    from dataclasses import replace

    from scipy.optimize import least_squares, minimize

    points = [(u / 100.0, ap[f"throttle {u} %: airspeed_mps"]) for u in (30, 50, 80)]

    def speed_err(x: FloatArray) -> FloatArray:
        af = replace(base, cd0=float(x[0]), thrust_max_n=float(x[1]),
                     prop_zero_thrust_speed_mps=float(x[2]))
        return np.array([level_speed_mps(u, af) / v - 1.0 for u, v in points])

    x = least_squares(lambda x: np.nan_to_num(speed_err(x), nan=1.0),
                      [base.cd0, base.thrust_max_n, base.prop_zero_thrust_speed_mps],
                      bounds=([0.005, 1.0, 20.0], [0.2, 60.0, 120.0])).x
    af = replace(base, cd0=float(x[0]), thrust_max_n=float(x[1]),
                 prop_zero_thrust_speed_mps=float(x[2]))

    def step_fit(axis: str, target_deg: float, af: Airframe) -> Airframe:
        seq = (Phase("trim", 2.0), Phase(f"{axis}+{target_deg:g}", 4.0,
                                          **{f"{axis}_deg": target_deg}))
        key = f"{axis} 0->{target_deg:g} deg"
        tau_a, os_a = ap[f"{key}: tau_s"], ap[f"{key}: overshoot_pct"]

        def make(y: FloatArray) -> Airframe:
            # held to physical ranges: a free fit of the pitch pair ran to a pure integrator
            return replace(af, **{
                f"{axis}_rate_tau_s": min(max(float(math.exp(y[0])), 0.05), 1.0),
                f"{axis}_rate_max_rps": min(max(float(math.exp(y[1])), 0.3), 6.0)})

        def cost(y: FloatArray) -> float:
            m = measure(fly_fsitl(seq, airframe=make(y)), seq)
            tau, os = m.get(f"{key}: tau_s", math.nan), m.get(f"{key}: overshoot_pct", math.nan)
            if not (math.isfinite(tau) and math.isfinite(os)):
                return 1e3
            return ((tau - tau_a) / tau_a) ** 2 + ((os - os_a) / max(os_a, 5.0)) ** 2 * 0.25

        y0 = np.log([getattr(af, f"{axis}_rate_tau_s"), getattr(af, f"{axis}_rate_max_rps")])
        res = minimize(cost, y0, method="Nelder-Mead",
                       options={"xatol": 0.01, "fatol": 1e-5, "maxiter": 120})
        return make(res.x)

    af = step_fit("roll", 20.0, af)
    af = step_fit("pitch", 5.0, af)
    turns = [v for k, v in ap.items() if k.endswith("rate / (g tan(phi)/V)")]
    return replace(af, turn_rate_factor=float(np.mean(turns)))


# ----- output ----------------------------------------------------------------------------

def plot(fsitl: Response, ardupilot: Response, seq: tuple[Phase, ...], out: Path,
         fsitl_label: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    starts = phase_starts_s(seq)
    by_name = {p.name: (starts[k], p) for k, p in enumerate(seq)}
    panels = [
        ("roll", ["roll+20", "roll0", "roll-30", "roll0b"], "roll_rad", math.degrees(1.0),
         "roll (deg)"),
        ("pitch", ["pitch+5", "pitch0"], "pitch_rad", math.degrees(1.0), "pitch (deg)"),
        ("climb", ["pitch+5", "pitch0", "thr50", "thr80", "thr30"], "climb_mps", 1.0,
         "climb (m/s)"),
        ("airspeed", ["thr50", "thr80", "thr30", "level"], "airspeed_mps", 1.0,
         "airspeed (m/s)"),
        ("turn", [f"turn{TURN_BANK_DEG:g}"], "course_rad", math.degrees(1.0),
         "course change (deg)"),
    ]
    files: list[Path] = []
    for name, phases, attr, scale, ylabel in panels:
        present = [by_name[p] for p in phases if p in by_name]
        if not present:
            continue
        t0 = present[0][0] - 1.0
        t1 = present[-1][0] + present[-1][1].duration_s
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for resp, label, style in ((fsitl, fsitl_label, "-"), (ardupilot, "ArduPlane", "--")):
            m = (resp.t_s >= t0) & (resp.t_s < t1)
            y = getattr(resp, attr)[m] * scale
            if name == "turn":
                y = y - y[0]
            ax.plot(resp.t_s[m], y, style, label=label)
        if attr in ("roll_rad", "pitch_rad"):
            tt = np.arange(t0, t1, SAMPLE_DT_S)
            cmd = [setpoint_at(seq, float(t), 0.5)[0 if attr == "roll_rad" else 1] * scale
                   for t in tt]
            ax.plot(tt, cmd, ":", color="grey", label="target")
        ax.set_xlabel("sequence time (s)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        path = out / f"airframe-check-{name}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        files.append(path)
    return files


def check(binary: Path, defaults: Path | None, out: Path, airframe_name: str,
          seq: tuple[Phase, ...] = SEQUENCE, speedup: float = ARDUPLANE_SPEEDUP,
          plots: bool = True) -> dict[str, Any]:
    """Fly both, measure, write DIR/airframe-check.{md,json} (and the PNGs)."""
    out.mkdir(parents=True, exist_ok=True)
    fs = fly_fsitl(seq, airframe_name)
    ap = fly_arduplane(seq, binary, defaults, out / "arduplane", speedup)
    mf, ma = measure(fs, seq), measure(ap, seq)
    label = f"fsitl ({airframe_name})"
    table = table_markdown(mf, ma, label)
    (out / "airframe-check.md").write_text(
        f"# fsitl's airframe `{airframe_name}` against ArduPlane SITL\n\n" + table)
    doc: dict[str, Any] = {
        "airframe": airframe_name, "arduplane": str(binary),
        "defaults": None if defaults is None else str(defaults),
        "sequence": [p.__dict__ for p in seq], "fsitl": mf, "ardupilot": ma,
        "responses": {"fsitl": fs.to_json(), "ardupilot": ap.to_json()},
    }
    (out / "airframe-check.json").write_text(json.dumps(doc, indent=1, allow_nan=True) + "\n")
    if plots:
        doc["plots"] = [str(p) for p in plot(fs, ap, seq, out, label)]
    doc["table"] = table
    return doc


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ardupilot", metavar="PATH", default=None,
                        help="the arduplane SITL binary (default: arduplane on PATH)")
    parser.add_argument("--ardupilot-defaults", metavar="PARM", default=None,
                        help="ArduPlane defaults file (e.g. ../shared/ardupilot/plane.parm)")
    parser.add_argument("--out", metavar="DIR", default="airframe-check",
                        help="where the table, JSON and PNGs go (default: ./airframe-check)")
    parser.add_argument("--airframe", default="default", choices=_airframe_names(),
                        help="fsitl's airframe to check (default: default)")
    parser.add_argument("--speedup", type=float, default=ARDUPLANE_SPEEDUP,
                        help=f"ArduPlane's --speedup (default {ARDUPLANE_SPEEDUP:g})")


def _airframe_names() -> list[str]:
    from fdm.airframe import AIRFRAMES

    return list(AIRFRAMES)


def run(args: argparse.Namespace) -> int:
    from gcs_tools.ardupilot import find_binary

    try:
        binary = find_binary(args.ardupilot)
    except ValueError as exc:
        print(f"fsitl airframe-check: {str(exc).removeprefix('--vehicles ardupilot: ')}",
              file=sys.stderr)
        return 2
    defaults = None
    if args.ardupilot_defaults is not None:
        defaults = Path(args.ardupilot_defaults)
        if not defaults.is_file():
            print(f"fsitl airframe-check: --ardupilot-defaults {defaults}: no such file",
                  file=sys.stderr)
            return 2
    if not args.speedup > 0:
        print("fsitl airframe-check: --speedup must be > 0", file=sys.stderr)
        return 2
    started = time.monotonic()
    try:
        doc = check(binary, defaults, Path(args.out), args.airframe, speedup=args.speedup)
    except RuntimeError as exc:
        print(f"fsitl airframe-check: {exc}", file=sys.stderr)
        return 1
    print(doc["table"], end="")
    print(f"fsitl airframe-check: {args.out}/airframe-check.md, .json, "
          f"{len(doc.get('plots', []))} PNGs ({time.monotonic() - started:.0f} s)",
          file=sys.stderr)
    return 0
