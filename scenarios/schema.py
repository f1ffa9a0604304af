"""The scenario schema: pydantic v2 models of one scenario file, and its cross-field rules.

Interface: ``Scenario`` (the root model) with helpers ``drone_ids``, ``leader_id``,
``drone(i)``, ``neighbours(i)``, ``weight(i, j)``, ``desired_distance(i, j)``,
``desired_distances_m(ii, jj)`` (the same for arrays of pairs), ``formation_pairs()``,
``start_positions_m()``, ``start_heading_rad(i)``,
``obstacle_center_at(t_s)``; the parts ``Home``, ``Position``, ``Velocity``, ``Drone``, ``APF``,
``ObstacleField``, ``Topology``, ``Formation``, ``Obstacle``, ``Radio``, ``Waypoint``,
``Mission`` (route end), ``Vehicle`` (gain set).
Positions are local metres (x north, y east, alt up) about ``home``.

Every model forbids unknown keys and is strict (no "1" for 1, no true for 1.0), except that an
int is accepted where a float is expected. A cross-field rule that fails raises a
``PydanticCustomError`` of type ``RULE_ERROR_TYPE`` whose context carries ``issues``: pairs of
(path relative to the failing model, message), so the loader can report each at its field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import combinations
from typing import Annotated, Literal

import numpy as np
import numpy.typing as npt
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    Strict,
    StrictInt,
    model_validator,
)
from pydantic_core import PydanticCustomError

from scenarios.neighbourhood import neighbour_lists, pairs_within, row_distances

RULE_ERROR_TYPE = "scenario_rule"
DEFAULT_LEADER_WEIGHT = 2.0  # Table 1: a_ij a drone applies to the leader
DEFAULT_FOLLOWER_WEIGHT = 1.0  # Table 1: a_ij a drone applies to a follower

FloatArray = npt.NDArray[np.float64]

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
# = MAVLink sysid for the MAVLink engine, which refuses ids above MAVLINK_MAX_SYSID (one
# byte); the batch engine flies any id up to 2**24 - 1.
MAVLINK_MAX_SYSID = 255
DroneId = Annotated[StrictInt, Field(ge=1, le=2**24 - 1)]


def mavlink_limit_error(drone_ids: list[int]) -> str | None:
    """Why a fleet cannot fly over MAVLink (None: it can): one sysid byte per vehicle."""
    top = max(drone_ids)
    if len(drone_ids) <= MAVLINK_MAX_SYSID and top <= MAVLINK_MAX_SYSID:
        return None
    return (f"{len(drone_ids)} vehicles, ids up to {top}: a MAVLink sysid is one byte "
            f"(1-{MAVLINK_MAX_SYSID}), as for PX4 and ArduPilot, so the MAVLink engine flies "
            f"at most {MAVLINK_MAX_SYSID}; fly it with --engine batch")
# YAML gives lists; strict mode only takes real tuples, so relax the container, not the items.
Edge = Annotated[tuple[StrictInt, StrictInt], Strict(False)]
EdgeWeight = Annotated[tuple[StrictInt, StrictInt, float], Strict(False)]

Issue = tuple[str, str]


def _digit_key(value: object) -> object:
    """JSON object keys are strings: accept "3" for slot key 3 so a json dump loads back."""
    if isinstance(value, str) and value.isdecimal():
        return int(value)
    return value


SlotKey = Annotated[DroneId, BeforeValidator(_digit_key)]


def _raise_issues(issues: list[Issue]) -> None:
    if issues:
        detail = "; ".join(f"{path}: {msg}" if path else msg for path, msg in issues)
        raise PydanticCustomError(RULE_ERROR_TYPE, "{detail}", {"detail": detail, "issues": issues})


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class Home(_Model):
    """WGS84 origin of the local frame."""

    lat_deg: Annotated[float, Field(ge=-90, le=90)]
    lon_deg: Annotated[float, Field(ge=-180, le=180)]
    alt_m: float = 0.0


class Position(_Model):
    """Local metres: x north, y east, alt up."""

    x_m: float
    y_m: float
    alt_m: float

    def as_array(self) -> FloatArray:
        return np.array([self.x_m, self.y_m, self.alt_m], dtype=np.float64)


class Waypoint(Position):
    """A route point; ``speed_mps`` (optional) is the speed flown from this point on."""

    speed_mps: PositiveFloat | None = None


class Mission(_Model):
    """How the leader flies its route: what happens past the last waypoint.

    hold: keep the last leg's course (the article's behaviour); loop: fly back to the first
    waypoint and round again (racetracks, patterns); loiter: circle the last waypoint at
    ``loiter_radius_m`` (clockwise seen from above, as ArduPilot and PX4 do by default).
    """

    end: Literal["hold", "loop", "loiter"] = "hold"
    loiter_radius_m: PositiveFloat = 80.0


class Vehicle(_Model):
    """The simulated autopilot's inner-loop gain set (the article's Table 2 or the tuned set)
    and airframe (fsitl's default, Zagi-based, or the one fitted to ArduPlane SITL's plane)."""

    gains: Literal["table2", "tuned"] = "table2"
    airframe: Literal["default", "arduplane"] = "default"


class Velocity(_Model):
    north_mps: float = 0.0
    east_mps: float = 0.0
    up_mps: float = 0.0

    def as_array(self) -> FloatArray:
        """(north, east, up): the same axes as a local position."""
        return np.array([self.north_mps, self.east_mps, self.up_mps], dtype=np.float64)


class Drone(_Model):
    id: DroneId
    role: Literal["leader", "follower"]
    start: Position
    heading_deg: float | None = None  # None: the route's first leg direction
    weight: PositiveFloat | None = None  # a_ij this drone carries; None: leader 2, follower 1


class APF(_Model):
    """Table 1 pair field parameters plus the bounds the article left out."""

    r_min_m: PositiveFloat = 2.0
    r_max_m: PositiveFloat = 10.0
    desired_distance_m: PositiveFloat = 4.0
    b: PositiveFloat = 1.0
    c: PositiveFloat = 1.0
    k_ij: PositiveFloat | None = None  # None: from the balance condition at the desired distance
    max_separation_speed_mps: PositiveFloat = 5.0
    max_correction_mps: PositiveFloat = 6.0

    @model_validator(mode="after")
    def _ordered(self) -> APF:
        issues: list[Issue] = []
        if not self.r_min_m < self.desired_distance_m:
            issues.append(
                ("r_min_m", f"must be less than desired_distance_m ({self.desired_distance_m})")
            )
        if not self.desired_distance_m < self.r_max_m:
            issues.append(
                ("r_max_m", f"must be greater than desired_distance_m ({self.desired_distance_m})")
            )
        _raise_issues(issues)
        return self


class ObstacleField(_Model):
    """Obstacle repulsion; distances are measured to the obstacle's surface."""

    r_min_m: PositiveFloat = 1.0
    r_max_m: PositiveFloat = 30.0
    b: PositiveFloat = 5.0
    c: PositiveFloat = 3.0
    k_factor_max: NonNegativeFloat = 5.0  # bound on k(V_o)

    @model_validator(mode="after")
    def _ordered(self) -> ObstacleField:
        if not self.r_min_m < self.r_max_m:
            _raise_issues([("r_min_m", f"must be less than r_max_m ({self.r_max_m})")])
        return self


class Topology(_Model):
    edges: list[Edge] | None = None  # [i, j]: i hears j; None: complete digraph (or range_m)
    edge_weights: list[EdgeWeight] | None = None  # [i, j, a_ij] overriding the default
    # i hears j when their slots (without slots: their starts) are within range_m, found by
    # scenarios.neighbourhood's KD-tree; every follower also hears the leader unless
    # hear_leader is false.
    range_m: PositiveFloat | None = None
    hear_leader: bool = True

    @model_validator(mode="after")
    def _one_rule(self) -> Topology:
        if self.range_m is not None and self.edges is not None:
            _raise_issues([("range_m", "give either edges or range_m, not both")])
        return self


class Formation(_Model):
    slots: dict[SlotKey, Position] | None = None  # offsets; pair distance = |slot_i - slot_j|


class Obstacle(_Model):
    id: Annotated[str, Field(min_length=1)]
    center: Position  # at t = 0
    radius_m: PositiveFloat
    velocity: Velocity | None = None  # a moving intruder when given


class Radio(_Model):
    loss: Annotated[float, Field(ge=0, lt=1)] = 0.0
    latency_ms: NonNegativeFloat = 0.0
    neighbour_timeout_s: PositiveFloat = 1.0
    # A neighbour's state is propagated to the hearer's time by its age, at most this far
    # (beyond it the extrapolation would invent more than it knows).
    max_extrapolation_s: PositiveFloat = 1.0


class Scenario(_Model):
    name: Annotated[str, Field(min_length=1)]
    description: str = ""
    duration_s: PositiveFloat
    seed: StrictInt = 0
    home: Home
    cruise_speed_mps: PositiveFloat = 18.0
    drones: Annotated[list[Drone], Field(min_length=1)]
    route: Annotated[list[Waypoint], Field(min_length=2)]  # the leader's mission, in order
    mission: Mission = Mission()
    # slots: followers keep a slot in the leader's frame (turns, climbs); consensus: the
    # article's weighted-mean velocity, kept so its straight-line figures stay reproducible.
    guidance: Literal["slots", "consensus"] = "slots"
    vehicle: Vehicle = Vehicle()
    apf: APF = APF()
    obstacle_field: ObstacleField = ObstacleField()
    topology: Topology = Topology()
    formation: Formation = Formation()
    obstacles: list[Obstacle] = []
    radio: Radio = Radio()
    wind: Velocity = Velocity()
    # derived once, for large formations; keyed by the fields they come from, since
    # model_copy(update=...) carries private attributes over to the copy
    _by_id: tuple[object, dict[int, Drone]] | None = PrivateAttr(default=None)
    _range_hears: tuple[tuple[object, ...], dict[int, list[int]]] | None = PrivateAttr(default=None)
    _slot_rows: tuple[object, dict[int, int], FloatArray] | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _cross_field(self) -> Scenario:
        issues: list[Issue] = []
        ids = [d.id for d in self.drones]
        known = set(ids)
        seen: set[int] = set()
        for k, i in enumerate(ids):
            if i in seen:
                issues.append((f"drones.{k}.id", f"duplicate drone id {i}"))
            seen.add(i)
        leaders = [d.id for d in self.drones if d.role == "leader"]
        if len(leaders) != 1:
            found = ", ".join(map(str, leaders)) if leaders else "none"
            issues.append(("drones", f"exactly one drone must have role leader (found {found})"))
        first = self.route[0].as_array()
        if np.allclose(self.route[1].as_array()[:2], first[:2]):
            issues.append(("route.1", "the first leg must move horizontally (it sets headings)"))
        issues += self._topology_issues(known)
        issues += self._slot_issues(known)
        obstacle_ids: set[str] = set()
        for k, obstacle in enumerate(self.obstacles):
            if obstacle.id in obstacle_ids:
                issues.append((f"obstacles.{k}.id", f"duplicate obstacle id {obstacle.id!r}"))
            obstacle_ids.add(obstacle.id)
        _raise_issues(issues)
        return self

    def _topology_issues(self, known: set[int]) -> list[Issue]:
        issues: list[Issue] = []
        edges = self.topology.edges
        seen: set[tuple[int, int]] = set()
        for k, (i, j) in enumerate(edges or []):
            path = f"topology.edges.{k}"
            issues += [(path, f"unknown drone id {n}") for n in (i, j) if n not in known]
            if i == j:
                issues.append((path, f"self-edge {i} -> {j}: a drone cannot hear itself"))
            if (i, j) in seen:
                issues.append((path, f"duplicate edge [{i}, {j}]"))
            seen.add((i, j))
        weighted: set[tuple[int, int]] = set()
        for k, (i, j, a_ij) in enumerate(self.topology.edge_weights or []):
            path = f"topology.edge_weights.{k}"
            if i not in known or j not in known or i == j:
                issues.append((path, f"[{i}, {j}] is not a pair of distinct known drone ids"))
            elif edges is not None and (i, j) not in seen:
                issues.append((path, f"[{i}, {j}] is not an edge of topology.edges"))
            if (i, j) in weighted:
                issues.append((path, f"duplicate weight for [{i}, {j}]"))
            weighted.add((i, j))
            if not a_ij > 0:
                issues.append((f"{path}.2", f"weight must be positive, got {a_ij}"))
        return issues

    def _slot_issues(self, known: set[int]) -> list[Issue]:
        slots = self.formation.slots
        if slots is None:
            return []
        issues: list[Issue] = []
        missing = sorted(known - slots.keys())
        if missing:
            issues.append(("formation.slots", f"no slot for drone(s) {missing}"))
        issues += [
            (f"formation.slots.{i}", f"unknown drone id {i}") for i in sorted(slots.keys() - known)
        ]
        ids = sorted(slots.keys() & known)
        pts = np.array([slots[i].as_array() for i in ids]).reshape(-1, 3)
        for a, b in zip(*pairs_within(pts, self.apf.r_min_m * 1.000001), strict=True):
            i, j = ids[int(a)], ids[int(b)]
            d_m = float(np.linalg.norm(slots[i].as_array() - slots[j].as_array()))
            if d_m <= self.apf.r_min_m:
                issues.append(
                    (
                        f"formation.slots.{j}",
                        f"{d_m:.3f} m from slot {i}: pairs must be farther apart than "
                        f"apf.r_min_m ({self.apf.r_min_m})",
                    )
                )
        return issues

    # --- helpers -------------------------------------------------------------------------

    @property
    def drone_ids(self) -> list[int]:
        """Ids in file order (= the row order of every per-drone array)."""
        return [d.id for d in self.drones]

    @property
    def leader_id(self) -> int:
        return next(d.id for d in self.drones if d.role == "leader")

    def drone(self, i: int) -> Drone:
        if self._by_id is None or self._by_id[0] is not self.drones:
            self._by_id = (self.drones, {d.id: d for d in self.drones})
        try:
            return self._by_id[1][i]
        except KeyError:
            raise KeyError(f"no drone with id {i}") from None

    def neighbours(self, i: int) -> list[int]:
        """The drones i hears (N_i), sorted."""
        self.drone(i)
        if self.topology.range_m is not None:
            return list(self._range_topology()[i])
        if self.topology.edges is None:
            return sorted(j for j in self.drone_ids if j != i)
        return sorted({j for a, j in self.topology.edges if a == i})

    def range_points_m(self) -> FloatArray:
        """(n, 3) the points a range topology measures: slots if any, else starts."""
        slots = self.formation.slots
        if slots is None:
            return self.start_positions_m()
        return np.array([slots[i].as_array() for i in self.drone_ids]).reshape(-1, 3)

    def _range_topology(self) -> dict[int, list[int]]:
        key: tuple[object, ...] = (self.drones, self.formation, self.topology)
        cached = self._range_hears
        if cached is None or any(a is not b for a, b in zip(cached[0], key, strict=True)):
            assert self.topology.range_m is not None
            ids = np.array(self.drone_ids, dtype=np.int64)
            lists = neighbour_lists(self.range_points_m(), self.topology.range_m)
            leader = self.leader_id
            hears: dict[int, list[int]] = {}
            for k, i in enumerate(self.drone_ids):
                heard = ids[lists[k]].tolist()
                if self.topology.hear_leader and i != leader and leader not in heard:
                    heard.append(leader)
                hears[i] = sorted(heard)
            cached = self._range_hears = (key, hears)
        return cached[1]

    def carried_weight(self, j: int) -> float:
        """The a_ij every drone applies to j unless an edge weight overrides it."""
        d = self.drone(j)
        if d.weight is not None:
            return d.weight
        return DEFAULT_LEADER_WEIGHT if d.role == "leader" else DEFAULT_FOLLOWER_WEIGHT

    def weight(self, i: int, j: int) -> float:
        """a_ij: the weight drone i applies to its neighbour j."""
        for a, b, a_ij in self.topology.edge_weights or []:
            if (a, b) == (i, j):
                return a_ij
        self.drone(i)
        return self.carried_weight(j)

    def desired_distance(self, i: int, j: int) -> float:
        return float(self.desired_distances_m([i], [j])[0])

    def desired_distances_m(self, ii: Sequence[int], jj: Sequence[int]) -> FloatArray:
        """(P,) desired distances of the pairs (ii[p], jj[p]): apf.desired_distance_m without
        slots, else the distance of their slots (``neighbourhood.row_distances``: for one pair
        exactly ``np.linalg.norm`` of the slots' difference)."""
        slots = self.formation.slots
        if slots is None:
            return np.full(len(ii), self.apf.desired_distance_m, dtype=np.float64)
        if self._slot_rows is None or self._slot_rows[0] is not slots:
            self._slot_rows = (slots, {k: n for n, k in enumerate(slots)},
                               np.array([s.as_array() for s in slots.values()]).reshape(-1, 3))
        _, row, pts = self._slot_rows
        try:
            a = pts[[row[i] for i in ii]]
            b = pts[[row[j] for j in jj]]
        except KeyError as err:
            raise KeyError(f"no slot for drone {err.args[0]}") from None
        return row_distances(a, b)

    def formation_pairs(self) -> list[tuple[int, int, float]]:
        """Unordered pairs (i < j) held in formation, with their desired distance.

        All pairs without slots; with slots only pairs whose slot distance is within
        apf.r_max_m, since the pair field does not act beyond it.
        """
        ids = sorted(self.drone_ids)
        if self.formation.slots is None:
            return [(i, j, self.apf.desired_distance_m) for i, j in combinations(ids, 2)]
        slots = self.formation.slots
        pts = np.array([slots[i].as_array() for i in ids]).reshape(-1, 3)
        near_i, near_j = pairs_within(pts, self.apf.r_max_m * 1.000001)  # exact test below
        d = row_distances(pts[near_i], pts[near_j])  # = desired_distance of each pair
        keep = d <= self.apf.r_max_m
        sorted_ids = np.array(ids, dtype=np.int64)
        return list(zip(sorted_ids[near_i[keep]].tolist(), sorted_ids[near_j[keep]].tolist(),
                        d[keep].tolist(), strict=True))

    def start_positions_m(self) -> FloatArray:
        """(n, 3) local start positions in ``drone_ids`` order."""
        return np.array([d.start.as_array() for d in self.drones], dtype=np.float64).reshape(-1, 3)

    def route_heading_rad(self) -> float:
        """Direction of the first route leg, clockwise from north."""
        leg = self.route[1].as_array() - self.route[0].as_array()
        return math.atan2(float(leg[1]), float(leg[0]))

    def start_heading_rad(self, i: int) -> float:
        heading_deg = self.drone(i).heading_deg
        if heading_deg is None:
            return self.route_heading_rad()
        return math.radians(heading_deg)

    def obstacle_center_at(self, t_s: float) -> FloatArray:
        """(n_obstacles, 3) local centres at time t_s (moving ones fly straight, constant speed)."""
        if not self.obstacles:
            return np.zeros((0, 3), dtype=np.float64)
        centers = np.array([o.center.as_array() for o in self.obstacles], dtype=np.float64)
        velocities = np.array(
            [o.velocity.as_array() if o.velocity else np.zeros(3) for o in self.obstacles],
            dtype=np.float64,
        )
        result: FloatArray = centers + velocities * t_s
        return result

    def obstacle_radii_m(self) -> FloatArray:
        return np.array([o.radius_m for o in self.obstacles], dtype=np.float64)
