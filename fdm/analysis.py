"""Linear analysis of the inner loops with python-control, and the ``fsitl loops`` command.

Interface: ``LoopReport`` (dataclass), ``plants(airframe) -> dict[str, control.TransferFunction]``,
``analyse_loops(gains, airframe) -> list[LoopReport]``; command module ``configure(parser)``
(``--gains table2|tuned``, ``--json``) and ``run(args) -> int``.

The plants are the fdm.model equations linearized about level cruise trim, using the model's
own functions (airspeed_rate_mps2 differentiated numerically; the roll / pitch coefficients
at cruise), so what is analysed is what is simulated. Each plant also carries the dt/2
sample-and-hold delay of loops run every dt (first-order Pade), so gain margins are finite:
    speed  throttle cmd -> V:    b_V / ((s + a_V)(tau_m s + 1))
    pitch  elevator -> theta:    b_q / (s (s + a_q))
    roll   aileron -> phi:       b_p / (s (s + a_p)),  loop aileron = kp (phi_c - phi) - kd p
    yaw    bank cmd -> psi:      closed roll loop x (g / V) / s        (tan phi ~ phi)
C(s) = Kp + Ki/s + Kd s/(tau s + 1) is built from control.tf (0.10 has no pid()). Margins come
from the open loop C P; the step response from the reference as the loops fly it: derivative
on the measurement (so Y/R = (F + Kp + Ki/s) P / (1 + C P)), F = the speed loop's trim
feed-forward d(trim throttle)/dV. The loops run at the physics rate (100 Hz), far above every
crossover, so the continuous analysis (plus the hold delay) stands for the discrete loops.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass

import control
import numpy as np
from numpy.typing import NDArray

from fdm.airframe import DEFAULT_AIRFRAME, Airframe
from fdm.loops import TABLE2_GAINS, TUNED_GAINS, LoopGains, PidGains
from fdm.model import airspeed_rate_mps2, pitch_coefficients, roll_coefficients, trim_throttle
from scenarios.links import PHYSICS_DT_S

Poly = NDArray[np.float64]


@dataclass
class LoopReport:
    loop: str  # speed | pitch | roll | yaw
    plant: str  # input -> output
    stable: bool
    max_pole_real: float  # largest real part of the closed-loop poles (1/s)
    rise_time_s: float  # 10 % -> 90 %
    settling_time_s: float  # within 2 % of the final value
    overshoot_pct: float
    gain_margin_db: float  # inf when the phase never crosses -180 deg
    phase_margin_deg: float
    crossover_rps: float  # gain crossover of the open loop


@dataclass(frozen=True)
class _Loop:
    name: str
    plant: str
    num_p: Poly  # plant numerator / denominator, highest power first
    den_p: Poly
    num_c: Poly  # controller
    den_c: Poly
    num_r: Poly  # reference path: Y/R = num_r num_p / (den_c den_p + num_c num_p)


def _speed_coefficients(airframe: Airframe) -> tuple[float, float, float]:
    """(a_V, b_V, F) of V' = -a_V dV + b_V dthr at cruise, and F = d trim / dV."""
    v = airframe.airspeed_cruise_mps
    thr = float(trim_throttle(v, airframe))
    h_v, h_t = 1e-3, 1e-4

    def vdot(t: float, vv: float) -> float:
        return float(airspeed_rate_mps2(t, vv, 0.0, 0.0, airframe))

    a_v = -(vdot(thr, v + h_v) - vdot(thr, v - h_v)) / (2 * h_v)
    b_v = (vdot(thr + h_t, v) - vdot(thr - h_t, v)) / (2 * h_t)
    ff = float(trim_throttle(v + h_v, airframe) - trim_throttle(v - h_v, airframe)) / (2 * h_v)
    return a_v, b_v, ff


def _pid_polys(g: PidGains, tau_s: float, ff: float = 0.0) -> tuple[Poly, Poly, Poly]:
    """C = Kp + Ki/s + Kd s/(tau s+1) = num_c / (s (tau s + 1)); and the reference numerator."""
    den_c = np.array([tau_s, 1.0, 0.0])
    num_c = np.polyadd(
        np.polyadd(g.kp * np.array([tau_s, 1.0, 0.0]), g.ki * np.array([tau_s, 1.0])),
        g.kd * np.array([1.0, 0.0, 0.0]),
    )
    num_r = np.polymul(np.array([g.kp + ff, g.ki]), np.array([tau_s, 1.0]))
    return _p(num_c), den_c, _p(num_r)


def _p(x: object) -> Poly:
    return np.asarray(x, dtype=np.float64)


def _loops(gains: LoopGains, airframe: Airframe, loop_dt_s: float = PHYSICS_DT_S) -> list[_Loop]:
    v = airframe.airspeed_cruise_mps
    tau = gains.deriv_tau_s
    a_v, b_v, ff = _speed_coefficients(airframe)
    a_q, b_q = (float(x) for x in pitch_coefficients(v, airframe))
    a_p, b_p = (float(x) for x in roll_coefficients(v, airframe))

    # Sample-and-hold of a loop running every loop_dt_s: a dt/2 delay, first-order Pade.
    hold = loop_dt_s / 2.0
    d_num, d_den = np.array([-hold / 2.0, 1.0]), np.array([hold / 2.0, 1.0])

    def with_hold(num: Poly, den: Poly) -> tuple[Poly, Poly]:
        return _p(np.polymul(num, d_num)), _p(np.polymul(den, d_den))

    out: list[_Loop] = []
    nc, dc, nr = _pid_polys(gains.speed, tau, ff)
    out.append(_Loop("speed", "throttle->V", *with_hold(
        np.array([b_v]), _p(np.polymul([1.0, a_v], [airframe.motor_tau_s, 1.0]))), nc, dc, nr))
    nc, dc, nr = _pid_polys(gains.pitch, tau)
    out.append(_Loop("pitch", "elev->theta", *with_hold(np.array([b_q]),
                                                         np.array([1.0, a_q, 0.0])), nc, dc, nr))
    kp, kd = gains.roll_kp, gains.roll_kd
    out.append(_Loop("roll", "aileron->phi", *with_hold(np.array([b_p]),
                                                        np.array([1.0, a_p, 0.0])),
                     np.array([kd, kp]), np.array([1.0]), np.array([kp])))
    # Closed roll loop phi/phi_c, then heading integrates g/V tan(phi).
    roll_den = np.array([1.0, a_p + kd * b_p, kp * b_p])
    g_over_v = airframe.gravity_mps2 / v
    nc, dc, nr = _pid_polys(gains.yaw, tau)
    out.append(_Loop("yaw", "phi_cmd->psi", *with_hold(
        np.array([kp * b_p * g_over_v]), _p(np.polymul(roll_den, [1.0, 0.0]))), nc, dc, nr))
    return out


def plants(airframe: Airframe = DEFAULT_AIRFRAME) -> dict[str, control.TransferFunction]:
    """The linearized plant of each loop (the yaw plant includes the closed roll loop)."""
    return {lp.name: control.tf(lp.num_p, lp.den_p) for lp in _loops(TABLE2_GAINS, airframe)}


def _finite_or_inf(x: float) -> float:
    return float(x) if x is not None and np.isfinite(x) else math.inf


def _report(lp: _Loop) -> LoopReport:
    open_loop = control.tf(np.polymul(lp.num_c, lp.num_p), np.polymul(lp.den_c, lp.den_p))
    cl_den = np.polyadd(np.polymul(lp.den_c, lp.den_p), np.polymul(lp.num_c, lp.num_p))
    reference = control.tf(np.polymul(lp.num_r, lp.num_p), cl_den)
    poles = np.roots(cl_den)
    max_real = float(np.max(poles.real))
    stable = max_real < 0.0
    gm, pm, _sm, _wpc, wgc, _wms = control.stability_margins(open_loop)
    gm_db = 20.0 * math.log10(gm) if gm is not None and np.isfinite(gm) and gm > 0 else math.inf
    if stable:
        t_end = min(600.0, max(20.0, 10.0 / -max_real))
        t = np.linspace(0.0, t_end, 8001)
        info = control.step_info(reference, T=t, SettlingTimeThreshold=0.02)
        rise, settle, over = info["RiseTime"], info["SettlingTime"], info["Overshoot"]
    else:
        rise = settle = over = math.inf
    return LoopReport(
        loop=lp.name,
        plant=lp.plant,
        stable=stable,
        max_pole_real=max_real,
        rise_time_s=float(rise),
        settling_time_s=float(settle),
        overshoot_pct=float(over),
        gain_margin_db=gm_db,
        phase_margin_deg=_finite_or_inf(pm),
        crossover_rps=_finite_or_inf(wgc),
    )


def analyse_loops(
    gains: LoopGains = TABLE2_GAINS,
    airframe: Airframe = DEFAULT_AIRFRAME,
    loop_dt_s: float = PHYSICS_DT_S,
) -> list[LoopReport]:
    """Stability, step figures and margins of the speed, pitch, roll and yaw loops at cruise.

    loop_dt_s: the period the discrete loops run at (their sample-and-hold delay is modelled).
    """
    return [_report(lp) for lp in _loops(gains, airframe, loop_dt_s)]


GAIN_SETS: dict[str, LoopGains] = {"table2": TABLE2_GAINS, "tuned": TUNED_GAINS}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gains", choices=sorted(GAIN_SETS), default="table2",
                        help="gain set: the article's Table 2 (default) or this airframe's tuning")
    parser.add_argument("--json", action="store_true", help="print the reports as JSON")


def _fmt(x: float, digits: int = 2) -> str:
    return "inf" if math.isinf(x) else f"{x:.{digits}f}"


def run(args: argparse.Namespace) -> int:
    name = str(getattr(args, "gains", "table2"))
    if name not in GAIN_SETS:
        print(f"fsitl loops: error: --gains must be one of {', '.join(sorted(GAIN_SETS))}")
        return 2
    reports = analyse_loops(GAIN_SETS[name], DEFAULT_AIRFRAME)
    if getattr(args, "json", False):
        rows = [
            {k: (None if isinstance(v, float) and math.isinf(v) else v)
             for k, v in asdict(r).items()}
            for r in reports
        ]
        print(json.dumps({"gains": name, "loops": rows}, indent=2))
        return 0

    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"inner loops at cruise {DEFAULT_AIRFRAME.airspeed_cruise_mps:g} m/s, "
                        f"gains {name}")
    for col in ("loop", "plant", "stable", "rise s", "settle 2% s", "overshoot %",
                "GM dB", "PM deg", "wc rad/s"):
        table.add_column(col)
    for r in reports:
        table.add_row(r.loop, r.plant, "yes" if r.stable else "NO", _fmt(r.rise_time_s),
                      _fmt(r.settling_time_s), _fmt(r.overshoot_pct, 1), _fmt(r.gain_margin_db, 1),
                      _fmt(r.phase_margin_deg, 1), _fmt(r.crossover_rps))
    Console(width=max(100, Console().width)).print(table)
    return 0
