"""The fdm process: model + inner loops + MAVLink vehicles + radio + clock, stepped together.

One concern: the control-period loop. Each tick k at simulation time t_k it (1) sends every
vehicle's telemetry due at t_k on both links, then the radio deliveries due at t_k, then in
lockstep the tick marker last on each agent link; (2) waits — for the wall moment of t_k+1
(realtime / speedup, serving sockets meanwhile) or, in lockstep, for one setpoint per agent
stamped t_k; (3) applies failsafes, turns modes and setpoints into inner-loop commands
(vectorized over the fleet) and integrates PHYSICS_DT_S substeps up to t_k+1.

The fleet shares one airframe and one set of loop gains (the loops are vectorized over the
fleet), so PARAM_SET of a gain or limit on any vehicle applies to every vehicle.

Interface:
    SimConfig(scenario, clock_mode, speedup, gcs, agent_host, agent_base_port, bind_host,
              duration_s, loss, latency_ms, seed, gains, lockstep_timeout_s)
    Sim(config)      .run(stop=lambda: False) -> SimResult; .close()
    LockstepTimeoutError(silent_sysids)
    ALT_HOLD_KP, ALT_HOLD_PITCH_MAX_RAD   # the hold-course-and-altitude law
"""

from __future__ import annotations

import contextlib
import math
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from fdm import telemetry as tm
from fdm.airframe import DEFAULT_AIRFRAME, GRAVITY_MPS2, Airframe
from fdm.clock import Clock
from fdm.loops import TABLE2_GAINS, TUNED_GAINS, Commands, InnerLoops
from fdm.model import Actuators, FleetState, initial_state, step
from fdm.params import ParamSpec, ParamTable
from fdm.radio import Radio, packets_from_telemetry, radio_edges
from fdm.vehicle import FleetControl, Link, Vehicle, VehicleContext
from scenarios import Scenario, frames
from scenarios.links import CONTROL_PERIOD_S, MODE_FAILSAFE, MODE_GUIDED, PHYSICS_DT_S, SIM_EPOCH_US
from scenarios.route import Route

FloatArray = npt.NDArray[np.float64]
Address = tuple[str, int]

# Hold course and altitude: pitch = Kp (h_hold - h) - Kd climb, bounded. Kp V ~ 0.36 1/s at
# cruise: a ~3 s altitude time constant, well below the pitch / flight-path lags' bandwidth.
ALT_HOLD_KP = 0.02  # rad of pitch per m of altitude error
ALT_HOLD_KD = 0.01  # rad of pitch per m/s of climb: damps the flight-path lag
ALT_HOLD_PITCH_MAX_RAD = math.radians(10.0)
MARKER_RESEND_S = 0.5  # lockstep: wall seconds between marker resends to silent agents
ADSB_INTERVAL_US = round(1e6 / tm.ADSB_RATE_HZ)
ICAO_BASE = 0xF00000  # ICAO address of intruder k = ICAO_BASE + k (obstacle index)


@dataclass(frozen=True)
class SimConfig:
    scenario: Scenario
    clock_mode: str = "realtime"  # realtime | speedup | lockstep
    speedup: float = 1.0
    gcs: Address = ("127.0.0.1", 14550)
    agent_host: str = "127.0.0.1"
    agent_base_port: int = 14540
    bind_host: str = "127.0.0.1"
    duration_s: float | None = None  # None: the scenario's
    loss: float | None = None  # None: the scenario's radio settings
    latency_ms: float | None = None
    seed: int | None = None
    gains: str | None = None  # table2 | tuned; None: the scenario's vehicle.gains
    lockstep_timeout_s: float = 30.0


@dataclass(frozen=True)
class SimResult:
    sim_time_s: float
    ticks: int
    wall_s: float
    stopped: bool  # True when stopped by signal before the end


class LockstepTimeoutError(Exception):
    def __init__(self, silent_sysids: list[int], t_s: float, waited_s: float) -> None:
        self.silent_sysids = silent_sysids
        ids = ", ".join(map(str, silent_sysids))
        super().__init__(
            f"lockstep: no setpoint for t={t_s:.2f} s from sysid {ids} after {waited_s:.0f} s"
        )


class Sim:
    def __init__(self, config: SimConfig) -> None:
        self.config = cfg = config
        sc = cfg.scenario
        self.scenario = sc
        self.sysids = sc.drone_ids
        n = len(self.sysids)
        self.n = n
        self.duration_us = round((cfg.duration_s or sc.duration_s) * 1e6)
        wind = sc.wind.as_array()
        self.wind_ned_mps = np.array([wind[0], wind[1], -wind[2]], dtype=np.float64)
        self.home = sc.home
        self.lockstep = cfg.clock_mode == "lockstep"
        self.clock = Clock(cfg.clock_mode, cfg.speedup, sleep=self._serve_for)
        self._stop: Callable[[], bool] = lambda: False

        cruise = float(sc.cruise_speed_mps)
        af = DEFAULT_AIRFRAME
        if af.airspeed_min_mps <= cruise <= af.airspeed_max_mps:
            af = replace(af, airspeed_cruise_mps=cruise)
        gain_set = cfg.gains or cfg.scenario.vehicle.gains
        gains = (TUNED_GAINS if gain_set == "tuned" else TABLE2_GAINS).copy()
        self.loops = InnerLoops(n, gains, af)
        self.fs_timeout_s = 1.0
        start_local = sc.start_positions_m()
        headings = np.array([sc.start_heading_rad(i) for i in self.sysids], dtype=np.float64)
        self.state: FleetState = initial_state(
            frames.local_to_ned(start_local), headings, cruise, af
        )
        self.act: Actuators = Actuators(
            np.zeros(n), np.zeros(n), self.state.throttle.copy()
        )
        self.control = FleetControl.create(headings, start_local[:, 2].copy(), cruise)
        # NAV_CONTROLLER_OUTPUT at t = 0 shows the hold commands, not the loops' zero start.
        self.loops.prime(self.state, self._commands())
        self.params = ParamTable(self._param_specs())

        self.radio = Radio(
            radio_edges(sc),
            sc.radio.loss if cfg.loss is None else cfg.loss,
            (sc.radio.latency_ms if cfg.latency_ms is None else cfg.latency_ms) / 1000.0,
            sc.seed if cfg.seed is None else cfg.seed,
        )
        self._intruders = [k for k, o in enumerate(sc.obstacles) if o.velocity is not None]
        self._next_adsb_us = 0

        self.selector = selectors.DefaultSelector()
        self._tel = self._snapshot()
        ctx = VehicleContext(
            control=self.control,
            params=self.params,
            wind_ned_mps=self.wind_ned_mps,
            now_s=lambda: self.clock.sim_time_s,
            telemetry=lambda: self._tel,
            home=self.home,
            # every vehicle starts with the scenario's route: a follower's agent can read the
            # formation's route from its own vehicle, as from an autopilot loaded before flight
            route=Route.from_scenario(sc),
        )
        self.vehicles: list[Vehicle] = []
        self._index_of = {s: k for k, s in enumerate(self.sysids)}
        try:
            for k, sysid in enumerate(self.sysids):
                gcs = Link("gcs", self._socket(), cfg.gcs, sysid, self.lockstep)
                agent_dest = (cfg.agent_host, cfg.agent_base_port + sysid - 1)
                agent = Link("agent", self._socket(), agent_dest, sysid, self.lockstep)
                v = Vehicle(k, sysid, gcs, agent, ctx)
                self.vehicles.append(v)
                for link in (gcs, agent):
                    self.selector.register(link.sock, selectors.EVENT_READ, (v, link))
        except OSError:
            self.close()
            raise
        self.ticks = 0

    # ----- setup --------------------------------------------------------------------------
    def _socket(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind((self.config.bind_host, 0))
        except OSError:
            s.close()
            raise
        return s

    def _param_specs(self) -> list[ParamSpec]:
        loops = self.loops

        def gain(loop: str, term: str, hi: float) -> ParamSpec:
            name = {"speed": "SPD", "pitch": "PTCH", "yaw": "YAW"}[loop] + "_" + term.upper()

            def get(_i: int) -> float:
                return float(getattr(getattr(loops.gains, loop), term))

            def put(_i: int, value: float) -> None:
                setattr(getattr(loops.gains, loop), term, value)

            return ParamSpec(name, 0.0, hi, get, put)

        def frame(name: str, field: str, lo: float, hi: float, scale: float = 1.0) -> ParamSpec:
            def get(_i: int) -> float:
                return float(getattr(loops.airframe, field)) / scale

            def put(_i: int, value: float) -> None:
                loops.airframe = replace(loops.airframe, **{field: value * scale})

            return ParamSpec(name, lo, hi, get, put)

        def roll(term: str, hi: float) -> ParamSpec:
            def get(_i: int) -> float:
                return float(getattr(loops.gains, term))

            def put(_i: int, value: float) -> None:
                setattr(loops.gains, term, value)

            return ParamSpec(term.upper(), 0.0, hi, get, put)

        def fs_get(_i: int) -> float:
            return self.fs_timeout_s

        def fs_put(_i: int, value: float) -> None:
            self.fs_timeout_s = value

        deg = math.pi / 180.0
        specs = [gain(lp, t, 50.0) for lp in ("speed", "pitch", "yaw") for t in ("kp", "ki", "kd")]
        specs += [roll("roll_kp", 20.0), roll("roll_kd", 5.0)]
        specs += [
            frame("ASPD_MIN", "airspeed_min_mps", 5.0, 60.0),
            frame("ASPD_MAX", "airspeed_max_mps", 5.0, 60.0),
            frame("ASPD_CRUISE", "airspeed_cruise_mps", 5.0, 60.0),
            frame("LIM_ROLL_DEG", "roll_limit_rad", 5.0, 80.0, deg),
            frame("LIM_PTCH_DEG", "pitch_limit_rad", 2.0, 45.0, deg),
            frame("THR_MAX", "throttle_max", 0.05, 1.0),
            ParamSpec("FS_TIMEOUT_S", 0.1, 60.0, fs_get, fs_put),
            frame("COLL_RADIUS_M", "collision_radius_m", 0.05, 50.0),
        ]
        return specs

    @property
    def airframe(self) -> Airframe:
        return self.loops.airframe

    # ----- telemetry ----------------------------------------------------------------------
    def _snapshot(self) -> tm.FleetTelemetry:
        s = self.state
        t_us = self.clock.sim_time_us
        lla = frames.ned_to_geodetic(s.pos_ned_m, self.home)
        vel = s.velocity_ned_mps(self.wind_ned_mps)
        rel_alt = -s.pos_ned_m[:, 2]
        v_safe = np.maximum(s.airspeed_mps, 1.0)
        ground = np.hypot(vel[:, 0], vel[:, 1])
        loops = self.loops
        home_lla = (self.home.lat_deg, self.home.lon_deg, self.home.alt_m)
        servo = np.stack(
            (
                1500.0 + 500.0 * np.clip(self.act.aileron, -1.0, 1.0),
                1500.0 + 500.0 * np.clip(self.act.elevator, -1.0, 1.0),
                1000.0 + 1000.0 * np.clip(s.throttle, 0.0, 1.0),
            ),
            axis=1,
        )
        return tm.FleetTelemetry(
            time_boot_ms=t_us // 1000,
            time_usec=SIM_EPOCH_US + t_us,
            lat_deg=lla[:, 0],
            lon_deg=lla[:, 1],
            alt_msl_m=lla[:, 2],
            rel_alt_m=rel_alt,
            lat_e7=np.round(lla[:, 0] * 1e7).astype(np.int64),
            lon_e7=np.round(lla[:, 1] * 1e7).astype(np.int64),
            alt_msl_mm=np.round(lla[:, 2] * 1e3).astype(np.int64),
            rel_alt_mm=np.round(rel_alt * 1e3).astype(np.int64),
            pos_ned_m=s.pos_ned_m,
            vel_ned_mps=vel,
            vel_cms=np.clip(np.round(vel * 100.0), -32768, 32767).astype(np.int64),
            roll_rad=s.roll_rad,
            pitch_rad=s.pitch_rad,
            yaw_rad=s.heading_rad,
            rollspeed_rps=s.roll_rate_rps,
            pitchspeed_rps=s.pitch_rate_rps,
            yawspeed_rps=GRAVITY_MPS2 * np.tan(s.roll_rad) / v_safe,
            airspeed_mps=s.airspeed_mps,
            groundspeed_mps=ground,
            climb_mps=-vel[:, 2],
            heading_deg=tm.wrap_deg_int(s.heading_rad),
            hdg_cdeg=tm.wrap_deg_int(s.heading_rad, 100.0),
            cog_cdeg=tm.wrap_deg_int(np.arctan2(vel[:, 1], vel[:, 0]), 100.0),
            throttle_pct=np.round(np.clip(s.throttle, 0.0, 1.0) * 100.0).astype(np.int64),
            nav_roll_deg=np.degrees(loops.last_roll_cmd_rad),
            nav_pitch_deg=np.degrees(loops.last_pitch_cmd_rad),
            nav_bearing_deg=tm.wrap_deg_int(loops.last_heading_cmd_rad),
            aspd_error_mps=loops.last_airspeed_cmd_mps - s.airspeed_mps,
            servo_us=np.round(servo).astype(np.int64),
            energy_hj=np.round(s.energy_j / 100.0).astype(np.int64),
            home_lat_e7=round(home_lla[0] * 1e7),
            home_lon_e7=round(home_lla[1] * 1e7),
            home_alt_mm=round(home_lla[2] * 1e3),
        )

    def _intruder_messages(self, t_s: float) -> list[tm.Message]:
        if not self._intruders:
            return []
        sc = self.scenario
        idx = np.array(self._intruders)
        centers = sc.obstacle_center_at(t_s)[idx]
        lla = frames.local_to_geodetic(centers, self.home)
        vel = np.array([sc.obstacles[k].velocity.as_array() for k in self._intruders])  # type: ignore[union-attr]
        intr = tm.IntruderTelemetry(
            icao=ICAO_BASE + idx.astype(np.int64),
            callsign=tuple(sc.obstacles[k].id.encode()[:8] for k in self._intruders),
            lat_e7=np.round(lla[:, 0] * 1e7).astype(np.int64),
            lon_e7=np.round(lla[:, 1] * 1e7).astype(np.int64),
            alt_mm=np.round(lla[:, 2] * 1e3).astype(np.int64),
            heading_cdeg=tm.wrap_deg_int(np.arctan2(vel[:, 1], vel[:, 0]), 100.0),
            hor_velocity_cms=np.clip(np.round(np.hypot(vel[:, 0], vel[:, 1]) * 100), 0, 65535)
            .astype(np.int64),
            ver_velocity_cms=np.clip(np.round(vel[:, 2] * 100), -32768, 32767).astype(np.int64),
        )
        return [tm.build_adsb(intr, k) for k in range(len(self._intruders))]

    def _send_tick(self) -> None:
        t_us = self.clock.sim_time_us
        t_s = self.clock.sim_time_s
        tel = self._tel = self._snapshot()
        for v in self.vehicles:
            v.send_due(t_us, tel)
        if self._intruders and t_us >= self._next_adsb_us:
            self._next_adsb_us = t_us + ADSB_INTERVAL_US
            self.vehicles[0].send_adsb(self._intruder_messages(t_s))
        self.radio.submit(t_s, packets_from_telemetry(self.sysids, tel))
        for to_sysid, packet in self.radio.due(t_s):
            k = self._index_of.get(to_sysid)
            if k is not None:
                self.vehicles[k].agent.send_raw(packet)
        if self.lockstep:
            for v in self.vehicles:
                v.send_marker(tel)

    # ----- waiting ------------------------------------------------------------------------
    def serve(self, timeout_s: float) -> None:
        """Handle whatever arrives within timeout_s (0: only what is already waiting)."""
        for key, _ in self.selector.select(max(0.0, timeout_s)):
            v, link = key.data
            v.poll(link)

    def _serve_for(self, duration_s: float) -> None:
        """Clock's sleep: serve sockets until the wall deadline instead of sleeping blind."""
        deadline = time.monotonic() + duration_s
        while not self._stop():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            self.serve(min(remaining, 0.2))

    def _wait_lockstep(self) -> None:
        t_ms = self.clock.sim_time_us // 1000
        start = last_marker = time.monotonic()
        while not self._stop():
            self.serve(0.0)
            silent = np.flatnonzero(self.control.answer_ms != t_ms)
            if silent.size == 0:
                return
            now = time.monotonic()
            if now - start > self.config.lockstep_timeout_s:
                raise LockstepTimeoutError(
                    [self.sysids[k] for k in silent], self.clock.sim_time_s, now - start
                )
            if now - last_marker >= MARKER_RESEND_S:
                last_marker = now
                for k in silent:
                    self.vehicles[k].send_marker(self._tel)
            self.serve(min(0.05, MARKER_RESEND_S))

    # ----- control and physics ------------------------------------------------------------
    def _apply_failsafe(self) -> None:
        c = self.control
        t_s = self.clock.sim_time_s
        lost = (c.mode == MODE_GUIDED) & (t_s - c.sp_time_s > self.fs_timeout_s)
        for k in np.flatnonzero(lost):
            self.vehicles[k].set_mode(MODE_FAILSAFE, "stream lost")

    def _commands(self) -> Commands:
        c = self.control
        s = self.state
        af = self.airframe
        guided = c.mode == MODE_GUIDED
        alt_m = -s.pos_ned_m[:, 2]
        climb_mps = s.airspeed_mps * np.sin(s.flight_path_rad)
        hold_pitch = np.clip(
            ALT_HOLD_KP * (c.hold_alt_m - alt_m) - ALT_HOLD_KD * climb_mps,
            -ALT_HOLD_PITCH_MAX_RAD,
            ALT_HOLD_PITCH_MAX_RAD,
        )
        throttle = np.where(np.isnan(c.sp_throttle), s.throttle, c.sp_throttle)
        return Commands(
            attitude_mode=guided & c.sp_attitude,
            airspeed_mps=np.where(guided, c.sp_airspeed_mps, af.airspeed_cruise_mps),
            pitch_rad=np.where(guided, c.sp_pitch_rad, hold_pitch),
            heading_rad=np.where(guided, c.sp_heading_rad, c.hold_heading_rad),
            roll_rad=np.where(guided, c.sp_roll_rad, 0.0),
            throttle=throttle,
        )

    def _physics(self) -> None:
        cmd = self._commands()
        disarmed = ~self.control.armed
        substeps = round(CONTROL_PERIOD_S / PHYSICS_DT_S)
        for _ in range(substeps):
            act = self.loops.update(self.state, cmd, PHYSICS_DT_S)
            if disarmed.any():
                act.throttle = np.where(disarmed, 0.0, act.throttle)
            self.act = act
            self.state = step(self.state, act, self.airframe, PHYSICS_DT_S, self.wind_ned_mps)
        if not np.isfinite(self.state.pos_ned_m).all():
            raise FloatingPointError("aircraft state became non-finite")

    # ----- main loop ----------------------------------------------------------------------
    def run(self, stop: Callable[[], bool] = lambda: False) -> SimResult:
        self._stop = stop
        wall0 = time.monotonic()
        self.clock.restart()
        while self.clock.sim_time_us < self.duration_us and not stop():
            self._send_tick()
            if self.lockstep:
                self._wait_lockstep()
            else:
                self.clock.sleep_until_next(CONTROL_PERIOD_S)
                self.serve(0.0)  # behind schedule the clock does not sleep: still read input
            if stop():
                break
            self._apply_failsafe()
            self._physics()
            self.clock.advance(CONTROL_PERIOD_S)
            self.ticks += 1
        return SimResult(self.clock.sim_time_s, self.ticks, time.monotonic() - wall0, stop())

    def close(self) -> None:
        for v in self.vehicles:
            for link in v.links:
                with contextlib.suppress(KeyError, ValueError):
                    self.selector.unregister(link.sock)
                link.sock.close()
        self.selector.close()


