"""The MQTT payloads (scenarios.mqtt): the schema files are current, they bite, and the JSON
round trip is exact (the MQTT radio's lockstep flight depends on it)."""

from __future__ import annotations

import json

import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st

from scenarios.mqtt import SCHEMA_DIR, VehicleState, schemas


def _state(**over: object) -> VehicleState:
    fields: dict[str, object] = dict(
        sysid=3, source="agent", time_s=12.35, lat_deg=30.0093511, lon_deg=120.04418729999999,
        alt_m=500.508, x_m=1.0, y_m=2.0, local_alt_m=3.0, vel_ned_mps=(12.73, 12.73, -0.2),
        roll_deg=1.0, pitch_deg=2.0, yaw_deg=45.0, airspeed_mps=18.0, mode="GUIDED",
        armed=True, failsafe=False)
    fields.update(over)
    return VehicleState.model_validate(fields)


def test_schema_files_in_docs_are_the_models_schemas() -> None:
    for name, text in schemas().items():
        path = SCHEMA_DIR / name
        assert path.exists(), f"{path} missing: run python -m scenarios.mqtt"
        assert path.read_text() == text, f"{path} is stale: run python -m scenarios.mqtt"


def test_schema_accepts_a_payload_and_rejects_broken_ones() -> None:
    schema = json.loads((SCHEMA_DIR / "state.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    good = json.loads(_state().to_json())
    jsonschema.validate(good, schema)
    for broken in ({**good, "extra": 1}, {k: v for k, v in good.items() if k != "lat_deg"},
                   {**good, "sysid": 0}, {**good, "lat_deg": 91.0},
                   {**good, "vel_ned_mps": [1.0, 2.0]}, {**good, "source": "someone"}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(broken, schema)


@given(lat=st.integers(-900_000_000, 900_000_000), lon=st.integers(-1_800_000_000, 1_800_000_000),
       alt=st.integers(-10**6, 10**7), v=st.integers(-32768, 32767),
       t=st.integers(0, 2**32 - 1))
def test_radio_numbers_round_trip_bit_exactly(lat: int, lon: int, alt: int, v: int,
                                              t: int) -> None:
    sent = _state(lat_deg=lat * 1e-7, lon_deg=lon * 1e-7, alt_m=alt * 1e-3, time_s=t * 1e-3,
                  vel_ned_mps=(v * 0.01, -v * 0.01, v * 0.01))
    got = VehicleState.model_validate_json(sent.to_json())
    assert got == sent
    assert (got.lat_deg, got.lon_deg, got.alt_m, got.time_s) == (lat * 1e-7, lon * 1e-7,
                                                                  alt * 1e-3, t * 1e-3)
