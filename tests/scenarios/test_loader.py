"""Loader and schema errors: every malformed file names the field that is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from scenarios import (
    DEFAULT_SCENARIO,
    ScenarioError,
    load_scenario,
    parse_scenario,
    shipped_scenarios,
)

SHIPPED = ["climb_turn", "dense_ten", "head_on", "intruder", "paper_obstacle",
           "paper_three_drones", "paper_turns", "paper_turns_slotless", "racetrack_ten",
           "swarm_50"]


def base_data() -> dict[str, object]:
    """A small valid scenario as plain data; tests break one thing in it."""
    return {
        "name": "t",
        "duration_s": 10,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 0},
        "drones": [
            {"id": 1, "role": "leader", "start": {"x_m": 0, "y_m": 0, "alt_m": 100}},
            {"id": 2, "role": "follower", "start": {"x_m": -4, "y_m": 0, "alt_m": 100}},
            {"id": 3, "role": "follower", "start": {"x_m": 0, "y_m": -4, "alt_m": 100}},
        ],
        "route": [{"x_m": 0, "y_m": 0, "alt_m": 100}, {"x_m": 1000, "y_m": 0, "alt_m": 100}],
    }


def write(tmp_path: Path, data: object, name: str = "s.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def errors_of(path: Path) -> list[str]:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.errors, "a ScenarioError must list at least one error"
    return info.value.errors


def test_base_data_is_valid(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, base_data()))
    assert s.drone_ids == [1, 2, 3]
    assert s.apf.desired_distance_m == 4.0  # defaults filled in


def test_ints_accepted_where_floats_expected(tmp_path: Path) -> None:
    data = base_data()
    s = load_scenario(write(tmp_path, data))
    assert isinstance(s.drones[0].start.alt_m, float)
    assert s.drones[0].start.alt_m == 100.0


def _set(data: dict[str, object], path: str, value: object) -> None:
    parts = path.split(".")
    node: object = data
    for part in parts[:-1]:
        node = node[int(part)] if isinstance(node, list) else node[part]  # type: ignore[index]
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        assert isinstance(node, dict)
        node[last] = value


# (what to break, value, expected field path, a word the message must contain)
MALFORMED: list[tuple[str, object, str, str]] = [
    ("drones.1.start.alt_m", "high", "drones.1.start.alt_m", "valid number"),
    ("drones.0.start.x_m", True, "drones.0.start.x_m", "valid number"),
    ("drones.2.id", 0, "drones.2.id", "greater than or equal to 1"),
    ("drones.2.id", 2**24, "drones.2.id", "less than or equal to 16777215"),
    ("drones.2.id", 2, "drones.2.id", "duplicate drone id 2"),
    ("drones.2.id", "3", "drones.2.id", "valid integer"),
    ("drones.0.role", "follower", "drones", "exactly one drone must have role leader"),
    ("drones.1.role", "leader", "drones", "found 1, 2"),
    ("drones.1.role", "wingman", "drones.1.role", "'leader' or 'follower'"),
    ("drones.0.weight", -2, "drones.0.weight", "greater than 0"),
    ("duration_s", 0, "duration_s", "greater than 0"),
    ("duration_s", float("nan"), "duration_s", "finite"),
    ("route", [{"x_m": 0, "y_m": 0, "alt_m": 100}], "route", "at least 2 items"),
    ("route.1", {"x_m": 0, "y_m": 0, "alt_m": 200}, "route.1", "first leg must move"),
    ("route.1", {"x_m": 0, "y_m": 0}, "route.1.alt_m", "required field missing"),
    ("apf", {"r_min_m": 4.5}, "apf.r_min_m", "must be less than desired_distance_m (4.0)"),
    ("apf", {"r_max_m": 3}, "apf.r_max_m", "greater than desired_distance_m"),
    ("apf", {"c": 0}, "apf.c", "greater than 0"),
    ("apf", {"k_ij": -0.1}, "apf.k_ij", "greater than 0"),
    ("obstacle_field", {"r_min_m": 40}, "obstacle_field.r_min_m", "less than r_max_m"),
    ("radio", {"loss": 1.0}, "radio.loss", "less than 1"),
    ("radio", {"latency_ms": -5}, "radio.latency_ms", "greater than or equal to 0"),
    ("topology", {"edges": [[1, 2], [2, 2]]}, "topology.edges.1", "self-edge"),
    ("topology", {"edges": [[1, 2], [7, 1]]}, "topology.edges.1", "unknown drone id 7"),
    ("topology", {"edges": [[1, 2, 3]]}, "topology.edges.0", "at most 2 items"),
    ("topology", {"edges": [[1, 2]], "edge_weights": [[2, 1, 3]]},
     "topology.edge_weights.0", "not an edge"),
    ("formation", {"slots": {1: {"x_m": 0, "y_m": 0, "alt_m": 0}}},
     "formation.slots", "no slot for drone(s) [2, 3]"),
    ("formation", {"slots": {1: {"x_m": 0, "y_m": 0, "alt_m": 0},
                             2: {"x_m": 1, "y_m": 0, "alt_m": 0},
                             3: {"x_m": 0, "y_m": 4, "alt_m": 0}}},
     "formation.slots.2", "farther apart than apf.r_min_m"),
    ("obstacles", [{"id": "o", "center": {"x_m": 0, "y_m": 0, "alt_m": 0}, "radius_m": 0}],
     "obstacles.0.radius_m", "greater than 0"),
    ("obstacles", [{"id": "o", "center": {"x_m": 0, "y_m": 0, "alt_m": 0}, "radius_m": 1},
                   {"id": "o", "center": {"x_m": 9, "y_m": 0, "alt_m": 0}, "radius_m": 1}],
     "obstacles.1.id", "duplicate obstacle id 'o'"),
    ("home.lat_deg", 91, "home.lat_deg", "less than or equal to 90"),
    ("drones.0.start.altitude", 5, "drones.0.start.altitude", "unknown field"),
    ("name", None, "name", "valid string"),
]


@pytest.mark.parametrize(("where", "value", "path", "words"), MALFORMED)
def test_malformed_file_names_the_field(
    tmp_path: Path, where: str, value: object, path: str, words: str
) -> None:
    data = base_data()
    _set(data, where, value)
    errors = errors_of(write(tmp_path, data))
    matching = [e for e in errors if e.startswith(f"{path}: ")]
    assert matching, f"no error at {path}: {errors}"
    assert any(words in e for e in matching), errors


def test_missing_required_fields_each_reported(tmp_path: Path) -> None:
    errors = errors_of(write(tmp_path, {"name": "x"}))
    for field in ("duration_s", "home", "drones", "route"):
        assert f"{field}: required field missing" in errors


def test_all_errors_reported_not_just_the_first(tmp_path: Path) -> None:
    data = base_data()
    _set(data, "drones.1.start.alt_m", "x")
    _set(data, "apf", {"r_min_m": 5.0})
    _set(data, "radio", {"loss": 2})
    paths = {e.split(": ")[0] for e in errors_of(write(tmp_path, data))}
    assert {"drones.1.start.alt_m", "apf.r_min_m", "radio.loss"} <= paths


def test_yaml_syntax_error_has_line_number(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: t\nduration_s: 10\ndrones: [1, 2\n", encoding="utf-8")
    (error,) = errors_of(path)
    assert "YAML syntax error" in error
    assert error.startswith("line 4")


def test_duplicate_key_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "dup.yaml"
    path.write_text("name: t\nduration_s: 10\nduration_s: 20\n", encoding="utf-8")
    assert errors_of(path) == ["line 3: duplicate key 'duration_s'"]


@pytest.mark.parametrize(("text", "kind"), [("", "empty"), ("- 1\n- 2\n", "list"),
                                             ("42\n", "int")])
def test_top_level_must_be_mapping(tmp_path: Path, text: str, kind: str) -> None:
    path = tmp_path / "top.yaml"
    path.write_text(text, encoding="utf-8")
    (error,) = errors_of(path)
    assert "top level must be a mapping" in error
    assert kind in error


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path / "nowhere.yaml")
    assert "no such file" in info.value.errors[0]
    assert info.value.source.endswith("nowhere.yaml")


def test_directory_is_not_a_scenario(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path)
    assert info.value.errors == ["not a regular file"]


def test_shipped_list_and_default() -> None:
    assert shipped_scenarios() == SHIPPED
    assert DEFAULT_SCENARIO in shipped_scenarios()


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_validates(name: str) -> None:
    s = load_scenario(name)
    assert s.name == name
    assert load_scenario(f"{name}.yaml") == s


def test_local_file_wins_over_shipped_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = base_data()
    data["name"] = "local copy"
    write(tmp_path, data, "paper_three_drones.yaml")
    monkeypatch.chdir(tmp_path)
    assert load_scenario("paper_three_drones.yaml").name == "local copy"
    assert load_scenario("paper_three_drones").name == "paper_three_drones"


@pytest.mark.parametrize("name", SHIPPED)
@pytest.mark.parametrize("mode", ["python", "json"])
def test_dump_round_trips(name: str, mode: str) -> None:
    s = load_scenario(name)
    data = json.loads(s.model_dump_json()) if mode == "json" else s.model_dump()
    assert parse_scenario(data, source="dump") == s


def test_slot_key_must_be_an_id(tmp_path: Path) -> None:
    data = base_data()
    slot = {"x_m": 0, "y_m": 0, "alt_m": 0}
    data["formation"] = {"slots": {1: slot, 2: slot, "three": slot}}
    errors = errors_of(write(tmp_path, data))
    assert any(e.startswith("formation.slots.three.[key]: ") for e in errors), errors


@pytest.mark.parametrize("name", [*shipped_scenarios(), "generated grid"])
def test_written_scenario_is_safe_dump_byte_for_byte(name: str) -> None:
    """write_scenario's libyaml emitter writes what yaml.safe_dump (pure Python) wrote."""
    from scenarios.variants import scenario_yaml

    if name == "generated grid":
        data = base_data()
        data.pop("drones", None)
        data["formation"] = {"generate": {"shape": "grid", "count": 30, "spacing_m": 4.0,
                                          "start_jitter_m": 0.2}}
        data["topology"] = {"range_m": 4.5}
        scenario = parse_scenario(data, source=name)
    else:
        scenario = load_scenario(name)
    expected = yaml.safe_dump(scenario.model_dump(mode="json", exclude_none=True),
                              sort_keys=False)
    assert scenario_yaml(scenario) == expected
