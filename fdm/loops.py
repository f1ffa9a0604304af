"""Inner loops of every aircraft: speed / pitch / yaw PIDs and a roll PD loop -> actuators.

Interface: ``PidGains``, ``LoopGains``, ``TABLE2_GAINS``, ``TUNED_GAINS``, ``Commands``,
``InnerLoops(n, gains, airframe)`` with ``update(state, cmd, dt_s) -> Actuators``,
``reset(mask)``, and the last commands actually flown (``last_roll_cmd_rad``,
``last_pitch_cmd_rad``, ``last_heading_cmd_rad``, ``last_airspeed_cmd_mps``) for
NAV_CONTROLLER_OUTPUT; ``prime(state, cmd)`` sets them before the first update (else they
read 0 / cruise until the loops have run once). ``gains`` and ``airframe`` are live:
fdm.params may mutate ``loops.gains.speed.kp`` or assign a new ``loops.airframe``; the next
update uses them.

Velocity mode (attitude_mode False): airspeed PID -> throttle around trim(V_cmd)
(feed-forward), pitch PID -> elevator, yaw PID -> bank command (within the roll limit) -> roll
PD -> aileron. Attitude mode: roll target -> roll PD, pitch target -> pitch PID, throttle
passed through; the speed and yaw PIDs are held reset so a return to velocity mode starts clean.
Commanded airspeed is clamped to [airspeed_min, airspeed_max], pitch to the pitch limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fdm.airframe import DEFAULT_AIRFRAME, Airframe
from fdm.model import Actuators, FleetState, trim_throttle
from scenarios.fastnp import clip
from scenarios.frames import wrap_pi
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


@dataclass(frozen=True)
class Targets:
    """What update() derives from one Commands alone: compute once per control period
    (``InnerLoops.targets``) and pass it to every physics substep of that period."""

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


# Rows of the inner loops' PID bank: pitch first, so the two loops that attitude mode holds
# reset (speed, yaw) are the adjacent rows _HELD, and yaw last (its error wraps).
_PITCH, _SPEED, _YAW = 0, 1, 2
_HELD = slice(_SPEED, _YAW + 1)


@dataclass
class InnerLoops:
    n: int
    gains: LoopGains = field(default_factory=TABLE2_GAINS.copy)
    airframe: Airframe = DEFAULT_AIRFRAME

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"InnerLoops needs n >= 1, got {self.n}")
        # speed, pitch and yaw run as the rows of one bank: the law of scenarios.pid, a row
        # bit for bit the VectorPid it stands for, at a third of the array operations
        self._bank = PidBank(self.n, 3, wrap_rows=(_YAW,))
        self._sync_gains()
        self._limits: tuple[Airframe | None, PidLimits] = (None, self._bank.limits((), ()))
        self._unit = (np.broadcast_to(np.float64(-1.0), (self.n,)),
                      np.broadcast_to(np.float64(1.0), (self.n,)))
        self._roll_gains: tuple[float, float] = (math.nan, math.nan)
        self._roll_kp = self._roll_kd = self._unit[1]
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
        af = self.airframe
        vel, v_cmd, theta_cmd = self._targets(cmd)
        att = ~vel
        lim = af.roll_limit_rad
        trim = trim_throttle(v_cmd, af)
        n = self.n
        setpoint = np.empty((3, n))
        setpoint[_PITCH], setpoint[_SPEED], setpoint[_YAW] = theta_cmd, v_cmd, cmd.heading_rad
        feedforward = np.zeros((3, n))  # the pitch and yaw loops have none (0 + kp e as 0.0 + )
        feedforward[_SPEED] = trim
        if self._limits[0] is not af:  # they depend on the airframe alone
            self._limits = (af, self._bank.limits((-1.0, af.throttle_min, -lim),
                                                  (1.0, af.throttle_max, lim)))
        limits = self._limits[1]
        return Targets(
            airframe=af, vel=vel, att=att, any_att=bool(att.any()), airspeed_mps=v_cmd,
            pitch_rad=theta_cmd, trim_throttle=trim,
            throttle=clip(cmd.throttle, af.throttle_min, af.throttle_max),
            roll_rad=clip(cmd.roll_rad, -lim, lim), pid_setpoint=setpoint,
            pid_feedforward=feedforward, pid_limits=limits,
        )  # fmt: skip

    def update(
        self, state: FleetState, cmd: Commands, dt_s: float, targets: Targets | None = None
    ) -> Actuators:
        """Actuators for one substep; ``targets``: ``self.targets(cmd)`` if already computed
        (recomputed when the airframe has changed since)."""
        self._sync_gains()
        af = self.airframe
        tg = targets if targets is not None and targets.airframe is af else self.targets(cmd)

        # Speed: feed-forward the level trim of the target speed, PID the remainder. Pitch
        # -> elevator within -1..1, yaw -> bank within the roll limit.
        measured = np.array((state.pitch_rad, state.airspeed_mps, state.heading_rad))
        u = self._bank.update(tg.pid_setpoint, measured, dt_s, tg.pid_feedforward,
                              tg.pid_limits)
        elevator, thr_pid, bank_pid = u[_PITCH], u[_SPEED], u[_YAW]

        g = self.gains
        if (g.roll_kp, g.roll_kd) != self._roll_gains:
            self._roll_gains = (g.roll_kp, g.roll_kd)
            self._roll_kp = np.broadcast_to(np.float64(g.roll_kp), (self.n,))
            self._roll_kd = np.broadcast_to(np.float64(g.roll_kd), (self.n,))
        if tg.any_att:
            # Loops not flown in attitude mode keep no memory (no windup while unused).
            self._bank.reset(_HELD, tg.att)
            vel = tg.vel
            roll_cmd = np.where(vel, bank_pid, tg.roll_rad)
            throttle = np.where(vel, thr_pid, tg.throttle)
            self._record(state, cmd, vel, tg.airspeed_mps, tg.pitch_rad, roll_cmd)
        else:  # every aircraft in velocity mode: np.where(vel, ...) would pick the loops'
            roll_cmd, throttle = bank_pid, thr_pid
            self.last_roll_cmd_rad = roll_cmd
            self.last_pitch_cmd_rad = tg.pitch_rad
            self.last_heading_cmd_rad = np.array(cmd.heading_rad, dtype=np.float64)
            self.last_airspeed_cmd_mps = tg.airspeed_mps
        aileron = self._roll_kp * (roll_cmd - state.roll_rad) - self._roll_kd * state.roll_rate_rps
        lo, hi = self._unit
        return Actuators(aileron=clip(aileron, lo, hi), elevator=elevator, throttle=throttle)
