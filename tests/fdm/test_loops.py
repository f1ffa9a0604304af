"""scenarios.pid / fdm.loops / fdm.analysis: margins, the same loops in the discrete sim, limits."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from numpy.typing import NDArray

from fdm import analysis
from fdm.airframe import DEFAULT_AIRFRAME
from fdm.loops import (
    PARALLEL_FROM_AIRCRAFT,
    TABLE2_GAINS,
    TUNED_GAINS,
    Commands,
    InnerLoops,
    LoopGains,
)
from fdm.model import FleetState, initial_state, step
from scenarios.frames import wrap_pi
from scenarios.pid import PidBank, VectorPid

AF = DEFAULT_AIRFRAME
DT = 0.01
# Simulated 2 % settling must be within this factor of the linear prediction.
SETTLE_MARGIN = 1.5


def cruise(n: int = 1) -> FleetState:
    return initial_state(np.tile([0.0, 0.0, -100.0], (n, 1)), 0.0, AF.airspeed_cruise_mps, AF)


def fly(loops: InnerLoops, s: FleetState, cmd: Commands, seconds: float,
        probe: str) -> tuple[FleetState, NDArray[np.float64]]:
    trace = []
    for _ in range(round(seconds / DT)):
        s = step(s, loops.update(s, cmd, DT), AF, DT)
        trace.append(getattr(s, probe).copy())
    return s, np.array(trace)


def settling_time_s(trace: NDArray[np.float64], start: float, target: float) -> float:
    band = 0.02 * abs(target - start)
    outside = np.nonzero(np.abs(trace - target) > band)[0]
    return 0.0 if outside.size == 0 else float(outside[-1] + 1) * DT


_REPORTS = {id(g): analysis.analyse_loops(g, AF) for g in (TABLE2_GAINS, TUNED_GAINS)}


def report(gains: LoopGains, loop: str) -> analysis.LoopReport:
    return next(r for r in _REPORTS[id(gains)] if r.loop == loop)


@pytest.mark.parametrize("gains", [TABLE2_GAINS, TUNED_GAINS], ids=["table2", "tuned"])
def test_linear_loops_are_stable_with_margins(gains: LoopGains) -> None:
    reports = _REPORTS[id(gains)]
    assert [r.loop for r in reports] == ["speed", "pitch", "roll", "yaw"]
    for r in reports:
        assert r.stable and r.max_pole_real < 0.0, r
        assert r.gain_margin_db > 6.0, r
        assert r.phase_margin_deg > 30.0, r
        assert math.isfinite(r.settling_time_s) and r.settling_time_s > r.rise_time_s > 0.0


def test_tuned_gains_settle_faster_than_table2() -> None:
    for loop in ("speed", "pitch", "yaw"):
        assert report(TUNED_GAINS, loop).settling_time_s < 0.5 * report(
            TABLE2_GAINS, loop).settling_time_s
        assert report(TUNED_GAINS, loop).overshoot_pct < 5.0


def test_unstable_gains_are_reported_unstable() -> None:
    bad = TUNED_GAINS.copy()
    bad.pitch.kp, bad.pitch.kd = -1.0, 0.0
    r = next(r for r in analysis.analyse_loops(bad, AF) if r.loop == "pitch")
    assert not r.stable and r.max_pole_real > 0.0


@pytest.mark.parametrize("gains", [TABLE2_GAINS, TUNED_GAINS], ids=["table2", "tuned"])
def test_speed_step_settles_as_analysis_predicts(gains: LoopGains) -> None:
    predicted = report(gains, "speed").settling_time_s
    loops = InnerLoops(1, gains.copy(), AF)
    s = cruise()
    cmd = Commands.hold(s, AF.airspeed_cruise_mps + 0.3)  # small: throttle stays unsaturated
    _s, trace = fly(loops, s, cmd, SETTLE_MARGIN * predicted + 3, "airspeed_mps")
    measured = settling_time_s(trace[:, 0], AF.airspeed_cruise_mps, AF.airspeed_cruise_mps + 0.3)
    print(f"speed step settling: sim {measured:.2f} s, linear {predicted:.2f} s")
    assert measured <= SETTLE_MARGIN * predicted, (measured, predicted)
    assert abs(trace[-1, 0] - (AF.airspeed_cruise_mps + 0.3)) < 0.006


@pytest.mark.parametrize("gains", [TABLE2_GAINS, TUNED_GAINS], ids=["table2", "tuned"])
def test_heading_step_settles_as_analysis_predicts(gains: LoopGains) -> None:
    predicted = report(gains, "yaw").settling_time_s
    loops = InnerLoops(1, gains.copy(), AF)
    s = cruise()
    target = math.radians(10.0)
    cmd = Commands.hold(s, AF.airspeed_cruise_mps)
    cmd.heading_rad[:] = target
    _s, trace = fly(loops, s, cmd, SETTLE_MARGIN * predicted + 3, "heading_rad")
    measured = settling_time_s(trace[:, 0], 0.0, target)
    print(f"heading step settling: sim {measured:.2f} s, linear {predicted:.2f} s")
    assert measured <= SETTLE_MARGIN * predicted, (measured, predicted)
    assert np.max(np.abs(loops.last_roll_cmd_rad)) <= AF.roll_limit_rad


def test_heading_step_across_pi_turns_the_short_way() -> None:
    loops = InnerLoops(1, TUNED_GAINS.copy(), AF)
    s = cruise()
    s.heading_rad[:] = math.radians(170.0)
    cmd = Commands.hold(s, AF.airspeed_cruise_mps)
    cmd.heading_rad[:] = math.radians(-170.0)  # 20 deg to the right, through +-180
    s, trace = fly(loops, s, cmd, 8.0, "roll_rad")
    assert trace[:50, 0].max() > 0.1 and trace[:50, 0].min() > -0.01  # banked right
    assert abs(float(wrap_pi(s.heading_rad - cmd.heading_rad)[0])) < math.radians(0.5)


def test_large_commands_are_clamped_to_the_airframe() -> None:
    loops = InnerLoops(2, TUNED_GAINS.copy(), AF)
    s = cruise(2)
    cmd = Commands.hold(s, 0.0)
    cmd.airspeed_mps[:] = [40.0, 2.0]
    cmd.pitch_rad[:] = [1.2, -1.2]
    cmd.heading_rad[:] = [math.pi / 2, -math.pi / 2]
    peak_bank = 0.0
    for _ in range(round(20.0 / DT)):
        s = step(s, loops.update(s, cmd, DT), AF, DT)
        peak_bank = max(peak_bank, float(np.max(np.abs(loops.last_roll_cmd_rad))))
    assert loops.last_airspeed_cmd_mps == pytest.approx([AF.airspeed_max_mps,
                                                         AF.airspeed_min_mps])
    assert loops.last_pitch_cmd_rad == pytest.approx([AF.pitch_limit_rad, -AF.pitch_limit_rad])
    assert peak_bank == pytest.approx(AF.roll_limit_rad)
    assert np.all(np.abs(s.pitch_rad) <= AF.pitch_limit_rad + 1e-12)


def test_speed_loop_tracks_both_limits_when_level() -> None:
    loops = InnerLoops(2, TUNED_GAINS.copy(), AF)
    s = cruise(2)
    cmd = Commands.hold(s, 0.0)
    cmd.airspeed_mps[:] = [AF.airspeed_max_mps, AF.airspeed_min_mps]
    s, _ = fly(loops, s, cmd, 30.0, "airspeed_mps")
    assert s.airspeed_mps == pytest.approx([AF.airspeed_max_mps, AF.airspeed_min_mps], abs=0.05)
    assert np.all(np.abs(s.pos_ned_m[:, 2] + 100.0) < 2.0)


def test_attitude_mode_flies_roll_pitch_and_passes_throttle() -> None:
    loops = InnerLoops(1, TUNED_GAINS.copy(), AF)
    s = cruise()
    cmd = Commands.hold(s, AF.airspeed_cruise_mps)
    cmd.attitude_mode[:] = True
    cmd.roll_rad[:] = math.radians(25.0)
    cmd.pitch_rad[:] = math.radians(5.0)
    cmd.throttle[:] = 0.8
    act = loops.update(s, cmd, DT)
    assert act.throttle[0] == pytest.approx(0.8)
    s, _ = fly(loops, s, cmd, 3.0, "roll_rad")
    assert s.roll_rad[0] == pytest.approx(math.radians(25.0), abs=math.radians(0.5))
    assert s.pitch_rad[0] == pytest.approx(math.radians(5.0), abs=math.radians(0.5))
    assert loops.last_roll_cmd_rad[0] == pytest.approx(math.radians(25.0))


def test_gains_are_live() -> None:
    loops = InnerLoops(1, TABLE2_GAINS.copy(), AF)
    s = cruise()
    cmd = Commands.hold(s, AF.airspeed_cruise_mps + 2.0)
    before = loops.update(s, cmd, DT).throttle[0]
    loops.reset()
    loops.gains.speed.kp = 0.0
    after = loops.update(s, cmd, DT).throttle[0]
    assert before == pytest.approx(1.0)  # 2 m/s x 1.5 saturates
    assert after < 0.5  # only feed-forward + a tiny integral left
    assert TABLE2_GAINS.speed.kp == 1.5  # the shared default was not mutated


def test_pid_derivative_on_measurement_has_no_setpoint_kick() -> None:
    pid = VectorPid(2, kp=0.0, ki=0.0, kd=1.0, deriv_tau_s=0.05)
    pid.update(np.zeros(2), np.zeros(2), DT)
    u = pid.update(np.array([10.0, 0.0]), np.array([0.0, 0.1]), DT)
    assert u[0] == 0.0  # setpoint step: no kick
    assert u[1] == pytest.approx(-1.0 * 0.1 / (0.05 + DT))  # backward-Euler filtered dy/dt


def test_pid_anti_windup_and_reset_mask() -> None:
    pid = VectorPid(2, kp=1.0, ki=1.0, kd=0.0, out_min=-1.0, out_max=1.0)
    for _ in range(1000):
        u = pid.update(np.array([5.0, 0.5]), np.zeros(2), DT)
    assert u[0] == 1.0
    assert pid.integral[0] < 1e-9  # saturated from the first sample: never integrated
    assert pid.integral[1] == pytest.approx(0.5, abs=0.02)  # grew until u hit the limit
    # Error reverses: the unwound integrator lets the output leave saturation at once.
    u = pid.update(np.array([-0.5, 0.0]), np.zeros(2), DT)
    assert u[0] == pytest.approx(-0.5, abs=0.01)
    pid.reset(np.array([False, True]))
    assert pid.integral[1] == 0.0 and pid.integral[0] != 0.0


def test_pid_wraps_angle_errors() -> None:
    pid = VectorPid(1, kp=1.0, ki=0.0, kd=0.0, wrap_error=True)
    u = pid.update(np.array([math.radians(-179.0)]), np.array([math.radians(179.0)]), DT)
    assert u[0] == pytest.approx(math.radians(2.0))
    assert wrap_pi(np.array([math.pi, -math.pi, 3 * math.pi]))[0] == pytest.approx(math.pi)
    assert np.all(wrap_pi(np.array([-math.pi, 3 * math.pi])) == pytest.approx(math.pi))


def test_loops_command_prints_table_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    analysis.configure(parser)
    assert analysis.run(parser.parse_args(["--gains", "tuned", "--json"])) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["gains"] == "tuned" and len(data["loops"]) == 4
    assert all(row["stable"] for row in data["loops"])
    assert analysis.run(parser.parse_args([])) == 0
    out = capsys.readouterr().out
    assert "table2" in out and "yaw" in out
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--gains", "bogus"])
    assert exc.value.code == 2


def test_prime_records_the_commands_before_any_update() -> None:
    """NAV_CONTROLLER_OUTPUT at t = 0 must show the targets, not the placeholders (0 heading)."""
    s = initial_state(np.tile([0.0, 0.0, -100.0], (2, 1)), np.radians([45.0, 90.0]),
                      AF.airspeed_cruise_mps, AF)
    loops = InnerLoops(2)
    cmd = Commands(
        attitude_mode=np.array([False, True]),
        airspeed_mps=np.array([99.0, 15.0]),  # aircraft 0: above ASPD_MAX, clamped
        pitch_rad=np.array([0.05, 0.1]),
        heading_rad=np.radians([55.0, 0.0]),  # aircraft 0: 10 deg right of its heading
        roll_rad=np.array([0.0, 2.0]),  # aircraft 1: beyond the roll limit, clamped
        throttle=np.array([0.5, 0.5]),
    )
    loops.prime(s, cmd)
    assert np.degrees(loops.last_heading_cmd_rad) == pytest.approx([55.0, 90.0])
    assert loops.last_airspeed_cmd_mps == pytest.approx([AF.airspeed_max_mps, s.airspeed_mps[1]])
    assert loops.last_pitch_cmd_rad == pytest.approx([0.05, 0.1])
    p_bank = TABLE2_GAINS.yaw.kp * math.radians(10.0)  # the yaw loop's proportional answer
    assert loops.last_roll_cmd_rad == pytest.approx([p_bank, AF.roll_limit_rad])
    # priming runs no loop: the first update still starts from empty PID memories
    fresh = InnerLoops(2)
    a, b = loops.update(s, cmd, DT), fresh.update(s, cmd, DT)
    for name in ("aileron", "elevator", "throttle"):
        assert getattr(a, name) == pytest.approx(getattr(b, name))
    assert loops.last_roll_cmd_rad == pytest.approx(fresh.last_roll_cmd_rad)


@pytest.mark.parametrize("n", [4, 300])  # 300: the bank's constants are stride-0 views
def test_pid_bank_rows_give_the_bits_of_vector_pids(n: int) -> None:
    # the vehicle's three loops as one bank: each row must be the VectorPid it stands for,
    # through saturation (a zero lower limit), heading wraps, resets and live gain changes
    rng = np.random.default_rng(5)
    lo, hi = (-1.0, 0.0, -0.7), (1.0, 1.0, 0.7)
    gains = [[1.5, 0.1, 0.8], [1.0, 0.5, 0.05], [1.2, 0.05, 0.6]]
    pids = [VectorPid(n, gains[r][0], gains[r][1], gains[r][2], 0.05, wrap_error=r == 2)
            for r in range(3)]
    bank = PidBank(n, 3, wrap_rows=(2,))
    limits = bank.limits(lo, hi)
    for k in range(400):
        if k % 97 == 50:
            gains[1][0] *= 1.3
            pids[1].kp = gains[1][0]
        kp, ki, kd = ([g[j] for g in gains] for j in range(3))
        bank.set_gains(kp, ki, kd, 0.05)
        sp = rng.uniform(-4, 4, (3, n))
        y = rng.uniform(-4, 4, (3, n))
        ff = np.zeros((3, n))
        ff[1] = rng.uniform(0, 1, n)
        u = bank.update(sp, y.copy(), 0.01, ff, limits)
        for r, pid in enumerate(pids):
            ref = pid.update(sp[r], y[r], 0.01, feedforward=ff[r] if r == 1 else 0.0,
                             out_min=lo[r], out_max=hi[r])
            assert ref.tobytes() == u[r].tobytes(), (k, r)
        if k % 31 == 7:
            mask = rng.random(n) < 0.5
            bank.reset(slice(1, 3), mask)
            pids[1].reset(mask)
            pids[2].reset(mask)


@pytest.mark.parametrize(("n", "threads"),
                         [(3, 1), (300, 1), (PARALLEL_FROM_AIRCRAFT + 5, 2)])
def test_fly_is_the_loop_of_update_and_step(n: int, threads: int) -> None:
    # FleetCore's period (InnerLoops.fly, one compiled call) against the substeps it stands
    # for, through attitude-mode aircraft, disarmed ones, wind, saturation and a stall; on
    # two threads, slices of a fleet with a wind of its own per aircraft
    rng = np.random.default_rng(9)
    s0 = initial_state(rng.uniform(-100, 100, (n, 3)), rng.uniform(-3, 3, n),
                       rng.uniform(8, 30, n), AF)
    a, b = InnerLoops(n, TABLE2_GAINS.copy(), AF), InnerLoops(n, TABLE2_GAINS.copy(), AF)
    a.threads = threads
    sa, sb = s0, s0.copy()
    wind = np.array([2.0, -1.0, 0.3]) if threads == 1 else rng.uniform(-3, 3, (n, 3))
    for period in range(40 if n < 1000 else 8):
        cmd = Commands(attitude_mode=rng.random(n) < 0.3,
                       airspeed_mps=rng.uniform(5, 40, n), pitch_rad=rng.uniform(-0.6, 0.6, n),
                       heading_rad=rng.uniform(-4, 4, n), roll_rad=rng.uniform(-1, 1, n),
                       throttle=rng.uniform(-0.2, 1.2, n))
        disarmed = rng.random(n) < 0.2
        sa, act_a = a.fly(sa, cmd, DT, 5, disarmed, wind)
        targets = b.targets(cmd)
        for _ in range(5):
            act_b = b.update(sb, cmd, DT, targets)
            act_b.throttle = np.where(disarmed, 0.0, act_b.throttle)
            sb = step(sb, act_b, AF, DT, wind)
        for name in ("pos_ned_m", "airspeed_mps", "flight_path_rad", "heading_rad", "roll_rad",
                     "roll_rate_rps", "pitch_rad", "pitch_rate_rps", "throttle", "energy_j"):
            assert getattr(sa, name).tobytes() == getattr(sb, name).tobytes(), (period, name)
        for name in ("aileron", "elevator", "throttle"):
            assert getattr(act_a, name).tobytes() == getattr(act_b, name).tobytes(), name
        for name in ("last_roll_cmd_rad", "last_pitch_cmd_rad", "last_heading_cmd_rad",
                     "last_airspeed_cmd_mps"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
        assert a._bank.mem.tobytes() == b._bank.mem.tobytes()
        assert (a._bank.has_prev == b._bank.has_prev).all()
