"""The one definition of every flight metric (docs/metrics.md), from a tlog and a scenario.

Interface:
- ``MetricContext.from_scenario(scenario, collision_radius_m)`` / ``MetricContext.default(...)``:
  what the metrics need to know about the intended flight (pairs, r_min, route, offsets,
  obstacles).
- ``FleetTrack`` / ``fleet_track(flight, ref_sysid)``: every vehicle's local position
  interpolated onto one common time grid.
- Array-level metric functions (``pair_distances``, ``in_formation``, ``convergence_time_s``,
  ``time_below_s``, ``count_events``, ``integrate``, ``control_effort``,
  ``propulsive_energy_j``, ``distance_to_track_m``, ``obstacle_clearance_m``,
  ``after_start_window``, ``formation_error_m``, ``followers_deviation_m``).
- Manoeuvres of the leader from its recorded track: ``leader_motion``, ``manoeuvre_intervals``,
  ``detect_manoeuvres(track, leader_id)``, ``Manoeuvre``, ``manoeuvres_of``.
- ``FlightArrays`` / ``flight_arrays(flight, ctx)`` / ``flight_arrays_of_track(track, ctx)``:
  the track, the formation pairs' distances and the separation, computed once for the
  report and the plots.
- ``Report`` (exactly the report keys, in order) and ``compute_report(flight, ctx, method, seed,
  arrays=None)`` (``arrays``: a ``flight_arrays`` already computed).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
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
# The formation targets are stated "after the first 10 s": the start transient
# (drones spreading from their start positions) is not formation keeping.
AFTER_START_S = 10.0

# Manoeuvre detection on the leader's recorded track (docs/metrics.md, "Manoeuvres").
MANOEUVRE_TURN_RATE_DEG_S = 2.0  # |d course / dt| above this is a turn
MANOEUVRE_CLIMB_RATE_MPS = 1.0  # |v_up| above this is a climb or descent
MANOEUVRE_SMOOTHING_S = 1.0  # centred difference window of each derivative
MANOEUVRE_MERGE_GAP_S = 3.0  # intervals closer than this are one manoeuvre
MANOEUVRE_MIN_DURATION_S = 2.0  # shorter intervals are gusts / noise, not manoeuvres
MIN_COURSE_SPEED_MPS = 1.0  # below this ground speed the course is noise: no turn rate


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
    r_max_m: float | None = None  # apf.r_max_m: the pair field's outer edge; None: unknown
    gains: str | None = None  # vehicle.gains flown (table2 | tuned); None: unknown
    guidance: str | None = None  # slots | consensus; None: unknown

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
            r_max_m=float(scenario.apf.r_max_m),
            gains=scenario.vehicle.gains,
            guidance=scenario.guidance,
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
        index: dict[int, int] | None = self.__dict__.get("_index")
        if index is None:  # built once: a 10,000-drone report asks for every pair's indices
            index = {s: k for k, s in enumerate(self.sysids)}
            object.__setattr__(self, "_index", index)
        return index[sysid]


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
    on_grid = np.flatnonzero((t_ref >= t_lo) & (t_ref <= t_hi))
    # np.interp is 1-D; N x 3 calls over whole time series, not a per-sample loop. A vehicle
    # sampled at the grid's own times (a flight.npz: one clock for the fleet) is copied:
    # np.interp returns a sample itself at its own time.
    for n, s in enumerate(sysids):
        p = flight.vehicles[s].position
        same = p.time_s is t_ref or (len(p.time_s) == len(t_ref)
                                     and np.array_equal(p.time_s, t_ref))
        for k, col in enumerate((p.x_m, p.y_m, p.alt_m)):
            pos[:, n, k] = col[on_grid] if same else np.interp(t, p.time_s, col)
    return FleetTrack(time_s=t, sysids=sysids, positions_m=pos)


# --- array-level definitions ------------------------------------------------------------


def formation_pair_indices(track: FleetTrack, ctx: MetricContext) -> tuple[
        npt.NDArray[np.intp], npt.NDArray[np.intp], FloatArray]:
    """The formation pairs both of whose drones are in the track: their column indices
    (i, j) and desired distances."""
    if not ctx.pairs or not track.sysids:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp), np.zeros(0)
    # as columns: a 10,000-drone formation has ~100,000 pairs
    ids = np.array([(p[0], p[1]) for p in ctx.pairs], dtype=np.int64)
    desired = np.array([p[2] for p in ctx.pairs], dtype=np.float64)
    sysids = np.array(track.sysids, dtype=np.int64)
    order = np.argsort(sysids, kind="stable")
    at = np.minimum(np.searchsorted(sysids[order], ids), len(sysids) - 1)
    present = (sysids[order][at] == ids).all(axis=1)
    col = order[at].astype(np.intp)
    return col[present, 0], col[present, 1], desired[present]


def pair_distances(positions_m: FloatArray, ii: npt.ArrayLike, jj: npt.ArrayLike,
                   chunk_elements: int = 1 << 21) -> FloatArray:
    """(T, P) distances between columns ii[p] and jj[p] of positions (T, N, 3), C order.

    Each is sqrt((dx * dx + dy * dy) + dz * dz), which is what np.linalg.norm(axis=-1)
    adds for three components, bit for bit. Computed per drone-major block of pairs
    (positions as (N, 3, T): each pair's series one contiguous gather), so memory stays
    ~``chunk_elements`` floats per temporary however long the flight."""
    i = np.asarray(ii, dtype=np.intp)
    j = np.asarray(jj, dtype=np.intp)
    t_n = positions_m.shape[0]
    out = np.empty((len(i), t_n))
    by_drone = np.ascontiguousarray(positions_m.transpose(1, 2, 0))  # (N, 3, T)
    per = max(1, chunk_elements // max(3 * t_n, 1))
    for a in range(0, len(i), per):
        diff = by_drone[i[a:a + per]] - by_drone[j[a:a + per]]  # (P', 3, T)
        sq = diff[:, 0] * diff[:, 0]
        sq += diff[:, 1] * diff[:, 1]
        sq += diff[:, 2] * diff[:, 2]
        np.sqrt(sq, out=out[a:a + per])
    d: FloatArray = np.ascontiguousarray(out.T)
    return d


def all_pairs(n: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    i, j = np.triu_indices(n, k=1)
    return i.astype(np.intp), j.astype(np.intp)


# Up to this many vehicles every pair's distance series is computed (T x N(N-1)/2); above,
# a KD-tree per sample finds the close pairs and each drone's nearest (scenarios.neighbourhood).
BRUTE_FORCE_MAX_N = 200


@dataclass(frozen=True)
class Separation:
    """Closest approach per sample and the events below r_min / the collision distance."""

    min_m: FloatArray  # (T,) the closest pair at each sample (inf with fewer than 2 drones)
    below_rmin: BoolArray  # (T,) some pair closer than r_min
    collisions: int  # count_events of pairs closer than the collision distance


def separation(positions_m: FloatArray, r_min_m: float, collision_m: float,
               brute_force_max_n: int = BRUTE_FORCE_MAX_N,
               closest_bound_m: FloatArray | None = None) -> Separation:
    """Every pair's separation in O(N) memory per sample above ``brute_force_max_n``: pairs
    ever within max(r_min, collision) come from a KD-tree per sample and get their full
    series; the per-sample minimum is over each drone's nearest neighbour. Distances are
    computed by ``pair_distances`` either way, so both paths give the same numbers.

    ``closest_bound_m`` (T,), optional: some pair's distance at each sample (e.g. the
    closest formation pair's, from ``pair_distances``), so the closest pair is within it.
    One query of the pairs within max(bound, cutoff) then gives both the close pairs and
    the minimum (the bound's own pair included), instead of a nearest-neighbour query of
    every drone: the same numbers, a third of the tree work."""
    t_n, n = positions_m.shape[0], positions_m.shape[1]
    if n < 2:
        return Separation(np.full(t_n, np.inf), np.zeros(t_n, dtype=bool), 0)
    if n <= brute_force_max_n:
        d_all = pair_distances(positions_m, *all_pairs(n))
        return Separation(d_all.min(axis=1), np.any(d_all < r_min_m, axis=1),
                          count_events(d_all < collision_m))
    from scipy.spatial import cKDTree

    cutoff = max(r_min_m, collision_m)
    widen = 1.0 + 1e-9  # the tree's distance may round a pair at the radius either way
    close: list[npt.NDArray[np.intp]] = []
    min_m = np.empty(t_n)
    ii = np.arange(n)
    for k in range(t_n):  # a loop over samples, each a tree over the fleet
        # (the tree's balance changes its speed, never a query's answer)
        tree = cKDTree(positions_m[k], balanced_tree=False, compact_nodes=False)
        bound = np.inf if closest_bound_m is None else float(closest_bound_m[k])
        if np.isfinite(bound):
            near = tree.query_pairs(max(bound, cutoff) * widen, output_type="ndarray")
            near = near.astype(np.intp).reshape(-1, 2)
            d = pair_distances(positions_m[k:k + 1], near[:, 0], near[:, 1])[0]
            min_m[k] = min(bound, float(d.min())) if len(d) else bound
            close.append(near[d <= cutoff * widen])
            continue
        close.append(tree.query_pairs(cutoff * widen, output_type="ndarray").astype(np.intp)
                     .reshape(-1, 2))
        _, nearest = tree.query(positions_m[k], k=2)
        jj = np.where(nearest[:, 0] == ii, nearest[:, 1], nearest[:, 0])
        min_m[k] = pair_distances(positions_m[k:k + 1], ii, jj).min()
    pairs = np.concatenate(close) if close else np.zeros((0, 2), dtype=np.intp)
    if len(pairs) == 0:
        return Separation(min_m, np.zeros(t_n, dtype=bool), 0)
    pairs = np.unique(np.sort(pairs, axis=1), axis=0)  # each pair once, i < j
    d_close = pair_distances(positions_m, pairs[:, 0], pairs[:, 1])
    return Separation(min_m, np.any(d_close < r_min_m, axis=1),
                      count_events(d_close < collision_m))


@dataclass(frozen=True)
class FlightArrays:
    """What the report and the plots both derive from a flight, computed once
    (``flight_arrays``) and handed to ``compute_report`` and ``plot.write_plots``."""

    track: FleetTrack
    pair_i: npt.NDArray[np.intp]  # the formation pairs' columns in the track
    pair_j: npt.NDArray[np.intp]
    desired_m: FloatArray  # (P,)
    formation_m: FloatArray  # (T, P) the formation pairs' distances
    separation: Separation


def flight_arrays(flight: FlightLog, ctx: MetricContext) -> FlightArrays:
    return flight_arrays_of_track(fleet_track(flight, ctx.leader_id), ctx)


def flight_arrays_of_track(track: FleetTrack, ctx: MetricContext) -> FlightArrays:
    fi, fj, desired = formation_pair_indices(track, ctx)
    d_form = pair_distances(track.positions_m, fi, fj)
    # the closest formation pair bounds the closest pair of all (separation's fast query)
    bound = d_form.min(axis=1) if d_form.shape[1] else None
    sep = separation(track.positions_m, ctx.r_min_m, 2.0 * ctx.collision_radius_m,
                     closest_bound_m=bound)
    return FlightArrays(track, fi, fj, desired, d_form, sep)


def in_formation(
    distances_m: FloatArray, desired_m: FloatArray, tolerance: float = CONVERGENCE_TOLERANCE
) -> BoolArray:
    """(T,) every pair (column) within +-tolerance of its desired distance: the one "in
    formation" test of convergence, time out of formation and recovery."""
    ok: BoolArray = np.all(
        np.abs(distances_m - desired_m[None, :]) <= tolerance * desired_m[None, :], axis=1
    )
    return ok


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
    ok = in_formation(distances_m, desired_m, tolerance)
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


def followers_deviation_m(positions_m: FloatArray, columns: Sequence[int], offsets_m: FloatArray,
                          track_m: FloatArray, chunk_points: int = 200_000) -> FloatArray:
    """(F,) each follower's mean distance_to_track_m of its position minus its offset: the
    followers' points in chunks of whole followers (memory bounded by ``chunk_points``),
    each mean over that follower's own contiguous (T,) row, as one call per follower
    would add it (the same elements, the same pairwise sum)."""
    t_n = positions_m.shape[0]
    out = np.empty(len(columns))
    per = max(1, chunk_points // max(t_n, 1))
    cols = np.asarray(columns, dtype=np.intp)
    for a in range(0, len(cols), per):
        pts = positions_m[:, cols[a:a + per]] - offsets_m[None, a:a + per]  # (T, F', 3)
        pts = np.ascontiguousarray(pts.transpose(1, 0, 2)).reshape(-1, 3)  # follower-major
        dev = distance_to_track_m(pts, track_m).reshape(-1, t_n)
        out[a:a + per] = np.mean(dev, axis=1)
    return out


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


def after_start_window(time_s: FloatArray, after_s: float = AFTER_START_S) -> BoolArray:
    """(T,) the grid samples at least ``after_s`` after the first one."""
    w: BoolArray = (time_s - time_s[0]) >= after_s if len(time_s) else np.zeros(0, dtype=bool)
    return w


@dataclass(frozen=True)
class FormationError:
    rms_m: float
    max_m: float


def formation_error_m(distances_m: FloatArray, desired_m: FloatArray) -> FormationError | None:
    """RMS and max of |d - desired| over every (sample, pair) element of (T, P) distances,
    each sample weighted equally (the grid is the leader's fixed-rate position stream);
    None without samples or pairs."""
    if distances_m.size == 0:
        return None
    err = np.abs(distances_m - desired_m[None, :])
    return FormationError(rms_m=float(np.sqrt(np.mean(err**2))), max_m=float(np.max(err)))


# --- manoeuvres of the leader -----------------------------------------------------------


def centred_rate(time_s: FloatArray, values: FloatArray, window_s: float) -> FloatArray:
    """d values / dt as (v(t + w/2) - v(t - w/2)) / w, both ends clipped to the series.

    This is the mean of the derivative over the window: one step both differentiates and
    smooths, so centimetre position quantization does not read as manoeuvring. ``values``
    is (T,) or (T, K) (np.interp is 1-D: one call per column, not per sample)."""
    if len(time_s) < 2:
        return np.zeros_like(values)
    lo = np.maximum(time_s - 0.5 * window_s, time_s[0])
    hi = np.minimum(time_s + 0.5 * window_s, time_s[-1])
    span = np.maximum(hi - lo, 1e-9)
    cols = values.reshape(len(time_s), -1)
    out = np.empty_like(cols)
    for k in range(cols.shape[1]):
        c = cols[:, k]
        out[:, k] = (np.interp(hi, time_s, c) - np.interp(lo, time_s, c)) / span
    rate: FloatArray = out.reshape(values.shape)
    return rate


@dataclass(frozen=True)
class LeaderMotion:
    """The leader's course and rates on the grid, from its positions only."""

    time_s: FloatArray
    course_rad: FloatArray  # atan2(v_east, v_north) of the smoothed velocity, unwrapped
    turn_rate_rad_s: FloatArray  # 0 where the ground speed is below MIN_COURSE_SPEED_MPS
    climb_rate_mps: FloatArray
    alt_m: FloatArray


def leader_motion(time_s: FloatArray, positions_m: FloatArray,
                  window_s: float = MANOEUVRE_SMOOTHING_S) -> LeaderMotion:
    """Course, turn rate and climb rate of one vehicle from its (T, 3) grid positions.

    Velocity is differenced from positions rather than read from GLOBAL_POSITION_INT's
    vx/vy/vz: the positions are what every other metric uses, on the same grid, and a sender
    may leave the optional velocity fields at zero."""
    vel = centred_rate(time_s, positions_m, window_s)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    course = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    turn = centred_rate(time_s, course, window_s)
    turn = np.where(speed >= MIN_COURSE_SPEED_MPS, turn, 0.0)
    return LeaderMotion(time_s=time_s, course_rad=course, turn_rate_rad_s=turn,
                        climb_rate_mps=vel[:, 2], alt_m=positions_m[:, 2].copy())


def manoeuvre_intervals(time_s: FloatArray, active: BoolArray,
                        merge_gap_s: float = MANOEUVRE_MERGE_GAP_S,
                        min_duration_s: float = MANOEUVRE_MIN_DURATION_S,
                        ) -> npt.NDArray[np.intp]:
    """(M, 2) first and last sample index of each manoeuvre: maximal runs of ``active``,
    runs whose gap (next first time - last time) is below ``merge_gap_s`` merged, then runs
    whose last - first time is below ``min_duration_s`` dropped."""
    if len(time_s) == 0 or not np.any(active):
        return np.zeros((0, 2), dtype=np.intp)
    edges = np.diff(np.concatenate([[0], active.astype(np.int8), [0]]))
    first = np.flatnonzero(edges == 1)
    last = np.flatnonzero(edges == -1) - 1
    gap = time_s[first[1:]] - time_s[last[:-1]]
    keep = np.concatenate([[True], gap >= merge_gap_s])  # a run that starts a new manoeuvre
    starts = first[keep]
    ends = last[np.concatenate([keep[1:], [True]])]
    long_enough = time_s[ends] - time_s[starts] >= min_duration_s
    out: npt.NDArray[np.intp] = np.column_stack([starts, ends])[long_enough].astype(np.intp)
    return out


@dataclass(frozen=True)
class Manoeuvre:
    """One leader manoeuvre; times are simulation time (the plots' time axis)."""

    start_s: float
    end_s: float
    kind: str  # "turn", "climb" (or descent) or "turn+climb"
    # course / altitude from MANOEUVRE_SMOOTHING_S before start_s to as long after end_s;
    # heading + = clockwise (a right turn), course = atan2(v_east, v_north), unwrapped
    heading_change_deg: float
    altitude_change_m: float
    recovery_s: float | None
    max_formation_error_m: float | None  # during [start_s, end_s], formation pairs
    min_separation_m: float | None  # during [start_s, end_s], all pairs


def detect_manoeuvres(track: FleetTrack, leader_id: int | None
                      ) -> tuple[LeaderMotion | None, npt.NDArray[np.intp]]:
    """The leader's motion and its manoeuvre intervals (sample indices on the track's grid):
    samples where |turn rate| > MANOEUVRE_TURN_RATE_DEG_S or |climb rate| >
    MANOEUVRE_CLIMB_RATE_MPS, merged and filtered by ``manoeuvre_intervals``. From the
    recorded track, not the scenario's route: the mission may come from a ground station."""
    if leader_id is None or leader_id not in track.sysids or len(track.time_s) < 2:
        return None, np.zeros((0, 2), dtype=np.intp)
    motion = leader_motion(track.time_s, track.positions_m[:, track.index(leader_id)])
    return motion, manoeuvre_intervals(track.time_s, _active(motion))


def _active(motion: LeaderMotion) -> BoolArray:
    return _turning(motion) | _climbing(motion)


def _turning(motion: LeaderMotion) -> BoolArray:
    turning: BoolArray = np.abs(motion.turn_rate_rad_s) > np.radians(MANOEUVRE_TURN_RATE_DEG_S)
    return turning


def _climbing(motion: LeaderMotion) -> BoolArray:
    climbing: BoolArray = np.abs(motion.climb_rate_mps) > MANOEUVRE_CLIMB_RATE_MPS
    return climbing


def manoeuvres_of(track: FleetTrack, leader_id: int | None, formation_m: FloatArray,
                  desired_m: FloatArray, all_pairs_m: FloatArray) -> list[Manoeuvre]:
    """Each detected manoeuvre with its recovery: the time from its end until every formation
    pair is within +-CONVERGENCE_TOLERANCE and stays there until the next manoeuvre starts
    (or the log ends) -- ``convergence_time_s`` on that stretch; None if it does not.
    ``formation_m`` (T, P) and ``all_pairs_m`` (T, Q) are the pair distances on the grid."""
    motion, spans = detect_manoeuvres(track, leader_id)
    if motion is None or len(spans) == 0:
        return []
    t = track.time_s
    turning, climbing = _turning(motion), _climbing(motion)
    nxt = np.append(spans[1:, 0], len(t))  # the stretch after each manoeuvre ends here
    # Heading and altitude change from one smoothing window before the start to one after
    # the end: the smoothing spreads a turn past the detected edges, where the rate is
    # already below the threshold but the course still changes.
    pre = np.searchsorted(t, t[spans[:, 0]] - MANOEUVRE_SMOOTHING_S, side="left")
    post = np.searchsorted(t, t[spans[:, 1]] + MANOEUVRE_SMOOTHING_S, side="right") - 1
    out: list[Manoeuvre] = []
    rows = zip(spans.tolist(), nxt.tolist(), pre.tolist(), post.tolist(), strict=True)
    for (a, b), c, a0, b1 in rows:  # a loop over manoeuvres (few), not over samples
        turn, climb = bool(turning[a : b + 1].any()), bool(climbing[a : b + 1].any())
        during_f = formation_m[a : b + 1]
        during_all = all_pairs_m[a : b + 1]
        err = formation_error_m(during_f, desired_m)
        out.append(Manoeuvre(
            start_s=float(t[a]),
            end_s=float(t[b]),
            kind="turn+climb" if turn and climb else ("turn" if turn else "climb"),
            heading_change_deg=float(np.degrees(motion.course_rad[b1] - motion.course_rad[a0])),
            altitude_change_m=float(motion.alt_m[b1] - motion.alt_m[a0]),
            recovery_s=convergence_time_s(t[b:c], formation_m[b:c], desired_m),
            max_formation_error_m=err.max_m if err is not None else None,
            min_separation_m=float(during_all.min()) if during_all.size else None,
        ))
    return out


# --- the report -------------------------------------------------------------------------


@dataclass(frozen=True)
class Report:
    """One flight's metrics; field order = the JSON key order (docs/metrics.md)."""

    scenario: str
    method: str
    seed: int
    gains: str | None  # the inner-loop gain set flown (from the scenario)
    guidance: str | None
    duration_s: float
    convergence_time_s: float | None
    # Formation keeping: formation pairs only, over the grid samples at least AFTER_START_S
    # (10 s) after the first one -- the targets are "after the first 10 s".
    formation_error_rms_m: float | None  # RMS of |d - desired| over (sample, pair)
    formation_error_max_m: float | None  # max of |d - desired|
    time_out_of_formation_s: float | None  # time with some pair outside +-10 %
    min_formation_pair_after_10s_m: float | None
    max_formation_pair_after_10s_m: float | None
    formation_within_limits_after_10s: bool | None  # r_min <= every pair <= r_max
    # Over ``manoeuvres``: None if none, or if any never recovered ("never" is the worst).
    worst_recovery_s: float | None
    unrecovered_manoeuvres: int
    min_separation_m: float | None
    time_below_rmin_s: float
    collisions: int
    control_effort: dict[str, float]
    propulsive_energy_j: dict[str, float]
    leader_deviation_m: float | None
    follower_deviation_m: dict[str, float]
    obstacle_clearance_m: float | None
    messages_per_s_per_agent: dict[str, float]
    manoeuvres: list[Manoeuvre]

    def to_json_dict(self) -> dict[str, Any]:
        # asdict's result without its deep copy of every float (10,000 drones: ~1 s)
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        for key, value in out.items():
            if isinstance(value, dict):
                out[key] = dict(value)
        out["manoeuvres"] = [asdict(m) for m in self.manoeuvres]
        return out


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
    arrays: FlightArrays | None = None,
) -> Report:
    thrust_fn = thrust if thrust is not None else _default_thrust()
    arrays = arrays if arrays is not None else flight_arrays(flight, ctx)
    track = arrays.track
    t, pos = track.time_s, track.positions_m
    n = len(track.sysids)
    duration = float(t[-1] - t[0]) if len(t) else 0.0

    sep = arrays.separation
    min_sep = float(sep.min_m.min()) if n >= 2 and len(t) else None
    below_rmin = sep.below_rmin
    collisions = sep.collisions
    d_all = sep.min_m[:, None] if n >= 2 else np.zeros((len(t), 0))  # manoeuvres' minimum

    desired, d_form = arrays.desired_m, arrays.formation_m
    conv = convergence_time_s(t, d_form, desired)

    # Formation keeping after the start transient, over formation pairs only.
    after = after_start_window(t)
    d_after = d_form[after]
    err = formation_error_m(d_after, desired)
    out_of_formation = (
        time_below_s(t[after], ~in_formation(d_after, desired)) if d_after.size else None
    )
    pair_lo = float(d_after.min()) if d_after.size else None
    pair_hi = float(d_after.max()) if d_after.size else None
    within: bool | None = None
    if pair_lo is not None and pair_hi is not None and ctx.r_max_m is not None:
        within = pair_lo >= ctx.r_min_m and pair_hi <= ctx.r_max_m

    manoeuvres = manoeuvres_of(track, ctx.leader_id, d_form, desired, d_all)
    recoveries = [m.recovery_s for m in manoeuvres]
    unrecovered = sum(1 for r in recoveries if r is None)
    worst = max((r for r in recoveries if r is not None), default=None)

    leader_dev: float | None = None
    follower_dev: dict[str, float] = {}
    if ctx.route_m is not None and len(t) and ctx.leader_id in track.sysids:
        leader_dev = float(np.mean(distance_to_track_m(pos[:, track.index(ctx.leader_id)],
                                                       ctx.route_m)))
        present = set(track.sysids)
        followers = [(s, off) for s, off in sorted(ctx.offsets_m.items()) if s in present]
        means = followers_deviation_m(pos, [track.index(s) for s, _ in followers],
                                      np.array([off for _, off in followers]).reshape(-1, 3),
                                      ctx.route_m)
        follower_dev = {str(s): float(m) for (s, _), m in zip(followers, means, strict=True)}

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
        gains=ctx.gains,
        guidance=ctx.guidance,
        duration_s=duration,
        convergence_time_s=conv,
        formation_error_rms_m=err.rms_m if err is not None else None,
        formation_error_max_m=err.max_m if err is not None else None,
        time_out_of_formation_s=out_of_formation,
        min_formation_pair_after_10s_m=pair_lo,
        max_formation_pair_after_10s_m=pair_hi,
        formation_within_limits_after_10s=within,
        # "never" is the worst recovery: no number when any manoeuvre did not recover.
        worst_recovery_s=worst if unrecovered == 0 else None,
        unrecovered_manoeuvres=unrecovered,
        min_separation_m=min_sep,
        time_below_rmin_s=time_below_s(t, below_rmin),
        collisions=collisions,
        control_effort=effort,
        propulsive_energy_j=energy,
        leader_deviation_m=leader_dev,
        follower_deviation_m=follower_dev,
        obstacle_clearance_m=obstacle_clearance_m(t, pos, ctx),
        messages_per_s_per_agent=rates,
        manoeuvres=manoeuvres,
    )


def context_for(scenario: Scenario | None, flight: FlightLog) -> MetricContext:
    """The scenario's context, or the no-scenario defaults over the vehicles in the log."""
    radius = default_collision_radius_m()
    if scenario is None:
        return MetricContext.default(flight.sysids, radius)
    return MetricContext.from_scenario(scenario, radius)
