"""Formation keeping after 10 s and the leader's manoeuvres with their recovery, against
flights built so the answers are known: a leader flying a 90-degree arc between two straight
legs (or a climb) and a follower pushed out of its slot during and for a known time after it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from conftest import HOME, scenario_dict
from gcs_synth import SynthState, write_synthetic_tlog

from gcs_tools.metrics import (
    FleetTrack,
    Manoeuvre,
    all_pairs,
    formation_error_m,
    manoeuvre_intervals,
    manoeuvres_of,
    pair_distances,
)
from gcs_tools.report import compute, render_markdown
from scenarios import parse_scenario

FloatArray = npt.NDArray[np.float64]

SPEED_MPS = 18.0
TURN_RATE_DEG_S = 6.0
TURN_START_S = 30.0
TURN_END_S = TURN_START_S + 90.0 / TURN_RATE_DEG_S  # 45 s
PUSHED_UNTIL_S = TURN_END_S + 12.0  # the follower is back in its slot 12 s after the turn
END_S = 80.0
T = np.round(np.arange(0.0, END_S + 1e-9, 0.1), 1)
SLOTS_DESIRED = np.array([4.0, 4.0, 8.0])  # pairs 1-2, 1-3, 2-3 of scenario_dict's slots


def turn_track(direction: float = 1.0, pushed_m: float = 5.0,
               pushed_until_s: float = PUSHED_UNTIL_S) -> FleetTrack:
    """Leader north, a 90-degree arc (right for direction +1) at 6 deg/s from 30 s to 45 s,
    then straight. Drone 3 keeps 4 m to the leader's left; drone 2 is at ``pushed_m`` to its
    right from the turn's start until ``pushed_until_s``, else at its 4 m slot. Positions
    rounded to 1 cm like GLOBAL_POSITION_INT."""
    w = math.radians(TURN_RATE_DEG_S)
    r = SPEED_MPS / w
    chi = direction * np.clip((T - TURN_START_S) * w, 0.0, math.pi / 2)
    x0 = TURN_START_S * SPEED_MPS
    x = np.where(T < TURN_START_S, SPEED_MPS * T,
                 np.where(T <= TURN_END_S, x0 + r * np.abs(np.sin(chi)), x0 + r))
    y = direction * np.where(
        T < TURN_START_S, 0.0,
        np.where(T <= TURN_END_S, r - r * np.cos(chi), r + SPEED_MPS * (T - TURN_END_S)))
    leader = np.column_stack([x, y, np.full_like(T, 100.0)])
    right = np.column_stack([-np.sin(chi), np.cos(chi), np.zeros_like(T)])
    pushed = (T >= TURN_START_S) & np.less(T, pushed_until_s)
    off2 = np.where(pushed, pushed_m, 4.0)
    pos = np.stack([leader, leader + off2[:, None] * right, leader - 4.0 * right], axis=1)
    return FleetTrack(T, (1, 2, 3), np.round(pos, 2))


def manoeuvres(track: FleetTrack) -> list[Manoeuvre]:
    fi, fj = [0, 0, 1], [1, 2, 2]
    ai, aj = all_pairs(3)
    return manoeuvres_of(track, 1, pair_distances(track.positions_m, fi, fj), SLOTS_DESIRED,
                         pair_distances(track.positions_m, ai, aj))


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_turn_interval_heading_and_recovery(direction: float) -> None:
    (m,) = manoeuvres(turn_track(direction))
    # the 1 s smoothing moves the detected edges by a fraction of a second
    assert m.start_s == pytest.approx(TURN_START_S, abs=0.5)
    assert m.end_s == pytest.approx(TURN_END_S, abs=0.5)
    assert m.kind == "turn"
    assert m.heading_change_deg == pytest.approx(90.0 * direction, abs=1.0)
    assert m.altitude_change_m == pytest.approx(0.0, abs=0.02)
    # back in formation at exactly PUSHED_UNTIL_S, measured from the detected end
    assert m.recovery_s is not None
    assert m.end_s + m.recovery_s == pytest.approx(PUSHED_UNTIL_S, abs=1e-6)
    assert m.max_formation_error_m == pytest.approx(1.0, abs=0.02)  # 5 m vs 4 m, 9 vs 8
    assert m.min_separation_m == pytest.approx(4.0, abs=0.02)


def test_recovery_inside_the_manoeuvre_is_zero() -> None:
    (m,) = manoeuvres(turn_track(pushed_until_s=TURN_START_S + 5.0))
    assert m.recovery_s == 0.0


def test_pair_that_never_recovers() -> None:
    (m,) = manoeuvres(turn_track(pushed_until_s=END_S + 1.0))
    assert m.recovery_s is None


def test_within_tolerance_is_recovered() -> None:
    # 4.3 m is within +-10 % of 4 m (and 8.3 of 8): no recovery needed after the turn
    (m,) = manoeuvres(turn_track(pushed_m=4.3))
    assert m.recovery_s == 0.0
    assert m.max_formation_error_m == pytest.approx(0.3, abs=0.02)


def test_straight_flight_has_no_manoeuvre() -> None:
    track = turn_track()
    straight = FleetTrack(T, track.sysids, np.round(
        np.stack([np.column_stack([SPEED_MPS * T, 4.0 * k + 0 * T, 100.0 + 0 * T])
                  for k in range(3)], axis=1), 2))
    assert manoeuvres(straight) == []


def test_climb_is_a_manoeuvre() -> None:
    climb = np.clip(T - 20.0, 0.0, 10.0) * 2.0  # 2 m/s for 10 s from 20 s
    pos = np.stack([np.column_stack([SPEED_MPS * T, 4.0 * k + 0 * T, 100.0 + climb])
                    for k in (0, 1, -1)], axis=1)
    (m,) = manoeuvres(FleetTrack(T, (1, 2, 3), np.round(pos, 2)))
    assert m.kind == "climb"
    assert m.start_s == pytest.approx(20.0, abs=0.5) and m.end_s == pytest.approx(30.0, abs=0.5)
    assert m.altitude_change_m == pytest.approx(20.0, abs=0.05)
    assert m.heading_change_deg == pytest.approx(0.0, abs=0.1)
    assert m.recovery_s == 0.0  # the followers climbed with the leader


def test_intervals_merge_short_gaps_and_drop_short_runs() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    active = np.zeros(len(t), dtype=bool)
    active[10:21] = True  # 1.0..2.0 s
    active[40:51] = True  # 4.0..5.0 s: 2 s after the first, merged (gap < 3 s)
    active[100:111] = True  # 10.0..11.0 s: alone and 1 s long, dropped (< 2 s)
    active[150:181] = True  # 15.0..18.0 s: kept
    spans = manoeuvre_intervals(t, active)
    assert spans.tolist() == [[10, 50], [150, 180]]
    assert manoeuvre_intervals(t, np.zeros(len(t), dtype=bool)).shape == (0, 2)


def test_formation_error_rms_and_max() -> None:
    d = np.array([[4.0, 8.0], [5.0, 8.0], [4.0, 6.0]])
    err = formation_error_m(d, np.array([4.0, 8.0]))
    assert err is not None
    assert err.rms_m == pytest.approx(math.sqrt((1.0 + 4.0) / 6.0))
    assert err.max_m == 2.0
    assert formation_error_m(np.zeros((0, 2)), np.array([4.0, 8.0])) is None


def turn_tlog(path: Path, track: FleetTrack) -> Path:
    pos = track.positions_m

    def state(s: int, k: int) -> SynthState:
        x, y, alt = pos[k, s - 1]
        return SynthState(x_m=float(x), y_m=float(y), alt_m=float(alt))

    write_synthetic_tlog(path, HOME, [1, 2, 3], len(T), state)
    return path


@pytest.mark.parametrize(("pushed_m", "within"), [(5.0, True), (6.5, False)])
def test_report_of_a_turn_flight(tmp_path: Path, pushed_m: float, within: bool) -> None:
    """The whole chain, tlog (1 cm position encoding) -> report and its Markdown."""
    tlog = turn_tlog(tmp_path / "turn.tlog", turn_track(pushed_m=pushed_m))
    rep = compute(tlog, parse_scenario(scenario_dict(obstacles=False)), "improved", 0)
    (m,) = rep.manoeuvres
    assert m.kind == "turn" and m.heading_change_deg == pytest.approx(90.0, abs=1.0)
    assert m.recovery_s is not None
    assert m.end_s + m.recovery_s == pytest.approx(PUSHED_UNTIL_S, abs=0.05)
    assert rep.worst_recovery_s == m.recovery_s and rep.unrecovered_manoeuvres == 0
    # window t >= 10 s: 701 samples; pairs 1-2 and 2-3 out by (pushed - 4) m on the 270
    # samples of [30, 57) s, pair 1-3 never
    e = pushed_m - 4.0
    assert rep.formation_error_max_m == pytest.approx(e, abs=0.02)
    assert rep.formation_error_rms_m == pytest.approx(e * math.sqrt(2 * 270 / (3 * 701)),
                                                      abs=0.01)
    assert rep.time_out_of_formation_s == pytest.approx(PUSHED_UNTIL_S - TURN_START_S, abs=0.05)
    assert rep.min_formation_pair_after_10s_m == pytest.approx(4.0, abs=0.02)
    assert rep.max_formation_pair_after_10s_m == pytest.approx(4.0 + pushed_m, abs=0.02)
    assert rep.formation_within_limits_after_10s is within  # r_max 10 m
    (row,) = [ln for ln in render_markdown(rep).splitlines() if "| turn |" in ln]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[3]) == pytest.approx(90.0, abs=1.0)  # heading change column
    assert cells[5] == f"{m.recovery_s:.1f} s"


def test_unrecovered_turn_has_no_worst_recovery(tmp_path: Path) -> None:
    tlog = turn_tlog(tmp_path / "stuck.tlog", turn_track(pushed_until_s=END_S + 1.0))
    rep = compute(tlog, parse_scenario(scenario_dict(obstacles=False)))
    assert [m.recovery_s for m in rep.manoeuvres] == [None]
    assert rep.worst_recovery_s is None and rep.unrecovered_manoeuvres == 1
    assert "never (1 of 1 did not recover)" in render_markdown(rep)


def test_plots_shade_the_detected_manoeuvres() -> None:
    import matplotlib.pyplot as plt

    from gcs_tools.metrics import MetricContext
    from gcs_tools.plot import manoeuvre_spans_s, shade_manoeuvres

    ctx = MetricContext.default([1, 2, 3], 0.75)
    spans = manoeuvre_spans_s(turn_track(), ctx)
    (m,) = manoeuvres(turn_track())
    assert spans == [(m.start_s, m.end_s)]  # the plots shade what the report lists
    fig, ax = plt.subplots()
    shade_manoeuvres(ax, [*spans, (60.0, 70.0)])
    extents = [x for p in ax.patches for x in (p.get_x(), p.get_x() + p.get_width())]
    plt.close(fig)
    assert extents == pytest.approx([*spans[0], 60.0, 70.0])
