"""`fsitl run --vehicles ardupilot`: a formation of real ArduPlane SITL instances.

What fsitl's fdm does for its own vehicles, done around ArduPlane's (``../shared/ardupilot``
or any `arduplane` binary, built with its internal physics, ``--model plane``):

- **One instance per drone**, each in its own working directory (it writes eeprom.bin and
  logs/), with its own sysid, instance number and ports: serial0 sends to the drone's agent
  port (``udpclient``, as an agent listens on PX4's offboard ports), serial1 to this
  module's ground-station socket, the RC-input port moved to a free one.
- **Home.** Each instance's home is the scenario's start of its drone, as latitude /
  longitude, with the ground ``TAKEOFF_ALT_M`` below the start altitude and the route's
  first heading: after the take-off the drones are at their scenario altitudes, about the
  scenario's offsets apart, and the scenario's coordinates (about the scenario's home) are
  the ones the agents compute in. (Chosen over re-placing the scenario about each vehicle's
  HOME_POSITION: one frame for every drone, which the formation needs, and the report reads
  the flight in the scenario's frame unchanged.)
- **Take-off and hand-over**, as a pilot does it: mode TAKEOFF for each, and once every one's
  pre-arm checks pass (SYS_STATUS's PREARM_CHECK bit: GPS and EKF, after ~20 s of simulated
  time) arm them all in one pass, so they climb out together; then, once every one is within
  ``HANDOVER_BELOW_M`` of its
  take-off altitude, GUIDED for all in one pass. Both in one pass because the instances share
  the wall clock: what happens to all at one wall moment happens to each in the same state.
  The agents wait for that (they never arm or switch an ArduPilot vehicle;
  ``scenarios.autopilots``), then fly.
- **One fleet clock.** The instances' clocks start apart (each boots on its own, 0.2 s of
  wall time apart is 0.8 s at speedup 4; ArduPilot SITL's unix time moves with its boot
  time, so it is no common clock either). The fleet clock is drone 1's: each vehicle's
  offset to it is measured at each of its positions (drone 1's latest time moved on by the
  wall time since, at the speedup) and smoothed over ~20 positions.
- **The radio.** Each vehicle's GLOBAL_POSITION_INT, heard on the ground-station link, goes
  to the agents that hear it (the scenario's topology), as fsitl's fdm relays them, dated in
  the receiver's clock through the fleet clock.
- **The tlogs.** ``flight.tlog`` is the ground-station link from the hand-over on, its
  time_boot_ms in the fleet clock (else the report would read drones 0.8 s apart in time as
  15 m apart in space), so the report's metrics are fsitl's own and start where the
  formation begins to fly; ``ardupilot/raw.tlog`` holds ArduPlane's bytes as they came.

The instances run at ``--speedup K`` on their synthetic clock (ArduPlane SITL has no lockstep
with outside programs): the agents keep up on vehicle time, which is what they steer by.

Interface: ``ArduPlaneConfig``; ``fly_ardupilot(cfg, binary, defaults) -> RunResult`` (the
run directory as `fsitl run` leaves it); ``find_binary(path) -> Path`` (``--ardupilot`` or
``arduplane`` on PATH; ValueError naming what is missing).
"""

from __future__ import annotations

import math
import os
import select
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as apm

from agent.topology import topology_for
from gcs_tools.ports import free_udp_block, free_udp_port
from gcs_tools.relay import TlogRecorder
from scenarios import frames
from scenarios.links import CONTROL_PERIOD_S
from scenarios.modes import PLANE_GUIDED, PLANE_TAKEOFF

if TYPE_CHECKING:
    from gcs_tools.run import RunConfig, RunResult

TAKEOFF_ALT_M = 50.0  # ArduPlane's TKOFF_ALT default: the climb before the hand-over
HANDOVER_BELOW_M = 15.0  # on the straight climb-out: TAKEOFF loiters at its altitude
TAKEOFF_TIMEOUT_SIM_S = 180.0  # pre-arm checks and the climb, in simulated time
GCS_STREAM_HZ = {apm.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / CONTROL_PERIOD_S,
                 apm.MAVLINK_MSG_ID_ATTITUDE: 10.0, apm.MAVLINK_MSG_ID_VFR_HUD: 10.0,
                 apm.MAVLINK_MSG_ID_SYS_STATUS: 1.0}
GCS_SYSID = 255  # the ground station's sysid, as MAVProxy's
CLOCK_SMOOTHING = 0.05  # per position: a vehicle's clock offset averaged over ~20 of them
PREARM_CHECK_BIT = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK: ArduPilot's pre-arm checks pass


def find_binary(path: str | None) -> Path:
    """The arduplane binary: ``path``, else `arduplane` on PATH."""
    found = path if path is not None else shutil.which("arduplane")
    if found is None:
        raise ValueError("--vehicles ardupilot: no arduplane binary: give --ardupilot PATH "
                         "or put arduplane on PATH")
    p = Path(found)
    if not p.is_file() or not os.access(p, os.X_OK):
        raise ValueError(f"--ardupilot {found}: not an executable file")
    return p.resolve()


@dataclass
class _Vehicle:
    sysid: int
    proc: subprocess.Popen[bytes]
    addr: tuple[str, int] | None = None  # its serial1, learnt from its first packet
    armed: bool = False
    mode: int | None = None
    rel_alt_m: float = 0.0
    t_ms: int = 0
    heard_wall_s: float = -math.inf  # when its latest GLOBAL_POSITION_INT came
    offset_ms: float | None = None  # fleet clock - its clock (``_Fleet.clock``), smoothed
    streaming: bool = False  # its GLOBAL_POSITION_INT comes at the rate asked
    prearm_ok: bool = False  # SYS_STATUS says its pre-arm checks pass


@dataclass
class _Fleet:
    vehicles: dict[int, _Vehicle]
    sock: socket.socket
    speedup: float
    agent_ports: dict[int, int]
    hears: dict[int, frozenset[int]]  # receiver -> the senders it hears
    recorder: TlogRecorder | None = None
    raw_recorder: TlogRecorder | None = None  # ArduPlane's own bytes, its own clocks
    mav: apm.MAVLink = field(default_factory=lambda: apm.MAVLink(None, GCS_SYSID, 190))
    parse: apm.MAVLink = field(default_factory=lambda: apm.MAVLink(None))
    statustext: list[str] = field(default_factory=list)
    # encoders kept, so each relayed link (sender, receiver) counts its own sequence
    _relay_tx: dict[tuple[int, int], apm.MAVLink] = field(default_factory=dict)
    _retime_tx: dict[tuple[int, int], apm.MAVLink] = field(default_factory=dict)
    streams_hz: dict[int, float] = field(default_factory=lambda: dict(GCS_STREAM_HZ))
    # called with every message of a vehicle (fsitl airframe-check records them)
    listener: Callable[[_Vehicle, Any], None] | None = None

    def send(self, v: _Vehicle, msg: apm.MAVLink_message) -> None:
        if v.addr is not None:
            self.sock.sendto(msg.pack(self.mav), v.addr)
            self.mav.seq = (self.mav.seq + 1) % 256

    def command(self, v: _Vehicle, command: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.send(v, self.mav.command_long_encode(v.sysid, 1, command, 0, *p))

    def pump(self, timeout_s: float) -> None:
        """Read what arrived (waiting up to ``timeout_s``): states, tlog, the radio."""
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return
        for _ in range(4096):
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            if self.raw_recorder is not None:
                self.raw_recorder.datagram(data)
            try:
                msgs = self.parse.parse_buffer(data) or []
            except Exception:
                continue
            for msg in msgs:
                self._heard(msg, addr)
            if self.recorder is not None:
                self.recorder.datagram(self._in_fleet_clock(msgs))

    def _heard(self, msg: apm.MAVLink_message, addr: tuple[str, int]) -> None:
        v = self.vehicles.get(msg.get_srcSystem())
        if v is None or msg.get_srcComponent() != 1:
            return
        v.addr = addr
        if self.listener is not None:
            self.listener(v, msg)
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            v.mode, v.armed = msg.custom_mode, bool(msg.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED)
            if not v.streaming:
                # asked at every heartbeat until the stream comes: an instance still starting
                # drops the request (seen: two of three kept 1 Hz, the radio with them)
                for msg_id, hz in self.streams_hz.items():
                    self.command(v, apm.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
        elif kind == "SYS_STATUS":
            v.prearm_ok = bool(msg.onboard_control_sensors_health & PREARM_CHECK_BIT)
        elif kind == "STATUSTEXT":
            self.statustext.append(f"{v.sysid}: {msg.text}")
        elif kind == "GLOBAL_POSITION_INT":
            v.streaming |= 0 < msg.time_boot_ms - v.t_ms <= 2e3 * CONTROL_PERIOD_S
            v.t_ms, v.rel_alt_m = msg.time_boot_ms, msg.relative_alt * 1e-3
            v.heard_wall_s = time.monotonic()
            self._clock(v)
            self._relay(v, msg)

    def _clock(self, v: _Vehicle) -> None:
        """The fleet clock is the lowest sysid's; a vehicle's offset to it is measured at
        each of its positions (the reference's latest time moved on by the wall time since,
        at the speedup) and smoothed over ~1 s of them: each measurement carries two packets'
        delivery jitter, the offset itself only drifts (module doc)."""
        ref = self.vehicles[min(self.vehicles)]
        if ref is v:
            v.offset_ms = 0.0
            return
        if not math.isfinite(ref.heard_wall_s):
            return
        measured = ref.t_ms + self.speedup * (v.heard_wall_s - ref.heard_wall_s) * 1e3 - v.t_ms
        v.offset_ms = measured if v.offset_ms is None else \
            v.offset_ms + (measured - v.offset_ms) * CLOCK_SMOOTHING

    def _in_fleet_clock(self, msgs: list[apm.MAVLink_message]) -> bytes:
        """The datagram's messages with their time_boot_ms in the fleet clock (the tlog's)."""
        out = []
        for msg in msgs:
            v = self.vehicles.get(msg.get_srcSystem())
            if v is not None and v.offset_ms and hasattr(msg, "time_boot_ms"):
                msg.time_boot_ms = max(0, round(msg.time_boot_ms + v.offset_ms))
                key = (msg.get_srcSystem(), msg.get_srcComponent())
                enc = self._retime_tx.get(key)
                if enc is None:
                    enc = self._retime_tx[key] = apm.MAVLink(None, *key)
                enc.seq = msg.get_seq()  # the vehicle's own sequence, as it sent the frame
                out.append(bytes(msg.pack(enc)))
            else:
                out.append(bytes(msg.get_msgbuf()))
        return b"".join(out)

    def _relay(self, sender: _Vehicle, msg: apm.MAVLink_message) -> None:
        """A neighbour's state, just heard, to each agent that hears it, dated in that agent's
        vehicle clock through the fleet clock (module doc)."""
        for sysid, heard in self.hears.items():
            if sender.sysid not in heard:
                continue
            receiver = self.vehicles[sysid]
            if receiver.offset_ms is None or sender.offset_ms is None:
                continue
            t_ms = round(msg.time_boot_ms + sender.offset_ms - receiver.offset_ms)
            if t_ms < 0:
                continue
            copy = apm.MAVLink_global_position_int_message(
                t_ms, msg.lat, msg.lon, msg.alt, msg.relative_alt, msg.vx, msg.vy, msg.vz,
                msg.hdg)
            tx = self._relay_tx.get((sender.sysid, sysid))
            if tx is None:
                tx = self._relay_tx[(sender.sysid, sysid)] = apm.MAVLink(None, sender.sysid, 1)
            self.sock.sendto(copy.pack(tx), ("127.0.0.1", self.agent_ports[sysid]))
            tx.seq = (tx.seq + 1) % 256  # pack() does not advance it


def _spawn_instance(binary: Path, defaults: list[Path], workdir: Path, sysid: int,
                    home: tuple[float, float, float, float], speedup: float,
                    agent_port: int, gcs_port: int, rc_port: int) -> subprocess.Popen[bytes]:
    from gcs_tools.run import _spawn

    workdir.mkdir(parents=True, exist_ok=True)
    lat, lon, alt, hdg = home
    cmd = [str(binary), "-S", "--model", "plane", "--speedup", f"{speedup:g}", "-w",
           "--defaults", ",".join(str(p) for p in defaults),
           "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},{hdg:.1f}",
           "--sysid", str(sysid), "-I", str(sysid - 1),
           "--serial0", f"udpclient:127.0.0.1:{agent_port}",
           "--serial1", f"udpclient:127.0.0.1:{gcs_port}", "--serial2", "none",
           "--rc-in-port", str(rc_port)]
    return _spawn(cmd, workdir / "arduplane.log", cwd=workdir)  # eeprom.bin, logs/ go there


def fly_ardupilot(cfg: RunConfig, binary: Path, defaults: Path | None) -> RunResult:
    """Fly ``cfg`` with ArduPlane SITL instances (module doc); the run directory as `fsitl
    run` leaves it (flight.tlog from the hand-over on, logs/, scenario.yaml)."""
    from gcs_tools.run import RunResult, _spawn, _stop_all, prepare_run_dir

    out = cfg.out_dir
    scenario_path = prepare_run_dir(cfg)
    sc = cfg.scenario
    result = RunResult(out_dir=out, tlog=out / "flight.tlog")
    ids = list(sc.drone_ids)
    result.hosts = {f"agent{s}": [s] for s in ids}
    speedup = cfg.speedup if cfg.clock == "speedup" else 1.0
    base = free_udp_block(max(ids))
    agent_ports = {s: base + s - 1 for s in ids}
    rc_base = free_udp_block(max(ids))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", free_udp_port()))
    sock.setblocking(False)
    gcs_port = sock.getsockname()[1]
    overlay = out / "ardupilot" / "fsitl.parm"
    overlay.parent.mkdir(parents=True, exist_ok=True)
    overlay.write_text(f"TKOFF_ALT {TAKEOFF_ALT_M:g}\n")
    parms = ([defaults.resolve()] if defaults is not None else []) + [overlay.resolve()]
    heading_deg = math.degrees(sc.route_heading_rad()) % 360.0  # the take-off's runway
    rows = topology_for(sc, cfg.method)
    hears = {s: frozenset(int(j) for j in rows.row(s).ids) for s in ids}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    py = sys.executable
    started = time.monotonic()
    fleet: _Fleet | None = None
    try:
        for s in ids:  # agents first: the instances' first packets must find them listening
            procs[f"agent{s}"] = _spawn(
                [py, "-m", "agent", str(scenario_path), "--id", str(s), "--method", cfg.method,
                 "--output", cfg.output, "--port", str(agent_ports[s])],
                out / "logs" / f"agent{s}.log")
        vehicles: dict[int, _Vehicle] = {}
        for s in ids:
            start = sc.drone(s).start
            lla = frames.local_to_geodetic([start.x_m, start.y_m, start.alt_m],
                                           sc.home).reshape(3)
            ground = float(lla[2]) - TAKEOFF_ALT_M
            proc = _spawn_instance(binary, parms, out / "ardupilot" / str(s), s,
                                   (float(lla[0]), float(lla[1]), ground, heading_deg),
                                   speedup, agent_ports[s], gcs_port, rc_base + s - 1)
            procs[f"arduplane{s}"] = proc
            vehicles[s] = _Vehicle(s, proc)
        fleet = _Fleet(vehicles, sock, speedup, agent_ports, hears)
        _take_off(fleet, procs, result)
        if not result.failed:
            fleet.recorder = TlogRecorder(result.tlog)
            fleet.raw_recorder = TlogRecorder(out / "ardupilot" / "raw.tlog")
            handover_ms = {s: v.t_ms for s, v in vehicles.items()}
            duration_s = cfg.duration_s if cfg.duration_s is not None else sc.duration_s
            end_ms = min(handover_ms.values()) + duration_s * 1e3
            print(f"fsitl run: {len(ids)} ArduPlanes handed over at t = "
                  f"{min(handover_ms.values()) / 1e3:.1f} s; flying {duration_s:g} s",
                  file=sys.stderr, flush=True)
            while min(v.t_ms for v in vehicles.values()) < end_ms:
                fleet.pump(0.05)
                for name, p in procs.items():
                    if p.poll() is not None:
                        result.failed.append(name)
                if result.failed:
                    break
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        _stop_all(procs)
        for rec in (fleet.recorder, fleet.raw_recorder) if fleet is not None else ():
            if rec is not None:
                rec.close()
        sock.close()
    result.wall_s = time.monotonic() - started
    if fleet is not None:
        (out / "logs" / "ardupilot-statustext.log").write_text(
            "\n".join(fleet.statustext) + "\n")
    from gcs_tools import agent_summary

    agent_summary.record(out)
    for name, p in procs.items():
        result.returncodes[name] = p.returncode
    return result


def _take_off(fleet: _Fleet, procs: dict[str, subprocess.Popen[bytes]],
              result: RunResult, alt_m: float = TAKEOFF_ALT_M) -> None:
    """TAKEOFF and arm every instance, then GUIDED for all once all have climbed to
    ``alt_m`` (the instances' TKOFF_ALT)."""
    vehicles = fleet.vehicles
    last_try = -math.inf
    while True:
        fleet.pump(0.05)
        dead = [name for name, p in procs.items() if p.poll() is not None]
        if dead:
            result.failed.extend(dead)
            result.reasons.update({n: "exited during the take-off" for n in dead})
            return
        if vehicles and min(v.t_ms for v in vehicles.values()) > TAKEOFF_TIMEOUT_SIM_S * 1e3:
            late = [f"arduplane{s}" for s, v in vehicles.items()
                    if v.rel_alt_m < alt_m - HANDOVER_BELOW_M]
            result.failed.extend(late)
            result.reasons.update({n: f"not at {alt_m:g} m within "
                                      f"{TAKEOFF_TIMEOUT_SIM_S:g} s" for n in late})
            return
        if all(v.armed and v.streaming and v.rel_alt_m >= alt_m - HANDOVER_BELOW_M
               for v in vehicles.values()):
            break
        now = time.monotonic()
        if now - last_try < 1.0 / max(fleet.speedup, 1.0):  # about once a simulated second
            continue
        last_try = now
        for v in vehicles.values():
            if v.mode != PLANE_TAKEOFF:
                fleet.command(v, apm.MAV_CMD_DO_SET_MODE, apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              PLANE_TAKEOFF)
        # armed in one pass once every one may be: the instances run on one wall clock, so
        # they climb out together and reach the formation's start together (armed each as
        # soon as it could, the first was 15 m ahead of the last: its boot came 0.2 s sooner)
        if all(v.prearm_ok and v.mode == PLANE_TAKEOFF for v in vehicles.values()) or any(
                v.armed for v in vehicles.values()):
            for v in vehicles.values():
                if not v.armed:
                    fleet.command(v, apm.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    deadline = time.monotonic() + 10.0
    while any(v.mode != PLANE_GUIDED for v in vehicles.values()) and time.monotonic() < deadline:
        for v in vehicles.values():
            if v.mode != PLANE_GUIDED:
                fleet.command(v, apm.MAV_CMD_DO_SET_MODE, apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              PLANE_GUIDED)
        fleet.pump(0.2)
    late = [f"arduplane{s}" for s, v in vehicles.items() if v.mode != PLANE_GUIDED]
    result.failed.extend(late)
    result.reasons.update({n: "did not take GUIDED" for n in late})
