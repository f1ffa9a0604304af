"""The MQTT vocabulary every fsitl process shares: topics and payloads (docs/mqtt/*.json).

Topics, under a prefix (default ``fsitl``):
- ``<prefix>/<sysid>/state``  ``VehicleState``: one vehicle's state. The agents publish it once
  per control period (the MQTT radio: neighbours read it instead of the fdm's radio) and
  ``fsitl mqtt-bridge`` at ``--rate`` Hz (a dashboard feed). One payload for both, so a
  subscriber need not know who produced it (``source`` says).
- ``<prefix>/<sysid>/event``  ``VehicleEvent``: STATUSTEXT, mode and failsafe changes.
- ``<prefix>/swarm``           ``SwarmState``: count, time, minimum separation, formation error.
- ``<prefix>/<sysid>/online``  ``Online``: retained; the bridge's last will sets it false.

Payloads are pydantic models (``extra="forbid"``): their JSON Schemas are generated into
``docs/mqtt/`` by ``write_schemas`` (a test keeps the files current), and the same models
encode and decode, so what is documented is what flies. A state's position, velocity and
time are GLOBAL_POSITION_INT's integers as decimals (``gpi_fields``: 1e-7 deg, mm, cm/s,
ms); ``VehicleState.gpi_units`` recovers the integers exactly, so an agent hearing a state
over MQTT computes with the very numbers the fdm radio would have relayed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = [
    "DEFAULT_PREFIX",
    "SCHEMA_DIR",
    "Online",
    "RadioDrops",
    "SwarmState",
    "ValidationError",
    "VehicleEvent",
    "VehicleState",
    "event_topic",
    "gpi_fields",
    "online_topic",
    "schemas",
    "state_topic",
    "swarm_topic",
    "sysid_of_topic",
    "write_schemas",
]

DEFAULT_PREFIX = "fsitl"
SCHEMA_DIR = Path(__file__).resolve().parents[1] / "docs" / "mqtt"
QOS = 0  # telemetry: a lost state is replaced by the next one within a control period


def state_topic(prefix: str, sysid: int | str) -> str:
    return f"{prefix}/{sysid}/state"


def event_topic(prefix: str, sysid: int) -> str:
    return f"{prefix}/{sysid}/event"


def online_topic(prefix: str, sysid: int) -> str:
    return f"{prefix}/{sysid}/online"


def swarm_topic(prefix: str) -> str:
    return f"{prefix}/swarm"


def sysid_of_topic(topic: str) -> int | None:
    """The sysid of ``<prefix>/<sysid>/<leaf>`` (None if the level is not a number)."""
    parts = topic.split("/")
    if len(parts) < 3 or not parts[-2].isdigit():
        return None
    return int(parts[-2])


class _Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def to_json(self) -> bytes:
        return self.model_dump_json().encode()


class RadioDrops(_Payload):
    """What an agent host's MQTT radio heard and dropped, by reason (scenarios/mqtt_auth.py)."""

    model_config = ConfigDict(title="fsitl radio drops (in an agent's state)")

    unsigned: int = Field(ge=0)
    bad_tag: int = Field(ge=0)
    replayed: int = Field(ge=0)
    future: int = Field(ge=0, description="dated too far past the receiver's clock")
    invalid: int = Field(ge=0, description="not JSON, not a state, or NaN fields")
    oversized: int = Field(ge=0)
    wrong_topic: int = Field(ge=0, description="sysid not the topic's")


class VehicleState(_Payload):
    """One vehicle's state at ``time_s``. Positions as GLOBAL_POSITION_INT carries them."""

    # allow_inf_nan: pydantic's JSON parser would take NaN / Infinity, which no vehicle is at
    model_config = ConfigDict(title="fsitl vehicle state (<prefix>/<sysid>/state)",
                              allow_inf_nan=False)

    sysid: int = Field(ge=1, le=255)
    source: Literal["agent", "bridge"] = Field(
        description="who published it: the vehicle's agent (MQTT radio) or mqtt-bridge")
    time_s: float = Field(ge=0, description="simulation time of the sample (time_boot_ms/1000)")
    lat_deg: float = Field(ge=-90, le=90)
    lon_deg: float = Field(ge=-180, le=180)
    alt_m: float = Field(description="altitude above mean sea level")
    x_m: float = Field(description="local frame: north of home")
    y_m: float = Field(description="local frame: east of home")
    local_alt_m: float = Field(description="local frame: up from home")
    vel_ned_mps: tuple[float, float, float] = Field(description="velocity north, east, down")
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    airspeed_mps: float
    mode: str = Field(description="HOLD, GUIDED, FAILSAFE, or UNKNOWN before a heartbeat")
    armed: bool
    failsafe: bool
    dropped: RadioDrops | None = Field(
        default=None, description="agents: what their radio dropped so far (fsitl monitor)")
    # signed states (scenarios/mqtt_auth.py): the sender's counter, then the tag, last
    counter: int | None = Field(
        default=None, ge=0, lt=2**63,
        description="signed states: the sender's counter, larger in each state it signs")
    tag: str | None = Field(
        default=None, pattern="^[0-9a-f]{64}$",
        description="signed states: HMAC-SHA256 of the topic and the payload's bytes up to "
                    "this member (scenarios/mqtt_auth.py)")

    def to_json(self) -> bytes:
        """Unsigned states carry neither counter nor tag (absent rather than null)."""
        return self.model_dump_json(exclude_none=True).encode()

    def gpi_units(self) -> tuple[int, int, int, int, int, int, int]:
        """(time_boot_ms, lat 1e-7 deg, lon 1e-7 deg, alt mm, vx, vy, vz cm/s): exact, since
        each number is an integer over a power of ten well inside a double's precision."""
        vn, ve, vd = self.vel_ned_mps
        return (round(self.time_s * 1e3), round(self.lat_deg * 1e7), round(self.lon_deg * 1e7),
                round(self.alt_m * 1e3), round(vn * 1e2), round(ve * 1e2), round(vd * 1e2))


def gpi_fields(time_boot_ms: int, lat: int, lon: int, alt: int, vx: int, vy: int,
               vz: int) -> dict[str, object]:
    """VehicleState's time, position and velocity from GLOBAL_POSITION_INT's integers."""
    return {"time_s": time_boot_ms / 1e3, "lat_deg": lat / 1e7, "lon_deg": lon / 1e7,
            "alt_m": alt / 1e3, "vel_ned_mps": (vx / 1e2, vy / 1e2, vz / 1e2)}


class VehicleEvent(_Payload):
    model_config = ConfigDict(title="fsitl vehicle event (<prefix>/<sysid>/event)")

    sysid: int = Field(ge=1, le=255)
    time_s: float = Field(ge=0)
    kind: Literal["statustext", "mode", "failsafe"]
    text: str = Field(description="STATUSTEXT text, or a sentence for a change")
    severity: int | None = Field(default=None, description="MAV_SEVERITY of a STATUSTEXT")
    mode: str | None = Field(default=None, description="the new mode (kind mode)")
    previous_mode: str | None = None
    failsafe: bool | None = Field(default=None, description="failsafe now on (kind failsafe)")


class SwarmState(_Payload):
    model_config = ConfigDict(title="fsitl swarm state (<prefix>/swarm)")

    time_s: float = Field(ge=0, description="simulation time every vehicle counted has reached")
    count: int = Field(ge=0, description="vehicles heard within the last simulated second")
    min_separation_m: float | None = Field(description="closest pair's distance (None: < 2)")
    min_pair: tuple[int, int] | None
    formation_error_rms_m: float | None = Field(
        description="RMS of |d - desired| over the formation pairs (docs/metrics.md)")
    formation_error_max_m: float | None


class Online(_Payload):
    model_config = ConfigDict(title="fsitl presence (<prefix>/<sysid>/online, retained)")

    sysid: int = Field(ge=1, le=255)
    online: bool
    reason: str = Field(description="why: bridge up, bridge stopped, bridge lost (last will)")


PAYLOADS: dict[str, type[_Payload]] = {
    "state": VehicleState, "event": VehicleEvent, "swarm": SwarmState, "online": Online,
}


def schemas() -> dict[str, str]:
    """File name -> JSON Schema text of every payload."""
    out = {}
    for name, model in PAYLOADS.items():
        schema = {"$schema": "https://json-schema.org/draft/2020-12/schema",
                  **model.model_json_schema()}
        out[f"{name}.schema.json"] = json.dumps(schema, indent=2) + "\n"
    return out


def write_schemas(directory: Path = SCHEMA_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, text in schemas().items():
        path = directory / name
        path.write_text(text)
        out.append(path)
    return out


if __name__ == "__main__":
    for p in write_schemas():
        print(p)
