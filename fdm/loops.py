"""Inner loops of every aircraft: speed / pitch / yaw PIDs and a roll PD loop -> actuators.

Interface: ``PidGains``, ``LoopGains``, ``TABLE2_GAINS``, ``TUNED_GAINS``, ``Commands``,
``InnerLoops(n, gains, airframe)`` with ``targets(cmd) -> Targets`` (once per control
period), ``update(state, cmd, dt_s, targets=None) -> Actuators`` (one substep), ``fly(state,
cmd, dt_s, substeps, disarmed, wind, targets=None) -> (state, actuators)`` (FleetCore's
control period: substeps x (update, disarmed throttle 0, fdm.model.step) in one compiled
call, bit for bit those calls; with ``loops.threads`` > 1 and at least
PARALLEL_FROM_AIRCRAFT aircraft, the fleet split into that many slices flown on numba's
threads, bit for bit the same; ``use_threads(k)`` sets it and compiles that kernel when it
will be used), ``reset(mask)``, ``compile_kernels()`` (compile or load fly's kernel before a
flight; ``compile_sliced_kernel()`` the threaded one), and the last commands actually flown
(``last_roll_cmd_rad``, ``last_pitch_cmd_rad``, ``last_heading_cmd_rad``,
``last_airspeed_cmd_mps``) for NAV_CONTROLLER_OUTPUT; ``prime(state, cmd)`` sets them before
the first update (else they read 0 / cruise until the loops have run once). ``gains`` and
``airframe`` are live: fdm.params may mutate ``loops.gains.speed.kp`` or assign a new
``loops.airframe``; the next update uses them.

Velocity mode (attitude_mode False): airspeed PID -> throttle around trim(V_cmd)
(feed-forward), pitch PID -> elevator, yaw PID -> bank command (within the roll limit) -> roll
PD -> aileron. Attitude mode: roll target -> roll PD, pitch target -> pitch PID, throttle
passed through; the speed and yaw PIDs are held reset so a return to velocity mode starts clean.
Commanded airspeed is clamped to [airspeed_min, airspeed_max], pitch to the pitch limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fdm.airframe import DEFAULT_AIRFRAME, Airframe
from fdm.model import (
    _C_DT,
    _C_THR_MAX,
    _C_THR_MIN,
    A_AILERON,
    A_ELEVATOR,
    A_THROTTLE,
    TRIM_DT_S,
    X_AIRSPEED,
    X_HEADING,
    X_PITCH,
    X_ROLL,
    X_ROLL_RATE,
    Actuators,
    FleetState,
    model_constants,
    pack_state,
    step_fleet,
    trim_throttle_element,
    unpack_actuators,
    unpack_state,
    wind_rows,
)
from scenarios.fastnp import as_fleet, clip
from scenarios.frames import wrap_pi
from scenarios.kernels import clip_keep, jit, jit_parallel, pid_element, pid_reset_element
from scenarios.pid import PidBank, PidLimits

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass
class PidGains:
    kp: float
    ki: float
    kd: float


@dataclass
class LoopGains:
    """Speed: throttle per m/s; pitch: elevator per rad; yaw: bank rad per rad of heading.

    roll_kp: aileron per rad of bank error; roll_kd: aileron per rad/s of roll rate.
    """

    speed: PidGains
    pitch: PidGains
    yaw: PidGains
    roll_kp: float
    roll_kd: float
    deriv_tau_s: float

    def copy(self) -> LoopGains:
        return LoopGains(
            speed=PidGains(self.speed.kp, self.speed.ki, self.speed.kd),
            pitch=PidGains(self.pitch.kp, self.pitch.ki, self.pitch.kd),
            yaw=PidGains(self.yaw.kp, self.yaw.ki, self.yaw.kd),
            roll_kp=self.roll_kp,
            roll_kd=self.roll_kd,
            deriv_tau_s=self.deriv_tau_s,
        )


# Article Table 2: longitudinal (speed and pitch) 1.5 / 0.1 / 0.8, lateral (yaw) 1.2 / 0.05 /
# 0.6. The article has no roll loop; roll_kp / roll_kd place the closed roll loop at
# wn ~ 4.5 rad/s, zeta ~ 0.86 on DEFAULT_AIRFRAME (see fdm.analysis). tau = 0.05 s filters
# the derivative well above every loop's crossover.
TABLE2_GAINS = LoopGains(
    speed=PidGains(1.5, 0.1, 0.8),
    pitch=PidGains(1.5, 0.1, 0.8),
    yaw=PidGains(1.2, 0.05, 0.6),
    roll_kp=1.0,
    roll_kd=0.05,
    deriv_tau_s=0.05,
)

# Table 2 is stable with wide margins on DEFAULT_AIRFRAME but slow: its large Kd on the
# measured speed / pitch rate over-damps and its Ki leaves a slow integral tail (closed-loop
# poles at -0.07 1/s), so 2 % settling is speed 15.4 s, pitch 19.5 s, yaw 37.7 s (`fsitl loops`).
# TUNED_GAINS (grid search over the same linear plants, GM >= 10 dB, PM >= 45 deg, overshoot
# <= 5 %, then backed off to keep the actuators out of saturation for ordinary steps) settles
# speed 1.1 s, pitch 0.9 s, yaw 3.2 s with PM >= 73 deg and GM >= 22 dB. Table 2 stays default.
TUNED_GAINS = LoopGains(
    speed=PidGains(1.0, 0.05, 0.05),
    pitch=PidGains(2.5, 0.1, 0.3),
    yaw=PidGains(1.6, 0.01, 0.1),
    roll_kp=1.0,
    roll_kd=0.05,
    deriv_tau_s=0.05,
)


@dataclass
class Commands:
    """Per-aircraft targets, arrays (N,).

    attitude_mode True: fly roll_rad / pitch_rad / throttle (SET_ATTITUDE_TARGET);
    False: fly airspeed_mps / pitch_rad / heading_rad (velocity setpoints).
    """

    attitude_mode: BoolArray
    airspeed_mps: FloatArray
    pitch_rad: FloatArray
    heading_rad: FloatArray
    roll_rad: FloatArray
    throttle: FloatArray

    @staticmethod
    def hold(state: FleetState, airspeed_mps: float) -> Commands:
        """Velocity-mode commands that keep each aircraft's current heading, level, at a speed."""
        n = state.n
        return Commands(
            attitude_mode=np.zeros(n, dtype=np.bool_),
            airspeed_mps=np.full(n, float(airspeed_mps)),
            pitch_rad=np.zeros(n),
            heading_rad=state.heading_rad.copy(),
            roll_rad=np.zeros(n),
            throttle=state.throttle.copy(),
        )


# Rows of a Targets' packed buffer tg (the loops' kernel reads it): the PID bank's setpoints,
# feed-forwards and output limits (bank rows _PITCH, _SPEED, _YAW), then the attitude-mode
# roll and throttle and the velocity-mode flag (1.0 / 0.0)
_PITCH, _SPEED, _YAW = 0, 1, 2
_T_SP, _T_FF, _T_LO, _T_HI = 0, 3, 6, 9
_T_ROLL, _T_THROTTLE, _T_VEL, _T_ROWS = 12, 13, 14, 15
_HELD = slice(_SPEED, _YAW + 1)


@dataclass(frozen=True)
class Targets:
    """What update() derives from one Commands alone: compute once per control period
    (``InnerLoops.targets``) and pass it to every physics substep of that period. The float
    arrays are rows of ``tg``, the (15, N) buffer the kernel reads."""

    airframe: Airframe  # the airframe they were clamped to (a PARAM_SET replaces it)
    vel: BoolArray  # velocity mode
    att: BoolArray
    any_att: bool
    airspeed_mps: FloatArray  # clamped to the airframe's speed range
    pitch_rad: FloatArray  # clamped to its pitch limit
    trim_throttle: FloatArray  # level trim of airspeed_mps: the speed loop's feed-forward
    throttle: FloatArray  # attitude-mode throttle, clamped
    roll_rad: FloatArray  # attitude-mode roll, clamped
    # the PID bank's (3, N) rows (_PITCH, _SPEED, _YAW): setpoints, feed-forward, limits
    pid_setpoint: FloatArray
    pid_feedforward: FloatArray
    pid_limits: PidLimits
    tg: FloatArray


@jit
def _targets_kernel(att: BoolArray, airspeed: FloatArray, pitch: FloatArray,
                    heading: FloatArray, throttle: FloatArray, roll: FloatArray, c: FloatArray,
                    v_min: float, v_max: float, pitch_lim: float, roll_lim: float,
                    tg: FloatArray) -> bool:
    """InnerLoops.targets' rows of tg but the limits, aircraft by aircraft: _targets' clips
    (np.clip's with scalar bounds), the speed's trim feed-forward, the attitude-mode roll
    and throttle clipped, the velocity-mode flag; whether any aircraft is in attitude mode."""
    any_att = False
    for i in range(att.shape[0]):
        v_cmd = clip_keep(airspeed[i], v_min, v_max)
        tg[_T_SP + _PITCH, i] = clip_keep(pitch[i], -pitch_lim, pitch_lim)
        tg[_T_SP + _SPEED, i] = v_cmd
        tg[_T_SP + _YAW, i] = heading[i]
        tg[_T_FF + _PITCH, i] = 0.0  # the pitch and yaw loops have none (0 + kp e as 0.0 + )
        tg[_T_FF + _SPEED, i] = trim_throttle_element(c, v_cmd)
        tg[_T_FF + _YAW, i] = 0.0
        tg[_T_THROTTLE, i] = clip_keep(throttle[i], c[_C_THR_MIN], c[_C_THR_MAX])
        tg[_T_ROLL, i] = clip_keep(roll[i], -roll_lim, roll_lim)
        tg[_T_VEL, i] = 0.0 if att[i] else 1.0
        any_att = any_att or att[i]
    return any_att


# Rows of the loops' last commands (4, N), InnerLoops.last_*
_L_ROLL, _L_PITCH, _L_HEADING, _L_AIRSPEED = 0, 1, 2, 3


@jit
def loops_fleet(x: FloatArray, tg: FloatArray, mem: FloatArray, has_prev: BoolArray,
                gains: FloatArray, wrap: BoolArray, roll_pd: FloatArray, dt: float,
                act: FloatArray, last: FloatArray) -> None:
    """Every aircraft's actuators act[:, i] and last commands last[:, i] for one substep from
    its state x[:, i] (fdm.model X_* rows); the bank's memory (scenarios.pid) is updated.
    (The aircraft's body is this loop's, not a function per aircraft: a call per aircraft
    cost numba several times the arithmetic.)"""
    for i in range(x.shape[1]):
        vel = tg[_T_VEL, i] != 0.0
        # Speed: feed-forward the level trim of the target speed, PID the remainder. Pitch
        # -> elevator within -1..1, yaw -> bank within the roll limit.
        elevator = pid_element(mem, has_prev, gains, _PITCH, i, tg[_T_SP + _PITCH, i],
                               x[X_PITCH, i], wrap[_PITCH], dt, tg[_T_FF + _PITCH, i],
                               tg[_T_LO + _PITCH, i], tg[_T_HI + _PITCH, i], True)
        thr_pid = pid_element(mem, has_prev, gains, _SPEED, i, tg[_T_SP + _SPEED, i],
                              x[X_AIRSPEED, i], wrap[_SPEED], dt, tg[_T_FF + _SPEED, i],
                              tg[_T_LO + _SPEED, i], tg[_T_HI + _SPEED, i], True)
        bank_pid = pid_element(mem, has_prev, gains, _YAW, i, tg[_T_SP + _YAW, i],
                               x[X_HEADING, i], wrap[_YAW], dt, tg[_T_FF + _YAW, i],
                               tg[_T_LO + _YAW, i], tg[_T_HI + _YAW, i], True)
        if vel:
            roll_cmd, throttle = bank_pid, thr_pid
            last[_L_HEADING, i] = tg[_T_SP + _YAW, i]
            last[_L_AIRSPEED, i] = tg[_T_SP + _SPEED, i]
        else:
            # Loops not flown in attitude mode keep no memory (no windup while unused); no
            # heading / speed target: report the flown values (zero error).
            for r in range(_SPEED, _YAW + 1):
                pid_reset_element(mem, has_prev, r, i)
            roll_cmd, throttle = tg[_T_ROLL, i], tg[_T_THROTTLE, i]
            last[_L_HEADING, i] = x[X_HEADING, i]
            last[_L_AIRSPEED, i] = x[X_AIRSPEED, i]
        last[_L_ROLL, i] = roll_cmd
        last[_L_PITCH, i] = tg[_T_SP + _PITCH, i]
        aileron = roll_pd[0] * (roll_cmd - x[X_ROLL, i]) - roll_pd[1] * x[X_ROLL_RATE, i]
        act[A_AILERON, i] = clip_keep(aileron, -1.0, 1.0)
        act[A_ELEVATOR, i] = elevator
        act[A_THROTTLE, i] = throttle


# fly_fleet compiles fdm.model.step_fleet into itself: numba's cache of it is keyed by this
# file alone, so a change to step_fleet needs this file touched (or the cache cleared)
@jit
def fly_fleet(x: FloatArray, pos: FloatArray, tg: FloatArray, mem: FloatArray,
              has_prev: BoolArray, gains: FloatArray, wrap: BoolArray, roll_pd: FloatArray,
              c: FloatArray, wind: FloatArray, disarmed: BoolArray, substeps: int,
              act: FloatArray, last: FloatArray) -> None:
    """substeps x (loops_fleet, disarmed throttle 0, fdm.model.step_fleet), x and pos in
    place."""
    for _ in range(substeps):
        loops_fleet(x, tg, mem, has_prev, gains, wrap, roll_pd, c[_C_DT], act, last)
        for i in range(x.shape[1]):
            if disarmed[i]:
                act[A_THROTTLE, i] = 0.0
        step_fleet(c, pos, x, act, wind, pos, x)


# Each aircraft's loops and physics read only its own columns, so slices of the fleet can be
# flown on several threads with the same bits. Below this many aircraft a thread's wake-up
# costs more than its half of the work.
PARALLEL_FROM_AIRCRAFT = 2048


@jit_parallel
def fly_fleet_sliced(x: FloatArray, pos: FloatArray, tg: FloatArray, mem: FloatArray,
                     has_prev: BoolArray, gains: FloatArray, wrap: BoolArray,
                     roll_pd: FloatArray, c: FloatArray, wind: FloatArray,
                     disarmed: BoolArray, substeps: int, act: FloatArray, last: FloatArray,
                     slices: int) -> None:
    """fly_fleet on ``slices`` contiguous slices of the fleet, in parallel (prange)."""
    n = x.shape[1]
    for k in numba.prange(slices):
        a, b = k * n // slices, (k + 1) * n // slices
        w = wind if wind.shape[0] == 1 else wind[a:b]
        fly_fleet(x[:, a:b], pos[a:b], tg[:, a:b], mem[:, :, a:b], has_prev[:, a:b], gains,
                  wrap, roll_pd, c, w, disarmed[a:b], substeps, act[:, a:b], last[:, a:b])


@dataclass
class InnerLoops:
    n: int
    gains: LoopGains = field(default_factory=TABLE2_GAINS.copy)
    airframe: Airframe = DEFAULT_AIRFRAME
    # fly's threads: 1 unless the caller owns the process's cores (one batch flight; not a
    # sweep's workers, which already fill them, nor Dask's threads: numba's default thread
    # pool must not be entered by two threads at once)
    threads: int = 1

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"InnerLoops needs n >= 1, got {self.n}")
        # speed, pitch and yaw run as the rows of one bank: the law of scenarios.pid, a row
        # bit for bit the VectorPid it stands for, at a third of the array operations
        self._bank = PidBank(self.n, 3, wrap_rows=(_YAW,))
        self._sync_gains()
        self._limits: tuple[Airframe | None, PidLimits] = (None, self._bank.limits((), ()))
        self._roll_gains: tuple[float, float] = (math.nan, math.nan)
        self._roll_pd = np.array(self._roll_gains)  # roll_kp, roll_kd for the kernel
        # Placeholders until prime() or update() records real commands.
        self.last_roll_cmd_rad = np.zeros(self.n)
        self.last_pitch_cmd_rad = np.zeros(self.n)
        self.last_heading_cmd_rad = np.zeros(self.n)
        self.last_airspeed_cmd_mps = np.full(self.n, self.airframe.airspeed_cruise_mps)

    def _sync_gains(self) -> None:
        g = self.gains
        p, s, y = g.pitch, g.speed, g.yaw
        self._bank.set_gains((p.kp, s.kp, y.kp), (p.ki, s.ki, y.ki), (p.kd, s.kd, y.kd),
                             g.deriv_tau_s)

    def use_threads(self, threads: int) -> None:
        """fly on ``threads`` threads from now on (see ``threads``); the threaded kernel is
        compiled now if this fleet is large enough to use it."""
        self.threads = threads
        if threads > 1 and self.n >= PARALLEL_FROM_AIRCRAFT:
            compile_sliced_kernel()

    def reset(self, mask: NDArray[np.bool_] | None = None) -> None:
        """Clear the PID memories of the aircraft in mask (all if None)."""
        self._bank.reset(slice(None), mask)

    def _targets(self, cmd: Commands) -> tuple[BoolArray, FloatArray, FloatArray]:
        """(velocity-mode mask, airspeed command, pitch command), clamped to the airframe."""
        af = self.airframe
        vel = ~np.asarray(cmd.attitude_mode, dtype=np.bool_)
        v_cmd = clip(cmd.airspeed_mps, af.airspeed_min_mps, af.airspeed_max_mps)
        theta_cmd = clip(cmd.pitch_rad, -af.pitch_limit_rad, af.pitch_limit_rad)
        return vel, v_cmd, theta_cmd

    def _roll_command(self, vel: BoolArray, bank_rad: FloatArray, cmd: Commands) -> FloatArray:
        lim = self.airframe.roll_limit_rad
        return np.where(vel, bank_rad, clip(cmd.roll_rad, -lim, lim))

    def _record(
        self, state: FleetState, cmd: Commands, vel: BoolArray, v_cmd: FloatArray,
        theta_cmd: FloatArray, roll_cmd: FloatArray,
    ) -> None:
        # Attitude mode has no heading / speed target: report the flown values (zero error).
        self.last_roll_cmd_rad = roll_cmd
        self.last_pitch_cmd_rad = theta_cmd
        self.last_heading_cmd_rad = np.where(vel, cmd.heading_rad, state.heading_rad)
        self.last_airspeed_cmd_mps = np.where(vel, v_cmd, state.airspeed_mps)

    def prime(self, state: FleetState, cmd: Commands) -> None:
        """Record cmd as the last commands without running the loops (telemetry before the
        first update). The bank of a velocity-mode aircraft is the yaw loop's proportional
        answer to the heading error: its integral and derivative start empty."""
        self._sync_gains()
        vel, v_cmd, theta_cmd = self._targets(cmd)
        lim = self.airframe.roll_limit_rad
        bank = clip(self.gains.yaw.kp * wrap_pi(cmd.heading_rad - state.heading_rad), -lim, lim)
        self._record(state, cmd, vel, v_cmd, theta_cmd, self._roll_command(vel, bank, cmd))

    def targets(self, cmd: Commands) -> Targets:
        tg, att, any_att = self._target_rows(cmd)
        sp, ff = tg[_T_SP:_T_SP + 3], tg[_T_FF:_T_FF + 3]
        return Targets(
            airframe=self.airframe, vel=~att, att=att, any_att=any_att,
            airspeed_mps=sp[_SPEED], pitch_rad=sp[_PITCH], trim_throttle=ff[_SPEED],
            throttle=tg[_T_THROTTLE], roll_rad=tg[_T_ROLL], pid_setpoint=sp,
            pid_feedforward=ff, pid_limits=PidLimits(tg[_T_LO:_T_LO + 3], tg[_T_HI:_T_HI + 3]),
            tg=tg,
        )  # fmt: skip

    def _target_rows(self, cmd: Commands) -> tuple[FloatArray, BoolArray, bool]:
        """targets(cmd)'s buffer tg (what the kernels read), the attitude-mode mask, whether
        any aircraft is in attitude mode."""
        af = self.airframe
        n = self.n
        att = np.asarray(cmd.attitude_mode, dtype=np.bool_)
        if att.shape != (n,):
            att = np.broadcast_to(att, (n,))
        lim = af.roll_limit_rad
        tg = np.empty((_T_ROWS, n))
        if self._limits[0] is not af:  # they depend on the airframe alone
            self._limits = (af, self._bank.limits((-1.0, af.throttle_min, -lim),
                                                  (1.0, af.throttle_max, lim)))
        limits = self._limits[1]
        tg[_T_LO:_T_LO + 3], tg[_T_HI:_T_HI + 3] = limits
        any_att = _targets_kernel(
            att, as_fleet(cmd.airspeed_mps, n), as_fleet(cmd.pitch_rad, n),
            as_fleet(cmd.heading_rad, n), as_fleet(cmd.throttle, n), as_fleet(cmd.roll_rad, n),
            model_constants(af, TRIM_DT_S), af.airspeed_min_mps, af.airspeed_max_mps,
            af.pitch_limit_rad, lim, tg)
        return tg, att, bool(any_att)

    def _prepare(self, cmd: Commands, targets: Targets | None) -> FloatArray:
        """The kernels' tg: ``targets``' if they were computed for this airframe."""
        self._sync_gains()
        g = self.gains
        if (g.roll_kp, g.roll_kd) != self._roll_gains:
            self._roll_gains = (g.roll_kp, g.roll_kd)
            self._roll_pd = np.array(self._roll_gains)
        if targets is not None and targets.airframe is self.airframe:
            return targets.tg
        return self._target_rows(cmd)[0]

    def _set_last(self, last: FloatArray) -> None:
        self.last_roll_cmd_rad, self.last_pitch_cmd_rad = last[_L_ROLL], last[_L_PITCH]
        self.last_heading_cmd_rad, self.last_airspeed_cmd_mps = last[_L_HEADING], last[_L_AIRSPEED]

    def update(
        self, state: FleetState, cmd: Commands, dt_s: float, targets: Targets | None = None
    ) -> Actuators:
        """Actuators for one substep; ``targets``: ``self.targets(cmd)`` if already computed
        (recomputed when the airframe has changed since)."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        tg = self._prepare(cmd, targets)
        b = self._bank
        act, last = np.empty((3, self.n)), np.empty((4, self.n))
        loops_fleet(pack_state(state), tg, b.mem, b.has_prev, b.gains, b.wrap, self._roll_pd,
                    float(dt_s), act, last)
        self._set_last(last)
        return unpack_actuators(act)

    def fly(
        self, state: FleetState, cmd: Commands, dt_s: float, substeps: int,
        disarmed: BoolArray, wind_ned_mps: ArrayLike = (0.0, 0.0, 0.0),
        targets: Targets | None = None,
    ) -> tuple[FleetState, Actuators]:
        """substeps x (update, disarmed aircraft's throttle 0, fdm.model.step with
        self.airframe), in one compiled call: the new state and the last substep's actuators,
        bit for bit the loop of those calls (tests/fdm/test_loops.py)."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        tg = self._prepare(cmd, targets)
        b = self._bank
        n = self.n
        x = pack_state(state).copy()  # flown in place
        pos = np.array(state.pos_ned_m, dtype=np.float64, order="C")
        act, last = np.zeros((3, n)), np.empty((4, n))
        args = (x, pos, tg, b.mem, b.has_prev, b.gains, b.wrap, self._roll_pd,
                model_constants(self.airframe, float(dt_s)), wind_rows(wind_ned_mps),
                np.asarray(disarmed, dtype=np.bool_), int(substeps), act, last)
        if self.threads > 1 and n >= PARALLEL_FROM_AIRCRAFT:
            fly_fleet_sliced(*args, self.threads)
        else:
            fly_fleet(*args)
        if substeps > 0:
            self._set_last(last)
        return unpack_state(pos, x), unpack_actuators(act)


_compiled = False


def compile_kernels() -> None:
    """Compile (or load from numba's cache) fly's kernel, FleetCore's one, by flying one
    aircraft once: FleetCore calls it before its vehicles send a heartbeat, so a first compile
    (seconds, once per install or source change) never stalls a flight. update's and step's
    kernels compile at their first call."""
    global _compiled
    if _compiled:
        return
    s = FleetState(np.zeros((1, 3)), np.full(1, 15.0), *np.zeros((8, 1)))
    InnerLoops(1).fly(s, Commands.hold(s, 15.0), 0.01, 1, np.zeros(1, dtype=np.bool_))
    _compiled = True


def compile_sliced_kernel() -> None:
    """Compile (or load) fly's threaded kernel, fly_fleet_sliced: a first compile costs ~10 s
    of CPU, so the callers that will use it (a batch flight or stack with threads > 1 and at
    least PARALLEL_FROM_AIRCRAFT aircraft) do it while they set up, not in their first tick."""
    n = PARALLEL_FROM_AIRCRAFT
    s = FleetState(np.zeros((n, 3)), np.full(n, 15.0), *np.zeros((8, n)))
    loops = InnerLoops(n)
    loops.threads = 2
    loops.fly(s, Commands.hold(s, 15.0), 0.01, 1, np.zeros(n, dtype=np.bool_))
