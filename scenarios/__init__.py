"""scenarios: the vocabulary every fsitl process shares; imports nothing from fdm/agent/gcs_tools.

Interface:
- ``load_scenario(path_or_name) -> Scenario``: a YAML file path, or the name of a shipped
  scenario (``shipped_scenarios()``; ``DEFAULT_SCENARIO`` is the article's three drones).
  Raises ``ScenarioError`` whose ``.errors`` lists every problem as "field.path: message".
- ``Scenario`` (schema.py): the validated pydantic model, frozen; derive variants with
  ``scenario.model_copy(update={...})``. Helpers: ``drone_ids``, ``leader_id``, ``drone(i)``,
  ``neighbours(i)``, ``weight(i, j)``, ``desired_distance(i, j)``, ``formation_pairs()``,
  ``start_positions_m()``, ``start_heading_rad(i)``, ``obstacle_center_at(t_s)``,
  ``obstacle_radii_m()``.
- ``frames``: local (x north, y east, alt up) <-> NED <-> WGS84 conversions, vectorized.
- ``links``: ports, clock, modes and parameter names both ends of a MAVLink link agree on.
"""

from scenarios.loader import (
    DEFAULT_SCENARIO,
    ScenarioError,
    load_scenario,
    parse_scenario,
    shipped_scenarios,
)
from scenarios.schema import Scenario

__all__ = [
    "DEFAULT_SCENARIO",
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "parse_scenario",
    "shipped_scenarios",
]
