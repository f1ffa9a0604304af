"""The state feed's logic, without sockets: MAVLink messages of the GCS link in, MQTT out.

``FeedCore.handle(msg)`` takes one decoded message (and gives its ``--raw`` copy);
``FeedCore.flush()``, called after each datagram (the fdm sends a vehicle's tick as one
datagram, so its HEARTBEAT, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE and VFR_HUD
belong together), gives the datagram's events (STATUSTEXT, mode and failsafe changes, stamped
with the tick's time: a HEARTBEAT carries none and comes first), then the states and the
swarm summary due at ``rate_hz`` of simulation time. Payloads are ``scenarios.mqtt``'s;
the swarm's minimum separation and formation error are gcs_tools.metrics' definitions
(``pair_distances``, ``formation_error_m``) applied to the newest position of each vehicle.
``fsitl mqtt-bridge`` (gcs_tools/mqtt_bridge.py) wraps it in sockets and MQTT clients.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.metrics import all_pairs, formation_error_m, pair_distances
from scenarios.links import MODE_FAILSAFE, MODE_NAMES, VEHICLE_COMPID
from scenarios.modes import decode_heartbeat
from scenarios.mqtt import (
    SwarmState,
    ValidationError,
    VehicleEvent,
    VehicleState,
    event_topic,
    gpi_fields,
    state_topic,
    swarm_topic,
)

STALE_S = 1.0  # a vehicle silent this long (simulation time) leaves the swarm summary


@dataclass(frozen=True)
class Outgoing:
    """One MQTT message; ``sysid`` None for the swarm topic."""

    topic: str
    payload: bytes
    sysid: int | None


@dataclass
class VehicleView:
    """The newest of each field of one vehicle, from its telemetry."""

    sysid: int
    time_s: float = -1.0
    gpi: dict[str, object] | None = None  # scenarios.mqtt.gpi_fields of the newest
    local_m: tuple[float, float, float] | None = None  # x north, y east, alt up
    attitude_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    airspeed_mps: float = 0.0
    heard: bool = False  # a heartbeat seen
    mode_id: int | None = None  # scenarios.links MODE_*, decoded in the heartbeat's encoding
    armed: bool = False
    next_state_s: float = 0.0

    @property
    def mode(self) -> str:
        return "UNKNOWN" if self.mode_id is None else MODE_NAMES[self.mode_id]

    @property
    def failsafe(self) -> bool:
        return self.mode_id == MODE_FAILSAFE


def _text(value: object) -> str:
    if isinstance(value, (bytes, bytearray)):
        return value.decode(errors="replace").rstrip("\x00")
    return str(value).rstrip("\x00")


def _jsonable(value: object) -> object:
    if isinstance(value, (bytes, bytearray)):
        return _text(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


def raw_payload(msg: mavlink.MAVLink_message) -> bytes:
    """Every field of a message as JSON, plus sysid and compid (the ``--raw`` topics)."""
    fields = {k: _jsonable(v) for k, v in msg.to_dict().items()}
    fields["sysid"] = msg.get_srcSystem()
    fields["compid"] = msg.get_srcComponent()
    return json.dumps(fields, separators=(",", ":")).encode()


@dataclass
class FeedCore:
    prefix: str
    rate_hz: float
    # formation pairs (i, j, desired m) for the formation error; None: unknown (no scenario)
    pairs: Sequence[tuple[int, int, float]] | None = None
    raw: bool = False
    raw_types: set[str] | None = None  # None: every message type
    vehicles: dict[int, VehicleView] = field(default_factory=dict)
    _newest_s: float = -1.0
    _next_swarm_s: float = 0.0
    _dirty: bool = False
    # events of the datagram being read: (vehicle, fields), stamped at flush
    _events: list[tuple[VehicleView, dict[str, object]]] = field(default_factory=list)

    def _period_after(self, t_s: float) -> float:
        return (math.floor(t_s * self.rate_hz + 1e-9) + 1) / self.rate_hz

    def handle(self, msg: mavlink.MAVLink_message) -> list[Outgoing]:
        kind = msg.get_type()
        sysid = msg.get_srcSystem()
        out: list[Outgoing] = []
        if self.raw and (self.raw_types is None or kind in self.raw_types):
            out.append(Outgoing(f"{self.prefix}/{sysid}/{kind}", raw_payload(msg), sysid))
        if msg.get_srcComponent() != VEHICLE_COMPID or not 1 <= sysid <= 255:
            return out
        v = self.vehicles.get(sysid)
        if v is None:
            v = self.vehicles[sysid] = VehicleView(sysid)
        if kind == "GLOBAL_POSITION_INT":
            t_s = msg.time_boot_ms / 1e3
            if t_s >= v.time_s:
                v.time_s = t_s
                v.gpi = gpi_fields(msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.vx, msg.vy,
                                   msg.vz)
            self._newest_s = max(self._newest_s, v.time_s)
            self._dirty = True
        elif kind == "LOCAL_POSITION_NED":
            v.local_m = (float(msg.x), float(msg.y), -float(msg.z))
        elif kind == "ATTITUDE":
            v.attitude_deg = (math.degrees(msg.roll), math.degrees(msg.pitch),
                              math.degrees(msg.yaw))
        elif kind == "VFR_HUD":
            v.airspeed_mps = float(msg.airspeed)
        elif kind == "HEARTBEAT":
            self._heartbeat(v, msg)
        elif kind == "STATUSTEXT":
            self._events.append((v, {"kind": "statustext", "text": _text(msg.text),
                                     "severity": int(msg.severity)}))
        return out

    def _heartbeat(self, v: VehicleView, msg: mavlink.MAVLink_message) -> None:
        previous_mode, previous_fs = (v.mode if v.heard else None), v.failsafe
        v.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        v.heard = True
        v.mode_id = decode_heartbeat(msg.autopilot, msg.base_mode, msg.custom_mode,
                                     msg.system_status)
        if v.mode != previous_mode:
            self._events.append((v, {"kind": "mode", "mode": v.mode,
                                     "previous_mode": previous_mode,
                                     "text": f"mode {previous_mode or 'unknown'} -> {v.mode}"}))
        if v.failsafe != previous_fs:
            self._events.append((v, {"kind": "failsafe", "failsafe": v.failsafe,
                                     "text": "failsafe on" if v.failsafe else "failsafe off"}))

    def state_of(self, v: VehicleView) -> VehicleState | None:
        """None before a position, or while a field is no state's (NaN: VehicleState
        refuses it, so a vehicle reporting one cannot put NaN on the feed)."""
        if v.gpi is None or v.local_m is None:
            return None
        try:
            return self._state_of(v, v.gpi, v.local_m)
        except ValidationError:
            return None

    def _state_of(self, v: VehicleView, gpi: dict[str, object],
                  local_m: tuple[float, float, float]) -> VehicleState:
        return VehicleState.model_validate({
            **gpi, "sysid": v.sysid, "source": "bridge", "x_m": local_m[0],
            "y_m": local_m[1], "local_alt_m": local_m[2], "roll_deg": v.attitude_deg[0],
            "pitch_deg": v.attitude_deg[1], "yaw_deg": v.attitude_deg[2],
            "airspeed_mps": v.airspeed_mps, "mode": v.mode, "armed": v.armed,
            "failsafe": v.failsafe})

    def flush(self) -> list[Outgoing]:
        """Events of the datagram just read, then the states and swarm summary due."""
        out: list[Outgoing] = []
        for v, fields in self._events:
            event = VehicleEvent.model_validate({"sysid": v.sysid, "time_s": max(v.time_s, 0.0),
                                                 **fields})
            out.append(Outgoing(event_topic(self.prefix, v.sysid), event.to_json(), v.sysid))
        self._events.clear()
        if not self._dirty:
            return out
        self._dirty = False
        for v in self.vehicles.values():
            if v.time_s < v.next_state_s:
                continue
            state = self.state_of(v)
            if state is None:
                continue
            v.next_state_s = self._period_after(v.time_s)
            out.append(Outgoing(state_topic(self.prefix, v.sysid), state.to_json(), v.sysid))
        current = self._current()
        t_swarm = min((v.time_s for v in current), default=-1.0)
        if current and t_swarm >= self._next_swarm_s:
            self._next_swarm_s = self._period_after(t_swarm)
            swarm = self.swarm()
            out.append(Outgoing(swarm_topic(self.prefix), swarm.to_json(), None))
        return out

    def _current(self) -> list[VehicleView]:
        """Vehicles placed and heard within STALE_S of the newest: the swarm waits for each
        of them to reach a period (so its pairs are of one time), but not for a vanished one."""
        return [v for v in self.vehicles.values()
                if v.local_m is not None and v.time_s >= self._newest_s - STALE_S]

    def swarm(self) -> SwarmState:
        current = self._current()
        placed = sorted((v.sysid, v.local_m) for v in current if v.local_m is not None)
        ids = [s for s, _ in placed]
        pos = np.array([p for _, p in placed], dtype=np.float64).reshape(1, -1, 3)
        min_sep: float | None = None
        min_pair: tuple[int, int] | None = None
        if len(ids) >= 2:
            ii, jj = all_pairs(len(ids))
            d = pair_distances(pos, ii, jj)[0]
            k = int(np.argmin(d))
            min_sep, min_pair = float(d[k]), (ids[int(ii[k])], ids[int(jj[k])])
        rms: float | None = None
        worst: float | None = None
        if self.pairs is not None:
            col = {s: k for k, s in enumerate(ids)}
            known = [(i, j, dd) for i, j, dd in self.pairs if i in col and j in col]
            if known:
                d = pair_distances(pos, [col[i] for i, _, _ in known],
                                   [col[j] for _, j, _ in known])
                err = formation_error_m(d, np.array([dd for _, _, dd in known]))
                if err is not None:
                    rms, worst = err.rms_m, err.max_m
        t_s = min((v.time_s for v in current), default=self._newest_s)
        return SwarmState(time_s=max(t_s, 0.0), count=len(ids),
                          min_separation_m=min_sep, min_pair=min_pair,
                          formation_error_rms_m=rms, formation_error_max_m=worst)
