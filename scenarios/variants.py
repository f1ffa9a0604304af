"""Rewritten scenarios: the one place a scenario is changed after it is loaded.

Interface
---------
- ``effective_scenario(scenario, seed=, loss=, latency_ms=, duration_s=, gains=, guidance=)``:
  command-line overrides applied, validated like a file.
- ``scenario_for_rule(scenario, rule)``: the topology replaced by what ``rule`` hears (any
  object with ``name`` and ``neighbours(scenario, i)``, such as an ``agent.methods`` method), so
  the fdm's radio relays exactly that; the scenario itself when nothing changes.
- ``perturbed(scenario, seed, sigma_m, min_separation_m)``: seeded Gaussian start offsets,
  redrawn while a pair would start closer than ``min_separation_m``; ``all_apart(points,
  floor_m, pairs)`` is its check (all pairs below 200 points, a KD-tree above).
- ``write_scenario(scenario, path)``: the YAML a child process loads (``scenario_yaml``),
  written atomically.

Every variant goes back through ``parse_scenario``, so a rewrite is checked like a file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import yaml

from scenarios.loader import parse_scenario
from scenarios.schema import Scenario

_ALL_PAIRS_MAX_N = 200  # above, the closest pairs come from a KD-tree: no N x N matrix


class NeighbourRule(Protocol):
    """Who a drone hears under some method."""

    @property
    def name(self) -> str: ...

    def neighbours(self, scenario: Scenario, i: int) -> list[int]: ...


def effective_scenario(scenario: Scenario, *, seed: int | None = None,
                       loss: float | None = None, latency_ms: float | None = None,
                       duration_s: float | None = None, gains: str | None = None,
                       guidance: str | None = None) -> Scenario:
    """The scenario with command-line overrides applied (validated like a file)."""
    data = scenario.model_dump(mode="json", exclude_none=True)
    if seed is not None:
        data["seed"] = seed
    if duration_s is not None:
        data["duration_s"] = duration_s
    if gains is not None:
        data.setdefault("vehicle", {})["gains"] = gains
    if guidance is not None:
        data["guidance"] = guidance
    radio = data.setdefault("radio", {})
    if loss is not None:
        radio["loss"] = loss
    if latency_ms is not None:
        radio["latency_ms"] = latency_ms
    return parse_scenario(data, source="command line")


def scenario_for_rule(scenario: Scenario, rule: NeighbourRule) -> Scenario:
    """The scenario whose topology is what ``rule`` hears (e.g. `traditional`: every drone
    hears every drone, a complete graph)."""
    hears = {i: rule.neighbours(scenario, i) for i in scenario.drone_ids}
    if all(hears[i] == scenario.neighbours(i) for i in scenario.drone_ids):
        return scenario
    data = scenario.model_dump(mode="json", exclude_none=True)
    topo = data.setdefault("topology", {})
    topo["edges"] = [[i, j] for i, js in hears.items() for j in js]
    # the edges say everything the rule hears: a range rule (and its hear_leader) would
    # contradict them, and the schema takes one or the other
    topo.pop("range_m", None)
    topo.pop("hear_leader", None)
    edges = {(i, j) for i, js in hears.items() for j in js}
    if "edge_weights" in topo:
        topo["edge_weights"] = [w for w in topo["edge_weights"] if (w[0], w[1]) in edges]
    return parse_scenario(data, source=f"topology of method {rule.name}")


def all_apart(points: np.ndarray, floor_m: float,
               iu: tuple[np.ndarray, np.ndarray] | None) -> bool:
    """No pair closer than floor_m (the same distances either way: numpy's norm)."""
    if iu is not None:
        gaps = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)[iu]
        return bool(gaps.size == 0 or gaps.min() >= floor_m)
    from scenarios.neighbourhood import pairs_within

    ii, jj = pairs_within(points, floor_m)
    return not bool(np.any(np.linalg.norm(points[ii] - points[jj], axis=1) < floor_m))


def perturbed(scenario: Scenario, seed: int, sigma_m: float, min_separation_m: float,
              max_draws: int = 1000) -> Scenario:
    """The scenario with each drone's start moved by N(0, sigma^2) per axis (seeded), and its
    seed (radio loss) set to ``seed``.

    A draw that puts two drones closer than ``min_separation_m`` is redrawn from the same
    generator: a run that starts in a collision would charge the method with the
    perturbation's collision.
    """
    rng = np.random.default_rng(seed)
    starts = scenario.start_positions_m()
    moved = starts
    if sigma_m > 0:
        iu = np.triu_indices(len(starts), 1) if len(starts) <= _ALL_PAIRS_MAX_N else None
        for _ in range(max_draws):
            moved = starts + rng.normal(0.0, sigma_m, starts.shape)
            if all_apart(moved, min_separation_m, iu):
                break
        else:
            raise ValueError(f"no start perturbation with sigma {sigma_m:g} m keeps every pair "
                             f">= {min_separation_m:g} m apart in {max_draws} draws "
                             f"(seed {seed})")
    data = scenario.model_dump(mode="json", exclude_none=True)
    by_id = dict(zip(scenario.drone_ids, moved.tolist(), strict=True))
    for drone in data["drones"]:
        x, y, alt = by_id[drone["id"]]
        drone["start"].update(x_m=x, y_m=y, alt_m=alt)
    data["seed"] = seed
    return parse_scenario(data, source=f"perturbation seed {seed}")


# libyaml's emitter where PyYAML has it (the loader's parser, the other way): a 10,000-drone
# scenario is written in ~2 s instead of ~30 s, the same bytes as safe_dump's pure-Python
# emitter (the same representer; tests/scenarios/test_loader.py checks every shipped file)
SAFE_DUMPER: type[yaml.SafeDumper] = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def scenario_yaml(scenario: Scenario) -> str:
    """The scenario as write_scenario writes it."""
    text: str = yaml.dump(scenario.model_dump(mode="json", exclude_none=True),
                          Dumper=SAFE_DUMPER, sort_keys=False)
    return text


def write_scenario(scenario: Scenario, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(scenario_yaml(scenario))
    tmp.replace(path)
