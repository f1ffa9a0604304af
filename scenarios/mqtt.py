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
encode and decode, so what is documented is what flies. JSON floats round-trip exactly
(shortest repr), which keeps a lockstep flight over MQTT identical to one over the fdm radio.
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
    "SwarmState",
    "ValidationError",
    "VehicleEvent",
    "VehicleState",
    "event_topic",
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


class VehicleState(_Payload):
    """One vehicle's state at ``time_s``. Positions as GLOBAL_POSITION_INT carries them."""

    model_config = ConfigDict(title="fsitl vehicle state (<prefix>/<sysid>/state)")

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

    time_s: float = Field(ge=0, description="newest simulation time heard")
    count: int = Field(ge=0, description="vehicles heard")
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
