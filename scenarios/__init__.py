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

import os as _os

# numpy's AVX-512 loops of exp, log, sin... differ from libm's, which numba's kernels call, in
# the last bit: on an AVX-512 host the engines' bit-for-bit agreement (batch = MAVLink, each
# compiled kernel = its numpy formula) needs numpy's other loops. It must be set before numpy
# loads, so every fsitl package imports this one first; a value the user set is kept.
_os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_SKX AVX512_ICL AVX512_SPR")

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
