"""Telemetry logs (.tlog): writing, tolerant reading, and parsing into typed time series.

Interface:
- ``TlogWriter(path, flush_interval_s=1.0)``: ``write(timestamp_us, packet)``, ``poll()``,
  ``flush()``, ``close()``; a context manager. Each record is an 8-byte big-endian count of
  microseconds since the Unix epoch followed by one raw MAVLink packet (the format QGC,
  MAVProxy and ``mavlogdump.py`` read). Data is flushed and fsync'ed at least every
  ``flush_interval_s`` of wall time when ``write`` or ``poll`` is called.
- ``split_packets(datagram) -> list[bytes]``: the MAVLink packets framed in one datagram.
- ``read_tlog(path) -> Iterator[(timestamp_us, MAVLink message)]``: stops quietly at a
  truncated last record and skips records whose checksum fails.
- ``FlightLog.load(path, home=None)``: the whole log parsed once into per-sysid numpy series
  (``VehicleLog``); time is simulation time from the vehicle's own time fields.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from scenarios import frames
from scenarios.datagrams import frame_length
from scenarios.links import MODE_FAILSAFE
from scenarios.modes import decode_heartbeat

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

_TS = struct.Struct(">Q")

MAV_TYPE_GCS = 6
MAV_STATE_CRITICAL = 5


class TlogWriter:
    """Append-only tlog writer that bounds what a crash can lose to ``flush_interval_s``."""

    def __init__(self, path: str | os.PathLike[str], flush_interval_s: float = 1.0) -> None:
        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self._file = open(self.path, "wb")  # noqa: SIM115 - lifetime is the writer's
        self._last_sync = time.monotonic()
        self._dirty = False
        self.records = 0

    def write(self, timestamp_us: int, packet: bytes) -> None:
        self._file.write(_TS.pack(timestamp_us) + packet)
        self.records += 1
        self._dirty = True
        self.poll()

    def poll(self) -> None:
        """Flush if the interval has elapsed; call it when idle so quiet links still sync."""
        if self._dirty and time.monotonic() - self._last_sync >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        if self._file.closed:
            return
        self._file.flush()
        os.fsync(self._file.fileno())
        self._last_sync = time.monotonic()
        self._dirty = False

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def packet_length(buf: bytes | bytearray | memoryview, offset: int = 0) -> int | None:
    """Length of the MAVLink packet starting at ``offset``; None if no packet starts there
    or the header is incomplete (scenarios.datagrams.frame_length)."""
    return frame_length(buf, offset)


def split_packets(datagram: bytes) -> list[bytes]:
    """MAVLink packets in one UDP datagram; the whole datagram if it does not frame cleanly
    (so a recorder never drops bytes it does not understand)."""
    out: list[bytes] = []
    offset = 0
    while offset < len(datagram):
        n = packet_length(datagram, offset)
        if n is None or offset + n > len(datagram):
            return [datagram] if not out else [*out, datagram[offset:]]
        out.append(datagram[offset : offset + n])
        offset += n
    return out


class PacketDecoder:
    """Stateless decoding of single packets (no sequence tracking, any sysid)."""

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True

    def decode(self, packet: bytes) -> Any | None:
        try:
            return self._mav.decode(bytearray(packet))
        except Exception:  # pymavlink raises bare MAVError / struct.error / KeyError variants
            return None


def read_tlog(path: str | os.PathLike[str]) -> Iterator[tuple[int, Any]]:
    """Yield (timestamp_us, message) for every decodable record. A truncated final record
    ends the iteration; a record that fails its checksum is skipped; unframed bytes are
    skipped one at a time until a record header with a MAVLink start byte is found."""
    data = Path(path).read_bytes()
    decoder = PacketDecoder()
    offset = 0
    end = len(data)
    while offset + _TS.size < end:
        n = packet_length(data, offset + _TS.size)
        if n is None:
            offset += 1  # resynchronise: corrupt or foreign bytes
            continue
        start = offset + _TS.size
        if start + n > end:
            return  # truncated last packet (e.g. SIGKILL mid-write)
        msg = decoder.decode(data[start : start + n])
        if msg is None:
            offset += 1
            continue
        (ts_us,) = _TS.unpack_from(data, offset)
        yield ts_us, msg
        offset = start + n


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class PositionSeries:
    """GLOBAL_POSITION_INT; local x north / y east / alt up in metres about the home."""

    time_s: FloatArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    alt_msl_m: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    alt_m: FloatArray
    vn_mps: FloatArray
    ve_mps: FloatArray
    vd_mps: FloatArray

    def local_m(self) -> FloatArray:
        """(T, 3) array of x north, y east, alt up."""
        return np.column_stack([self.x_m, self.y_m, self.alt_m])


@dataclass(frozen=True)
class AttitudeSeries:
    time_s: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray


@dataclass(frozen=True)
class HudSeries:
    """VFR_HUD (no time field of its own: time estimated from the tlog stamps)."""

    time_s: FloatArray
    airspeed_mps: FloatArray
    groundspeed_mps: FloatArray
    throttle_pct: FloatArray
    climb_mps: FloatArray


@dataclass(frozen=True)
class NavSeries:
    """NAV_CONTROLLER_OUTPUT: the inner loops' commands (time estimated like VFR_HUD)."""

    time_s: FloatArray
    nav_roll_rad: FloatArray
    nav_pitch_rad: FloatArray
    nav_bearing_rad: FloatArray
    aspd_error_mps: FloatArray  # commanded - actual airspeed


@dataclass(frozen=True)
class ServoSeries:
    """SERVO_OUTPUT_RAW normalised: aileron / elevator in [-1, 1], throttle in [0, 1]."""

    time_s: FloatArray
    aileron: FloatArray
    elevator: FloatArray
    throttle: FloatArray


@dataclass(frozen=True)
class HeartbeatSeries:
    time_s: FloatArray
    mode: IntArray  # fsitl's mode (scenarios.links MODE_*), decoded per autopilot; -1: other
    armed: BoolArray
    failsafe: BoolArray


@dataclass(frozen=True)
class VehicleLog:
    sysid: int
    position: PositionSeries
    attitude: AttitudeSeries
    hud: HudSeries
    nav: NavSeries
    servo: ServoSeries
    heartbeat: HeartbeatSeries
    message_counts: Mapping[str, int]
    messages: int
    first_time_s: float
    last_time_s: float


@dataclass(frozen=True)
class FlightLog:
    path: Path
    home: Home
    vehicles: Mapping[int, VehicleLog]
    records: int

    @property
    def sysids(self) -> list[int]:
        return sorted(self.vehicles)

    @classmethod
    def load(cls, path: str | os.PathLike[str], home: frames.HomeLike | None = None) -> FlightLog:
        """Parse a tlog once. Vehicles are the sysids that sent GLOBAL_POSITION_INT.
        Without ``home`` the first position of the lowest such sysid is the origin.
        A ``.npz`` path is a batch flight beyond 255 sysids (gcs_tools.flight_arrays)."""
        if Path(path).suffix == ".npz":
            from gcs_tools.flight_arrays import load_npz

            return load_npz(path, home)
        builders: dict[int, _VehicleBuilder] = {}
        records = 0
        for ts_us, msg in read_tlog(path):
            records += 1
            sysid = int(msg.get_srcSystem())
            b = builders.get(sysid)
            if b is None:
                b = builders[sysid] = _VehicleBuilder(sysid)
            b.add(ts_us, msg)
        with_pos = {s: b for s, b in builders.items() if b.pos}
        if home is None:
            if with_pos:
                first = with_pos[min(with_pos)].pos[0]
                home_v = Home(first[1], first[2], first[3])
            else:
                home_v = Home(0.0, 0.0, 0.0)
        else:
            home_v = Home(float(home.lat_deg), float(home.lon_deg), float(home.alt_m))
        vehicles = {s: with_pos[s].build(home_v) for s in sorted(with_pos)}
        return cls(path=Path(path), home=home_v, vehicles=vehicles, records=records)


def _cols(rows: list[tuple[float, ...]], width: int) -> list[FloatArray]:
    if not rows:
        return [np.zeros(0) for _ in range(width)]
    arr = np.asarray(rows, dtype=np.float64)
    order = np.argsort(arr[:, 0], kind="stable")
    arr = arr[order]
    return [arr[:, k] for k in range(width)]


@dataclass
class _VehicleBuilder:
    """Per-sysid accumulation while the log is read (the only per-message Python loop)."""

    sysid: int
    pos: list[tuple[float, ...]] = field(default_factory=list)
    att: list[tuple[float, ...]] = field(default_factory=list)
    hud: list[tuple[float, ...]] = field(default_factory=list)
    nav: list[tuple[float, ...]] = field(default_factory=list)
    servo: list[tuple[float, ...]] = field(default_factory=list)
    hb: list[tuple[float, ...]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    messages: int = 0
    anchor_boot_s: float | None = None
    anchor_ts_us: int = 0
    servo_wraps: int = 0
    servo_last_us: int = -1
    first_s: float = float("inf")
    last_s: float = float("-inf")

    def _estimate(self, ts_us: int) -> float | None:
        # Messages without a time field: the vehicle's latest time_boot_ms plus the tlog
        # time elapsed since it arrived (zero for sim-stamped logs, small for wall ones).
        if self.anchor_boot_s is None:
            return None
        return self.anchor_boot_s + max(0.0, (ts_us - self.anchor_ts_us) * 1e-6)

    def add(self, ts_us: int, msg: Any) -> None:
        name = msg.get_type()
        self.counts[name] = self.counts.get(name, 0) + 1
        self.messages += 1
        boot_ms = getattr(msg, "time_boot_ms", None)
        t: float | None
        if isinstance(boot_ms, int):
            t = boot_ms * 1e-3
            self.anchor_boot_s, self.anchor_ts_us = t, ts_us
        elif name == "SERVO_OUTPUT_RAW":
            us = int(msg.time_usec)
            if self.servo_last_us >= 0 and us + (1 << 31) < self.servo_last_us:
                self.servo_wraps += 1  # uint32 microseconds wrap every 71.6 min
            self.servo_last_us = us
            t = (us + self.servo_wraps * (1 << 32)) * 1e-6
            est = self._estimate(ts_us)
            # time_usec is "since boot" for most autopilots, but some senders fill it with a
            # truncated Unix time: trust it only when it agrees with time_boot_ms.
            if est is not None and abs(t - est) > 1.0:
                t = est
        else:
            t = self._estimate(ts_us)
        if t is None:
            return
        self.first_s = min(self.first_s, t)
        self.last_s = max(self.last_s, t)
        if name == "GLOBAL_POSITION_INT":
            self.pos.append(
                (t, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                 msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2)
            )
        elif name == "ATTITUDE":
            self.att.append((t, msg.roll, msg.pitch, msg.yaw))
        elif name == "VFR_HUD":
            self.hud.append((t, msg.airspeed, msg.groundspeed, msg.throttle, msg.climb))
        elif name == "NAV_CONTROLLER_OUTPUT":
            self.nav.append(
                (t, np.radians(msg.nav_roll), np.radians(msg.nav_pitch),
                 np.radians(msg.nav_bearing), msg.aspd_error)
            )
        elif name == "SERVO_OUTPUT_RAW":
            self.servo.append(
                (t, (msg.servo1_raw - 1500) / 500.0, (msg.servo2_raw - 1500) / 500.0,
                 (msg.servo3_raw - 1000) / 1000.0)
            )
        elif name == "HEARTBEAT" and msg.type != MAV_TYPE_GCS \
                and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            # (INVALID: not an autopilot, e.g. an agent's heartbeat, which ArduPilot routes
            # from its companion link to the ground station's under the vehicle's sysid)
            armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            mode = decode_heartbeat(msg.autopilot, msg.base_mode, msg.custom_mode,
                                    msg.system_status)
            fs = mode == MODE_FAILSAFE or msg.system_status == MAV_STATE_CRITICAL
            self.hb.append((t, float(-1 if mode is None else mode), float(armed), float(fs)))

    def build(self, home: Home) -> VehicleLog:
        t, lat, lon, alt, vn, ve, vd = _cols(self.pos, 7)
        local = frames.geodetic_to_local(np.column_stack([lat, lon, alt]), home)
        position = PositionSeries(
            time_s=t, lat_deg=lat, lon_deg=lon, alt_msl_m=alt,
            x_m=local[:, 0], y_m=local[:, 1], alt_m=local[:, 2],
            vn_mps=vn, ve_mps=ve, vd_mps=vd,
        )
        at, roll, pitch, yaw = _cols(self.att, 4)
        ht, aspd, gspd, thr, climb = _cols(self.hud, 5)
        nt, nroll, npitch, nbear, aerr = _cols(self.nav, 5)
        st, ail, ele, sthr = _cols(self.servo, 4)
        bt, mode, armed, fs = _cols(self.hb, 4)
        return VehicleLog(
            sysid=self.sysid,
            position=position,
            attitude=AttitudeSeries(at, roll, pitch, yaw),
            hud=HudSeries(ht, aspd, gspd, thr, climb),
            nav=NavSeries(nt, nroll, npitch, nbear, aerr),
            servo=ServoSeries(st, ail, ele, np.clip(sthr, 0.0, 1.0)),
            heartbeat=HeartbeatSeries(bt, mode.astype(np.int64), armed > 0.5, fs > 0.5),
            message_counts=dict(self.counts),
            messages=self.messages,
            first_time_s=float(self.first_s),
            last_time_s=float(self.last_s),
        )
