"""Flights beyond MAVLink's 255 sysids: GLOBAL_POSITION_INT as arrays in ``flight.npz``.

One concern: the batch engine's record of a fleet a tlog cannot hold (a MAVLink sysid is one
byte). It keeps what the GCS link's GLOBAL_POSITION_INT stream would carry (its 10 Hz
rate, its integer units) for every vehicle, and loads back as a FlightLog whose vehicles
have positions only, so the report, the plots of positions and compare work on it.

Interface:
    PositionRecord()  .add(time_boot_ms, lat_e7, lon_e7, alt_mm, vel_cms); .save(path, sysids)
    load_npz(path, home) -> FlightLog       # FlightLog.load does this for a .npz path
    flight_from_arrays(path, sysids, t_s, gpi, home, hud=, servo=, messages=) -> FlightLog
        # the same from arrays in memory (batch/stack.py's runs, with HUD and servo series)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gcs_tools.tlog import (
    AttitudeSeries,
    FlightLog,
    HeartbeatSeries,
    Home,
    HudSeries,
    NavSeries,
    PositionSeries,
    ServoSeries,
    VehicleLog,
)
from scenarios import frames

IntArray = npt.NDArray[np.int64]


class PositionRecord:
    """GLOBAL_POSITION_INT fields of the whole fleet per sample, int32 as on the wire."""

    def __init__(self) -> None:
        self.time_ms: list[int] = []
        self.rows: list[npt.NDArray[np.int32]] = []

    def add(self, time_boot_ms: int, lat_e7: IntArray, lon_e7: IntArray, alt_mm: IntArray,
            vel_cms: IntArray) -> None:
        self.time_ms.append(time_boot_ms)
        self.rows.append(np.column_stack((lat_e7, lon_e7, alt_mm, vel_cms)).astype(np.int32))

    def save(self, path: Path, sysids: list[int]) -> None:
        gpi = np.stack(self.rows) if self.rows else np.zeros((0, len(sysids), 6), np.int32)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, sysids=np.array(sysids, dtype=np.int64),
                 time_boot_ms=np.array(self.time_ms, dtype=np.int64), gpi=gpi)
        tmp.replace(path)


# One read-only empty series shared by every vehicle's absent messages: 10,000 drones would
# otherwise allocate 180,000 empty arrays
_NONE = np.zeros(0)
_NONE.flags.writeable = False


def _empty(k: int) -> list[npt.NDArray[np.float64]]:
    return [_NONE] * k


def load_npz(path: str | os.PathLike[str], home: frames.HomeLike | None = None) -> FlightLog:
    with np.load(path) as data:
        sysids, t_ms, gpi = data["sysids"], data["time_boot_ms"], data["gpi"]
    return flight_from_arrays(Path(path), sysids.tolist(), t_ms * 1e-3, gpi, home)


def flight_from_arrays(path: Path, sysids: list[int], t_s: npt.NDArray[np.float64],
                       gpi: npt.NDArray[np.int64] | npt.NDArray[np.int32],
                       home: frames.HomeLike | None = None,
                       hud: tuple[npt.NDArray[np.float64], npt.NDArray[Any]] | None = None,
                       servo: tuple[npt.NDArray[np.float64], npt.NDArray[Any]] | None = None,
                       messages: npt.NDArray[np.int64] | None = None) -> FlightLog:
    """A FlightLog from a fleet's arrays: GLOBAL_POSITION_INT fields (T, N, 6) at t_s, and
    optionally VFR_HUD (times, (T', N, 4): airspeed, groundspeed, throttle %, climb),
    SERVO_OUTPUT_RAW (times, (T'', N, 3) microseconds) and each vehicle's message count."""
    t = np.asarray(t_s, dtype=np.float64)
    fields = np.asarray(gpi, dtype=np.float64)
    lat, lon, alt = fields[..., 0] * 1e-7, fields[..., 1] * 1e-7, fields[..., 2] * 1e-3
    if home is None:
        home_v = (Home(float(lat[0, 0]), float(lon[0, 0]), float(alt[0, 0])) if len(t)
                  else Home(0.0, 0.0, 0.0))
    else:
        home_v = Home(float(home.lat_deg), float(home.lon_deg), float(home.alt_m))
    local = frames.geodetic_to_local(np.stack((lat, lon, alt), axis=-1).reshape(-1, 3),
                                     home_v).reshape(len(t), len(sysids), 3)
    vel = fields[..., 3:] * 1e-2
    vehicles: dict[int, VehicleLog] = {}
    if len(t):
        for k, s in enumerate(sysids):
            hud_k = HudSeries(*_empty(5))
            if hud is not None:
                h = hud[1][:, k].astype(np.float64)
                hud_k = HudSeries(hud[0], h[:, 0], h[:, 1], h[:, 2], h[:, 3])
            servo_k = (ServoSeries(servo[0], (servo[1][:, k, 0] - 1500) / 500.0,
                                   (servo[1][:, k, 1] - 1500) / 500.0,
                                   (servo[1][:, k, 2] - 1000) / 1000.0)
                       if servo is not None else ServoSeries(*_empty(4)))
            count = int(messages[k]) if messages is not None else len(t)
            vehicles[s] = VehicleLog(
                sysid=s,
                position=PositionSeries(t, lat[:, k], lon[:, k], alt[:, k], local[:, k, 0],
                                        local[:, k, 1], local[:, k, 2], vel[:, k, 0],
                                        vel[:, k, 1], vel[:, k, 2]),
                attitude=AttitudeSeries(*_empty(4)),
                hud=hud_k,
                nav=NavSeries(*_empty(5)),
                servo=servo_k,
                heartbeat=HeartbeatSeries(np.zeros(0), np.zeros(0, dtype=np.int64),
                                          np.zeros(0, dtype=bool), np.zeros(0, dtype=bool)),
                message_counts={"GLOBAL_POSITION_INT": len(t)},
                messages=count,
                first_time_s=float(t[0]),
                last_time_s=float(t[-1]),
            )
    return FlightLog(path=path, home=home_v, vehicles=vehicles, records=len(t) * len(sysids))
