"""The agent unit tests' scenario: leader 1 and followers 2, 3 on a northbound route at 100 m.

One definition so that slot, guidance and method tests agree on the geometry they test.
"""

from __future__ import annotations

from typing import Any

from scenarios import Scenario

# 1 hears only 2; 2 and 3 hear the leader and each other.
EDGES = [[1, 2], [2, 1], [2, 3], [3, 1], [3, 2]]


def unit_scenario(starts: dict[int, tuple[float, float, float]] | None = None,
                  **overrides: Any) -> Scenario:
    """``starts``: id -> (x_m, y_m, alt_m); default all at the origin, 100 + 5 i m up.
    ``overrides`` replace top-level scenario keys."""
    if starts is None:
        starts = {i: (0.0, 0.0, 100.0 + 5.0 * i) for i in (1, 2, 3)}
    data: dict[str, Any] = {
        "name": "unit",
        "duration_s": 10.0,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0},
        "drones": [
            {"id": i, "role": "leader" if i == 1 else "follower",
             "start": {"x_m": x, "y_m": y, "alt_m": alt}}
            for i, (x, y, alt) in starts.items()
        ],
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 100.0},
                  {"x_m": 1000.0, "y_m": 0.0, "alt_m": 100.0}],
    }
    data.update(overrides)
    return Scenario.model_validate(data)
