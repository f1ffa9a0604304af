"""`fsitl plot`: PNG figures of one flight from its tlog (matplotlib, Agg backend).

Interface:
- ``write_plots(flight, ctx, out_dir, method, seed, arrays=None) -> list[Path]``:
  trajectories.png (top view + altitude, with route and obstacles), pair_distances.png
  (every pair, or a min / median / max envelope beyond 12 pairs, with r_min and
  desired-distance lines), tracking.png (commanded vs flown speed, pitch, yaw per drone,
  first 8 drones; only when the log has attitude, airspeed or navigation messages, so not
  for a flight.npz: ``skipped_plots(flight)`` says so) and, with obstacles,
  obstacle_distance.png. ``arrays``: the report's ``metrics.flight_arrays``, not computed
  again. The leader's manoeuvres (``metrics.detect_manoeuvres``)
  are shaded light grey on the time series and drawn thick grey on the top view. Each file
  is written to a temp name then renamed.
- ``configure(parser)`` / ``run(args)``: ``fsitl plot TLOG [--scenario S] --out DIR``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle

from gcs_tools.metrics import (
    BRUTE_FORCE_MAX_N,
    FleetTrack,
    FlightArrays,
    FloatArray,
    MetricContext,
    all_pairs,
    context_for,
    detect_manoeuvres,
    fleet_track,
    flight_arrays_of_track,
    obstacle_clearance_series_m,
    pair_distances,
)
from gcs_tools.rundir import load_inputs, method_beside
from gcs_tools.tlog import FlightLog, VehicleLog

MAX_PAIR_LINES = 12
MAX_TRAJECTORY_DRONES = 100  # above, an evenly spaced sample (and the leader) is drawn
MAX_TRACKING_DRONES = 8
MAX_LEGEND = 10


def _title(ctx: MetricContext, method: str, seed: int, what: str) -> str:
    return f"{what} — scenario {ctx.scenario_name}, method {method}, seed {seed}"


def _save(fig: Any, path: Path) -> Path:
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _label(ctx: MetricContext, sysid: int) -> str:
    return f"drone {sysid}" + (" (leader)" if sysid == ctx.leader_id else "")


def _legend(ax: Any, n: int) -> None:
    if n <= MAX_LEGEND:
        ax.legend(loc="best", fontsize="small")


def manoeuvre_spans_s(track: FleetTrack, ctx: MetricContext) -> list[tuple[float, float]]:
    """(start, end) simulation times of the leader's manoeuvres, as the report finds them."""
    _, spans = detect_manoeuvres(track, ctx.leader_id)
    return [(float(track.time_s[a]), float(track.time_s[b])) for a, b in spans.tolist()]


def shade_manoeuvres(ax: Any, spans_s: list[tuple[float, float]]) -> None:
    """Light grey bands behind the data, labelled once for the legend."""
    for k, (lo, hi) in enumerate(spans_s):
        ax.axvspan(lo, hi, color="0.85", zorder=0, lw=0,
                   label="leader manoeuvre" if k == 0 else None)


def _span_limits(ax: Any, lo: float, hi: float, min_span: float, axis: str) -> None:
    """At least ``min_span`` wide, so centimetre noise does not look like manoeuvring."""
    mid, half = 0.5 * (lo + hi), max(0.5 * (hi - lo) * 1.08, 0.5 * min_span)
    (ax.set_xlim if axis == "x" else ax.set_ylim)(mid - half, mid + half)


def _draw_unlabelled(top: Any, rel: Any, alt: Any, flight: FlightLog, shown: list[int],
                     leader: VehicleLog | None) -> tuple[list[float], list[float]]:
    """plot_trajectories' lines and markers of many drones (each has positions: a
    FlightLog's vehicles are the sysids that sent some), in the colour cycle's order as
    per-drone plot() calls would give them; returns the x and y extents drawn."""
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colors = [cycle[k % len(cycle)] for k in range(len(shown))]
    series = [flight.vehicles[s].position for s in shown]
    top.add_collection(LineCollection([np.column_stack((p.y_m, p.x_m)) for p in series],
                                      colors=colors, linewidths=1.2))
    alt.add_collection(LineCollection([np.column_stack((p.time_s, p.alt_m)) for p in series],
                                      colors=colors, linewidths=1.2))
    top.scatter([p.y_m[0] for p in series], [p.x_m[0] for p in series], s=16, c=colors,
                zorder=3)
    alt.autoscale_view()
    if leader is not None:
        lp = leader.position
        rels = [(p.y_m - np.interp(p.time_s, lp.time_s, lp.y_m),
                 p.x_m - np.interp(p.time_s, lp.time_s, lp.x_m)) for p in series]
        rel.add_collection(LineCollection([np.column_stack(r) for r in rels], colors=colors,
                                          linewidths=0.8, alpha=0.7))
        for at, marker, size in ((0, "o", 16), (-1, "s", 36)):
            rel.scatter([r[0][at] for r in rels], [r[1][at] for r in rels], s=size,
                        marker=marker, c=colors, zorder=3)
        rel.autoscale_view()
    xs = [float(f(p.x_m)) for p in series for f in (np.min, np.max)]
    ys = [float(f(p.y_m)) for p in series for f in (np.min, np.max)]
    return xs, ys


def plot_trajectories(flight: FlightLog, ctx: MetricContext, title: str, path: Path,
                      manoeuvres_s: list[tuple[float, float]] | None = None) -> Path:
    fig, (top, rel, alt) = plt.subplots(1, 3, figsize=(16, 5.5), width_ratios=[1.1, 1, 1])
    spans = manoeuvres_s or []
    n = len(flight.vehicles)
    leader = flight.vehicles.get(ctx.leader_id) if ctx.leader_id is not None else None
    xs: list[float] = []
    ys: list[float] = []
    shown = list(flight.vehicles)
    if n > MAX_TRAJECTORY_DRONES:  # a line per drone of 10,000 takes minutes and shows ink
        keep = set(np.linspace(0, n - 1, MAX_TRAJECTORY_DRONES).round().astype(int).tolist())
        shown = [s for k, s in enumerate(shown) if k in keep or s == ctx.leader_id]
        title = f"{title} ({len(shown)} of {n} drones, evenly spaced in id order)"
    if len(shown) > MAX_LEGEND:
        # no legend to label them: each panel's lines as one collection and its markers as
        # one scatter (500 line artists of a 10,000-drone sample took ~0.5 s to draw)
        xs, ys = _draw_unlabelled(top, rel, alt, flight, shown, leader)
    else:
        for s in shown:
            v = flight.vehicles[s]
            p = v.position
            (line,) = top.plot(p.y_m, p.x_m, lw=1.2, label=_label(ctx, s))
            color = line.get_color()
            top.plot(p.y_m[:1], p.x_m[:1], "o", color=color, ms=4)
            alt.plot(p.time_s, p.alt_m, lw=1.2, color=color, label=_label(ctx, s))
            xs += [float(p.x_m.min()), float(p.x_m.max())]
            ys += [float(p.y_m.min()), float(p.y_m.max())]
            if leader is not None and len(p.time_s):
                lp = leader.position
                dx = p.x_m - np.interp(p.time_s, lp.time_s, lp.x_m)
                dy = p.y_m - np.interp(p.time_s, lp.time_s, lp.y_m)
                rel.plot(dy, dx, lw=0.8, color=color, alpha=0.7)
                rel.plot(dy[:1], dx[:1], "o", color=color, ms=4)
                rel.plot(dy[-1:], dx[-1:], "s", color=color, ms=6, label=_label(ctx, s))
    if leader is not None:
        lp = leader.position
        for k, (lo, hi) in enumerate(spans):
            on = (lp.time_s >= lo) & (lp.time_s <= hi)
            top.plot(lp.y_m[on], lp.x_m[on], color="0.6", lw=5, alpha=0.6, zorder=0,
                     solid_capstyle="butt", label="leader manoeuvre" if k == 0 else None)
    shade_manoeuvres(alt, spans)
    if ctx.route_m is not None:
        r = ctx.route_m
        top.plot(r[:, 1], r[:, 0], "k--", lw=1, label="route (nominal leader track)")
    t_end = max((v.last_time_s for v in flight.vehicles.values()), default=0.0)
    for o in ctx.obstacles:
        c = o.center_m
        top.add_patch(Circle((c[1], c[0]), o.radius_m, color="grey", alpha=0.5))
        if np.any(o.velocity_mps):
            end = c + o.velocity_mps * t_end
            top.plot([c[1], end[1]], [c[0], end[0]], ":", color="grey")
        top.annotate(o.id, (c[1], c[0] + o.radius_m), fontsize="small", ha="center",
                     va="bottom")
        xs += [c[0] - o.radius_m, c[0] + o.radius_m]
        ys += [c[1] - o.radius_m, c[1] + o.radius_m]
    # frame what was flown (and obstacles), not the whole route, which may run far ahead
    if xs:
        _span_limits(top, min(ys), max(ys), 40.0, "x")
        _span_limits(top, min(xs), max(xs), 40.0, "y")
    top.set_xlabel("east y (m)")
    top.set_ylabel("north x (m)")
    top.set_title("top view (o = start; axes not to scale)")
    top.grid(alpha=0.3)
    _legend(top, n + 1 + bool(spans))
    rel.set_xlabel("east offset from leader (m)")
    rel.set_ylabel("north offset from leader (m)")
    rel.set_title("formation about the leader (o start, \u25a0 end)")
    rel.set_aspect("equal", adjustable="datalim")
    rel.grid(alpha=0.3)
    _legend(rel, n)
    alt.ticklabel_format(useOffset=False)
    lo = min(float(v.position.alt_m.min()) for v in flight.vehicles.values())
    hi = max(float(v.position.alt_m.max()) for v in flight.vehicles.values())
    _span_limits(alt, lo, hi, 4.0, "y")
    alt.set_xlabel("simulation time (s)")
    alt.set_ylabel("altitude above home (m)")
    alt.set_title("altitude")
    alt.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_pair_distances(
    track: FleetTrack, ctx: MetricContext, title: str, path: Path,
    manoeuvres_s: list[tuple[float, float]] | None = None,
    arrays: FlightArrays | None = None,
) -> Path:
    fig, ax = plt.subplots(figsize=(11, 5))
    shade_manoeuvres(ax, manoeuvres_s or [])
    t = track.time_s
    n = len(track.sysids)
    closest: FloatArray | None = None
    if n <= BRUTE_FORCE_MAX_N:
        ii, jj = all_pairs(n)
        d = pair_distances(track.positions_m, ii, jj)
    else:  # all N(N-1)/2 series would not fit (10,000 drones: 50 M pairs): the formation's
        # pairs for the band, the closest pair of all from a KD-tree per sample, as the
        # report computed them (``arrays``) when it did
        if arrays is None:
            arrays = flight_arrays_of_track(track, ctx)
        ii, jj, d = arrays.pair_i, arrays.pair_j, arrays.formation_m
        closest = arrays.separation.min_m
    if d.shape[1] <= MAX_PAIR_LINES and closest is None:
        for p in range(d.shape[1]):
            ax.plot(t, d[:, p], lw=1.2,
                    label=f"{track.sysids[ii[p]]}-{track.sysids[jj[p]]}")
    elif d.size:
        which = "formation pairs" if closest is not None else "pairs"
        ax.fill_between(t, d.min(axis=1), d.max(axis=1), alpha=0.25,
                        label=f"min..max of {which}")
        ax.plot(t, np.median(d, axis=1), lw=1.2, label=f"median of {which}")
        ax.plot(t, d.min(axis=1) if closest is None else closest, lw=1.0, color="C3",
                label="closest pair")
    ax.axhline(ctx.r_min_m, color="red", ls="--", lw=1, label=f"r_min {ctx.r_min_m:g} m")
    ax.axhline(2 * ctx.collision_radius_m, color="black", ls=":", lw=1,
               label=f"collision {2 * ctx.collision_radius_m:g} m")
    for k, dd in enumerate(sorted({round(p[2], 3) for p in ctx.pairs})[:4]):
        ax.axhline(dd, color="green", ls="-.", lw=0.8,
                   label="desired distance" if k == 0 else None)
    if d.size:
        # zoom on the formation: far pairs are not the story of this plot
        ax.set_ylim(0, max(float(np.percentile(d, 95)) * 1.15,
                           max((p[2] for p in ctx.pairs), default=ctx.r_min_m) * 1.5))
    ax.set_xlabel("simulation time (s)")
    ax.set_ylabel("pair distance (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small", ncol=2)
    ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_tracking(flight: FlightLog, ctx: MetricContext, title: str, path: Path,
                  manoeuvres_s: list[tuple[float, float]] | None = None) -> Path:
    ids = flight.sysids[:MAX_TRACKING_DRONES]
    fig, axes = plt.subplots(len(ids), 3, figsize=(14, 2.4 * len(ids) + 0.8), squeeze=False,
                             sharex=True)
    for ax in axes.flat:
        shade_manoeuvres(ax, manoeuvres_s or [])
    for row, s in zip(axes, ids, strict=True):
        v = flight.vehicles[s]
        spd, pit, yaw = row
        spd.plot(v.hud.time_s, v.hud.airspeed_mps, lw=1.1, label="flown")
        if len(v.nav.time_s) and len(v.hud.time_s):
            cmd = np.interp(v.nav.time_s, v.hud.time_s, v.hud.airspeed_mps) + v.nav.aspd_error_mps
            spd.plot(v.nav.time_s, cmd, lw=1.0, ls="--", label="commanded")
        pit.plot(v.attitude.time_s, np.degrees(v.attitude.pitch_rad), lw=1.1, label="flown")
        pit.plot(v.nav.time_s, np.degrees(v.nav.nav_pitch_rad), lw=1.0, ls="--",
                 label="commanded")
        # unwrapped, with the command wrapped next to the flown heading: no 0/360 jumps
        yaw_deg = np.degrees(np.unwrap(v.attitude.yaw_rad))
        yaw.plot(v.attitude.time_s, yaw_deg, lw=1.1, label="flown")
        if len(v.nav.time_s) and len(v.attitude.time_s):
            ref = np.interp(v.nav.time_s, v.attitude.time_s, yaw_deg)
            cmd = ref + (np.degrees(v.nav.nav_bearing_rad) - ref + 180.0) % 360.0 - 180.0
            yaw.plot(v.nav.time_s, cmd, lw=1.0, ls="--", label="commanded")
        for ax, span in ((spd, 2.0), (pit, 4.0), (yaw, 20.0)):
            vals = np.concatenate(
                [np.zeros(0)] + [np.asarray(ln.get_ydata(), dtype=float) for ln in ax.get_lines()]
            )
            if vals.size:
                _span_limits(ax, float(np.min(vals)), float(np.max(vals)), span, "y")
        spd.set_ylabel(f"{_label(ctx, s)}\nairspeed (m/s)")
        pit.set_ylabel("pitch (deg)")
        yaw.set_ylabel("yaw / heading (deg)")
        for ax in row:
            ax.grid(alpha=0.3)
    axes[0][0].legend(loc="best", fontsize="small")
    axes[0][0].set_title("speed")
    axes[0][1].set_title("pitch")
    axes[0][2].set_title("yaw")
    for ax in axes[-1]:
        ax.set_xlabel("simulation time (s)")
    more = len(flight.sysids) - len(ids)
    fig.suptitle(title + (f" (first {len(ids)} of {len(flight.sysids)} drones)" if more else ""))
    fig.tight_layout()
    return _save(fig, path)


def plot_obstacle_distance(track: FleetTrack, ctx: MetricContext, title: str,
                           path: Path, manoeuvres_s: list[tuple[float, float]] | None = None,
                           ) -> Path:
    fig, ax = plt.subplots(figsize=(11, 4.5))
    shade_manoeuvres(ax, manoeuvres_s or [])
    c = obstacle_clearance_series_m(track.time_s, track.positions_m, ctx)
    if len(track.sysids) <= MAX_LEGEND:
        for n, s in enumerate(track.sysids):
            ax.plot(track.time_s, c[:, n], lw=1.2, label=_label(ctx, s))
    else:
        ax.fill_between(track.time_s, c.min(axis=1), c.max(axis=1), alpha=0.3,
                        label="min..max over drones")
        ax.plot(track.time_s, c.min(axis=1), lw=1.2, label="closest drone")
    ax.axhline(0.0, color="red", ls="--", lw=1, label="obstacle surface")
    if c.size:
        # The approach spans hundreds of metres; what matters is the pass: frame it.
        closest = float(np.nanmin(c))
        ax.set_ylim(min(0.0, closest) - 2.0, max(closest + 40.0, 20.0))
        k = int(np.nanargmin(np.nanmin(c, axis=1)))
        ax.annotate(f"closest {closest:.2f} m", (float(track.time_s[k]), closest),
                    textcoords="offset points", xytext=(10, 10), fontsize="small")
    ax.set_xlabel("simulation time (s)")
    ax.set_ylabel("distance to nearest obstacle surface (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def has_tracking(flight: FlightLog) -> bool:
    """Whether the log holds what tracking.png draws (ATTITUDE, VFR_HUD or NAV_CONTROLLER_OUTPUT
    of some vehicle): a flight.npz holds positions only, and its figure would be empty."""
    return any(len(v.attitude.time_s) or len(v.hud.time_s) or len(v.nav.time_s)
               for v in flight.vehicles.values())


def skipped_plots(flight: FlightLog) -> list[str]:
    """One line per figure ``write_plots`` leaves out of this flight, and why."""
    if flight.vehicles and not has_tracking(flight):
        return ["tracking.png not drawn: the log has no attitude, airspeed or navigation "
                "messages (positions only)"]
    return []


def write_plots(flight: FlightLog, ctx: MetricContext, out_dir: Path, method: str,
                seed: int, arrays: FlightArrays | None = None) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    if not flight.vehicles:
        return []
    track = arrays.track if arrays is not None else fleet_track(flight, ctx.leader_id)
    spans = manoeuvre_spans_s(track, ctx)
    paths = [
        plot_trajectories(flight, ctx, _title(ctx, method, seed, "trajectories"),
                          out_dir / "trajectories.png", spans),
        plot_pair_distances(track, ctx, _title(ctx, method, seed, "pair distances"),
                            out_dir / "pair_distances.png", spans, arrays),
    ]
    if has_tracking(flight):
        paths.append(plot_tracking(flight, ctx, _title(ctx, method, seed, "commanded vs flown"),
                                   out_dir / "tracking.png", spans))
    if ctx.obstacles:
        paths.append(plot_obstacle_distance(
            track, ctx, _title(ctx, method, seed, "obstacle clearance"),
            out_dir / "obstacle_distance.png", spans))
    return paths


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tlog", type=Path, metavar="TLOG")
    parser.add_argument("--scenario", default=None, help="scenario file or shipped name")
    parser.add_argument("--method", default=None,
                        help="method name for the titles (default: run.json beside the tlog)")
    parser.add_argument("--seed", type=int, default=None, help="seed for the titles")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="directory for the PNGs")


def run(args: argparse.Namespace) -> int:
    loaded = load_inputs(args.tlog, args.scenario, "fsitl plot")
    if isinstance(loaded, int):
        return loaded
    flight, scenario = loaded
    seed = args.seed if args.seed is not None else (scenario.seed if scenario else 0)
    try:
        method = args.method or method_beside(args.tlog)
        paths = write_plots(flight, context_for(scenario, flight), args.out, method, seed)
    except OSError as err:
        print(f"fsitl plot: --out {args.out}: {err.strerror}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    for line in skipped_plots(flight):
        print(line)
    return 0
