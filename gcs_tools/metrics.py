"""The one definition of every flight metric (docs/metrics.md), from a tlog and a scenario.

Interface:
- ``MetricContext.from_scenario(scenario, collision_radius_m)`` / ``MetricContext.default(...)``:
  what the metrics need to know about the intended flight (pairs, r_min, route, offsets,
  obstacles).
- ``FleetTrack`` / ``fleet_track(flight, ref_sysid)``: every vehicle's local position
  interpolated onto one common time grid.
- Array-level metric functions (``pair_distances``, ``convergence_time_s``, ``time_below_s``,
  ``count_events``, ``integrate``, ``control_effort``, ``propulsive_energy_j``,
  ``distance_to_track_m``, ``obstacle_clearance_m``).
- ``Report`` (exactly the report keys, in order) and ``compute_report(flight, ctx, method, seed)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from gcs_tools.tlog import FlightLog, HudSeries, ServoSeries
from scenarios.schema import Scenario

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
ThrustFn = Callable[[FloatArray, FloatArray], FloatArray]

CONVERGENCE_TOLERANCE = 0.10  # +-10 % of the desired distance
DEFAULT_R_MIN_M = 2.0
DEFAULT_DESIRED_M = 4.0


@dataclass(frozen=True)
class ObstacleSpec:
    id: str
    center_m: FloatArray  # local (x north, y east, alt up) at t = 0
    velocity_mps: FloatArray  # same axes
    radius_m: float


@dataclass(frozen=True)
class MetricContext:
    scenario_name: str
    leader_id: int | None
    pairs: tuple[tuple[int, int, float], ...]  # formation pairs (i < j, desired distance m)
    r_min_m: float
    collision_radius_m: float
    route_m: FloatArray | None  # (K, 3) local polyline of the leader's nominal track
    offsets_m: Mapping[int, FloatArray] = field(default_factory=dict)  # follower - leader
    obstacles: tuple[ObstacleSpec, ...] = ()

    @classmethod
    def from_scenario(cls, scenario: Scenario, collision_radius_m: float) -> MetricContext:
        leader = scenario.leader_id
        slots = scenario.formation.slots
        offsets: dict[int, FloatArray] = {}
        for d in scenario.drones:
            if d.id == leader:
                continue
            if slots is not None and d.id in slots and leader in slots:
                offsets[d.id] = slots[d.id].as_array() - slots[leader].as_array()
            else:
                offsets[d.id] = d.start.as_array() - scenario.drone(leader).start.as_array()
        obstacles = tuple(
            ObstacleSpec(
                id=o.id,
                center_m=o.center.as_array(),
                velocity_mps=o.velocity.as_array() if o.velocity else np.zeros(3),
                radius_m=float(o.radius_m),
            )
            for o in scenario.obstacles
        )
        return cls(
            scenario_name=scenario.name,
            leader_id=leader,
            pairs=tuple(scenario.formation_pairs()),
            r_min_m=float(scenario.apf.r_min_m),
            collision_radius_m=collision_radius_m,
            route_m=np.array([p.as_array() for p in scenario.route], dtype=np.float64),
            offsets_m=offsets,
            obstacles=obstacles,
        )

    @classmethod
    def default(
        cls,
        sysids: Sequence[int],
        collision_radius_m: float,
        r_min_m: float = DEFAULT_R_MIN_M,
        desired_m: float = DEFAULT_DESIRED_M,
    ) -> MetricContext:
        """No scenario: every pair wants ``desired_m``; no route, offsets or obstacles."""
        ids = sorted(sysids)
        pairs = tuple((a, b, desired_m) for k, a in enumerate(ids) for b in ids[k + 1 :])
        return cls(
            scenario_name="unknown",
            leader_id=ids[0] if ids else None,
            pairs=pairs,
            r_min_m=r_min_m,
            collision_radius_m=collision_radius_m,
            route_m=None,
        )

    def obstacle_centers_m(self, time_s: FloatArray) -> FloatArray:
        """(T, n_obstacles, 3): straight constant-speed motion, as the fdm flies intruders."""
        if not self.obstacles:
            return np.zeros((len(time_s), 0, 3))
        c = np.stack([o.center_m for o in self.obstacles])
        v = np.stack([o.velocity_mps for o in self.obstacles])
        out: FloatArray = c[None] + v[None] * time_s[:, None, None]
        return out

    def obstacle_radii_m(self) -> FloatArray:
        return np.array([o.radius_m for o in self.obstacles], dtype=np.float64)


@dataclass(frozen=True)
class FleetTrack:
    """All vehicles on one time grid: positions (T, N, 3) local metres, N in ``sysids`` order."""

    time_s: FloatArray
    sysids: tuple[int, ...]
    positions_m: FloatArray

    def index(self, sysid: int) -> int:
        return self.sysids.index(sysid)


def fleet_track(flight: FlightLog, ref_sysid: int | None = None) -> FleetTrack:
    """Grid = the GLOBAL_POSITION_INT times of ``ref_sysid`` (default: the lowest sysid)
    inside the interval every vehicle covers; others linearly interpolated onto it."""
    sysids = tuple(flight.sysids)
    if not sysids:
        return FleetTrack(np.zeros(0), (), np.zeros((0, 0, 3)))
    ref = ref_sysid if ref_sysid is not None and ref_sysid in flight.vehicles else sysids[0]
    t_ref = flight.vehicles[ref].position.time_s
    t_lo = max(float(flight.vehicles[s].position.time_s[0]) for s in sysids)
    t_hi = min(float(flight.vehicles[s].position.time_s[-1]) for s in sysids)
    t = t_ref[(t_ref >= t_lo) & (t_ref <= t_hi)]
    pos = np.empty((len(t), len(sysids), 3))
    # np.interp is 1-D; N x 3 calls over whole time series, not a per-sample loop.
    for n, s in enumerate(sysids):
        p = flight.vehicles[s].position
        for k, col in enumerate((p.x_m, p.y_m, p.alt_m)):
            pos[:, n, k] = np.interp(t, p.time_s, col)
    return FleetTrack(time_s=t, sysids=sysids, positions_m=pos)


# --- array-level definitions ------------------------------------------------------------


def pair_distances(positions_m: FloatArray, ii: npt.ArrayLike, jj: npt.ArrayLike) -> FloatArray:
    """(T, P) distances between columns ii[p] and jj[p] of positions (T, N, 3)."""
    i = np.asarray(ii, dtype=np.intp)
    j = np.asarray(jj, dtype=np.intp)
    d: FloatArray = np.linalg.norm(positions_m[:, i, :] - positions_m[:, j, :], axis=-1)
    return d


def all_pairs(n: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    i, j = np.triu_indices(n, k=1)
    return i.astype(np.intp), j.astype(np.intp)


def convergence_time_s(
    time_s: FloatArray,
    distances_m: FloatArray,
    desired_m: FloatArray,
    tolerance: float = CONVERGENCE_TOLERANCE,
) -> float | None:
    """Time (from the first sample) of the first sample from which every pair stays within
    +-tolerance of its desired distance through the last sample; None if the last sample is
    out of tolerance (or there is no data / no pair)."""
    if len(time_s) == 0 or distances_m.shape[1] == 0:
        return None
    ok = np.all(np.abs(distances_m - desired_m[None, :]) <= tolerance * desired_m[None, :], axis=1)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    k = 0 if len(bad) == 0 else int(bad[-1]) + 1
    return float(time_s[k] - time_s[0])


def time_below_s(time_s: FloatArray, below: BoolArray) -> float:
    """Total time a condition holds, sample-and-hold: interval [t_k, t_k+1) counts when it
    holds at t_k (resolution: the grid step)."""
    if len(time_s) < 2:
        return 0.0
    dt = np.diff(time_s)
    return float(np.sum(dt[below[:-1]]))


def count_events(below: BoolArray) -> int:
    """Distinct events in (T, P) booleans: per column, the number of maximal runs of True
    (a run already in progress at the first sample counts)."""
    if below.size == 0:
        return 0
    b = below.reshape(below.shape[0], -1)
    starts = b[0].sum() + np.sum(b[1:] & ~b[:-1])
    return int(starts)


def integrate(time_s: FloatArray, values: FloatArray) -> float:
    """Trapezoidal integral over the samples' own times."""
    if len(time_s) < 2:
        return 0.0
    return float(np.sum(0.5 * (values[1:] + values[:-1]) * np.diff(time_s)))


def control_effort(servo: ServoSeries) -> float:
    """Integral of ||u||^2 dt, u = (aileron, elevator, throttle) normalised."""
    u2 = servo.aileron**2 + servo.elevator**2 + servo.throttle**2
    return integrate(servo.time_s, u2)


def propulsive_energy_j(servo: ServoSeries, hud: HudSeries, thrust: ThrustFn) -> float:
    """Integral of thrust(throttle, airspeed) * airspeed dt on the SERVO_OUTPUT_RAW times,
    airspeed (VFR_HUD) linearly interpolated onto them."""
    if len(servo.time_s) < 2 or len(hud.time_s) == 0:
        return 0.0
    v = np.interp(servo.time_s, hud.time_s, hud.airspeed_mps)
    power_w = thrust(servo.throttle, v) * v
    return integrate(servo.time_s, power_w)


def distance_to_track_m(points_m: FloatArray, track_m: FloatArray) -> FloatArray:
    """(T,) 3-D distance of each point to a polyline (K, 3) whose last leg continues as a ray
    (after its last point the leader holds course)."""
    a = track_m[:-1]
    ab = track_m[1:] - a
    ab2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    s = np.sum((points_m[:, None, :] - a[None]) * ab[None], axis=-1) / ab2[None]
    upper = np.ones(len(a))
    upper[-1] = np.inf
    s = np.clip(s, 0.0, upper[None])
    closest = a[None] + s[..., None] * ab[None]
    d: FloatArray = np.min(np.linalg.norm(points_m[:, None, :] - closest, axis=-1), axis=1)
    return d


def obstacle_clearance_series_m(
    time_s: FloatArray, positions_m: FloatArray, ctx: MetricContext
) -> FloatArray:
    """(T, N) distance of each vehicle to the nearest obstacle surface (negative inside)."""
    centers = ctx.obstacle_centers_m(time_s)  # (T, O, 3)
    d = np.linalg.norm(positions_m[:, :, None, :] - centers[:, None, :, :], axis=-1)
    clearance: FloatArray = np.min(d - ctx.obstacle_radii_m()[None, None, :], axis=2)
    return clearance


def obstacle_clearance_m(
    time_s: FloatArray, positions_m: FloatArray, ctx: MetricContext
) -> float | None:
    if not ctx.obstacles or positions_m.size == 0:
        return None
    return float(np.min(obstacle_clearance_series_m(time_s, positions_m, ctx)))


# --- the report -------------------------------------------------------------------------


@dataclass(frozen=True)
class Report:
    """One flight's metrics; field order = the JSON key order (docs/metrics.md)."""

    scenario: str
    method: str
    seed: int
    duration_s: float
    convergence_time_s: float | None
    min_separation_m: float | None
    time_below_rmin_s: float
    collisions: int
    control_effort: dict[str, float]
    propulsive_energy_j: dict[str, float]
    leader_deviation_m: float | None
    follower_deviation_m: dict[str, float]
    obstacle_clearance_m: float | None
    messages_per_s_per_agent: dict[str, float]

    def to_json_dict(self) -> dict[str, Any]:
        return asdict(self)


def _default_thrust() -> ThrustFn:
    from fdm.airframe import DEFAULT_AIRFRAME, thrust_n

    def thrust(throttle: FloatArray, airspeed_mps: FloatArray) -> FloatArray:
        return thrust_n(throttle, airspeed_mps, DEFAULT_AIRFRAME)

    return thrust


def default_collision_radius_m() -> float:
    from fdm.airframe import DEFAULT_AIRFRAME

    return float(DEFAULT_AIRFRAME.collision_radius_m)


def compute_report(
    flight: FlightLog,
    ctx: MetricContext,
    method: str = "unknown",
    seed: int = 0,
    thrust: ThrustFn | None = None,
) -> Report:
    thrust_fn = thrust if thrust is not None else _default_thrust()
    track = fleet_track(flight, ctx.leader_id)
    t, pos = track.time_s, track.positions_m
    n = len(track.sysids)
    duration = float(t[-1] - t[0]) if len(t) else 0.0

    ai, aj = all_pairs(n)
    d_all = pair_distances(pos, ai, aj)
    min_sep = float(d_all.min()) if d_all.size else None
    below_rmin = (
        np.any(d_all < ctx.r_min_m, axis=1) if d_all.size else np.zeros(len(t), dtype=bool)
    )
    collisions = count_events(d_all < 2.0 * ctx.collision_radius_m)

    known = [p for p in ctx.pairs if p[0] in track.sysids and p[1] in track.sysids]
    fi = [track.index(p[0]) for p in known]
    fj = [track.index(p[1]) for p in known]
    desired = np.array([p[2] for p in known], dtype=np.float64)
    conv = convergence_time_s(t, pair_distances(pos, fi, fj), desired)

    leader_dev: float | None = None
    follower_dev: dict[str, float] = {}
    if ctx.route_m is not None and len(t) and ctx.leader_id in track.sysids:
        leader_dev = float(np.mean(distance_to_track_m(pos[:, track.index(ctx.leader_id)],
                                                       ctx.route_m)))
        for s, off in sorted(ctx.offsets_m.items()):
            if s in track.sysids:
                dev = distance_to_track_m(pos[:, track.index(s)] - off[None], ctx.route_m)
                follower_dev[str(s)] = float(np.mean(dev))

    effort = {str(s): control_effort(v.servo) for s, v in flight.vehicles.items()}
    energy = {
        str(s): propulsive_energy_j(v.servo, v.hud, thrust_fn) for s, v in flight.vehicles.items()
    }
    rates = {
        str(s): (v.messages / (v.last_time_s - v.first_time_s))
        if v.last_time_s > v.first_time_s
        else 0.0
        for s, v in flight.vehicles.items()
    }
    return Report(
        scenario=ctx.scenario_name,
        method=method,
        seed=seed,
        duration_s=duration,
        convergence_time_s=conv,
        min_separation_m=min_sep,
        time_below_rmin_s=time_below_s(t, below_rmin),
        collisions=collisions,
        control_effort=effort,
        propulsive_energy_j=energy,
        leader_deviation_m=leader_dev,
        follower_deviation_m=follower_dev,
        obstacle_clearance_m=obstacle_clearance_m(t, pos, ctx),
        messages_per_s_per_agent=rates,
    )


def context_for(scenario: Scenario | None, flight: FlightLog) -> MetricContext:
    """The scenario's context, or the no-scenario defaults over the vehicles in the log."""
    radius = default_collision_radius_m()
    if scenario is None:
        return MetricContext.default(flight.sysids, radius)
    return MetricContext.from_scenario(scenario, radius)
