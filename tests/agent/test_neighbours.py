"""NeighbourTable: late states propagated to the hearer's time, bounded, stale ones dropped."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from agent.methods import NeighbourStates
from agent.neighbours import GRAVITY_MPS2, HostNeighbours, NeighbourTable, propagate_arc
from scenarios import load_scenario
from scenarios.frames import geodetic_to_ned, ned_to_geodetic

FloatArray = NDArray[np.float64]
HOME = load_scenario("paper_three_drones").home
ALL = {1, 2, 3, 4, 5}
TIMEOUT_S = 1.0
MAX_EXTRAP_S = 1.0


def heard(pos: FloatArray, vel: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(pos, vel) as an agent decodes them from GLOBAL_POSITION_INT: lat/lon 1e-7 deg, alt mm,
    velocity cm/s."""
    lla = ned_to_geodetic(pos[None, :], HOME)[0]
    lla_int = np.round(lla * np.array([1e7, 1e7, 1e3])) / np.array([1e7, 1e7, 1e3])
    return geodetic_to_ned(lla_int[None, :], HOME)[0], np.round(vel * 100.0) / 100.0


def turning(t_s: float, speed_mps: float, heading0_rad: float, rate_radps: float,
            climb_mps: float = 0.0) -> tuple[FloatArray, FloatArray]:
    """Exact state at t_s of a drone starting at the origin in a steady coordinated turn."""
    psi = heading0_rad + rate_radps * t_s
    # the chord of the arc, v t sinc(theta / 2) along the mean heading: exact at any rate
    # (r (sin psi - sin psi0) cancels catastrophically as r = v / rate grows: at a bank of
    # 2e-7 deg, r ~ 4e10 m, its error was 4 um)
    half = rate_radps * t_s / 2.0
    mid = heading0_rad + half
    chord = speed_mps * t_s * (math.sin(half) / half if half != 0.0 else 1.0)
    pos = chord * np.array([math.cos(mid), math.sin(mid), 0.0])
    pos[2] = -climb_mps * t_s
    vel = np.array([speed_mps * math.cos(psi), speed_mps * math.sin(psi), -climb_mps])
    return pos, vel


def fresh(table: NeighbourTable, now_s: float,
          max_extrap_s: float = MAX_EXTRAP_S) -> NeighbourStates:
    return table.fresh(now_s, TIMEOUT_S, ALL, max_extrapolation_s=max_extrap_s)


def test_straight_neighbour_heard_200ms_late_is_where_it_is_now() -> None:
    table = NeighbourTable()
    vel = np.array([15.0, -9.94, 0.5])  # 18 m/s, whole cm/s: only the position is quantized
    start = np.array([120.0, -40.0, -30.0])
    for t in (9.75, 9.8):  # 50 ms telemetry, the last sample 200 ms before the hearer's now
        table.update(2, t, *heard(start + vel * t, vel))
    now_s = 10.0
    got = fresh(table, now_s)
    true = start + vel * now_s
    assert np.linalg.norm(got.pos_ned_m[0] - true) < 0.01
    # what the table used to return: the sample as it was, 3.6 m behind
    assert np.linalg.norm(start + vel * 9.8 - true) == pytest.approx(3.6, abs=0.01)
    np.testing.assert_allclose(got.vel_ned_mps[0], vel, atol=1e-12)


def test_turning_neighbour_is_propagated_along_its_arc() -> None:
    speed, rate = 18.0, GRAVITY_MPS2 * math.tan(math.radians(30.0)) / 18.0  # 30 deg bank
    table = NeighbourTable()
    for t in (9.75, 9.8):
        table.update(3, t, *heard(*turning(t, speed, 0.4, rate)))
    now_s = 10.0
    true_pos, true_vel = turning(now_s, speed, 0.4, rate)
    got = fresh(table, now_s)
    arc_err = np.linalg.norm(got.pos_ned_m[0] - true_pos)
    p, v = turning(9.8, speed, 0.4, rate)
    straight_err = np.linalg.norm(p + v * (now_s - 9.8) - true_pos)
    assert straight_err > 0.1  # 0.5 V omega dt^2 = 11 cm
    assert arc_err < 0.02
    assert arc_err < 0.2 * straight_err
    # the velocity is turned with the arc: heading within the quantization of two samples
    (gn, ge), (tn, te) = got.vel_ned_mps[0, :2], true_vel[:2]
    heading_err = math.atan2(gn * te - ge * tn, gn * tn + ge * te)
    assert abs(heading_err) < 5e-3


@settings(max_examples=200, deadline=None)
@given(
    speed=st.floats(5.0, 40.0),
    heading0=st.floats(-math.pi, math.pi),
    bank_deg=st.floats(-39.0, 39.0),
    climb=st.floats(-3.0, 3.0),
    spacing_s=st.floats(0.01, 0.9),
    age_s=st.floats(0.0, MAX_EXTRAP_S),
)
# found by hypothesis: a rate of 1e-9 rad/s, where the oracle's old circle formula was 4 um off
@example(speed=37.0, heading0=-1.4436771592633904, bank_deg=2.246357825362506e-07, climb=0.0,
         spacing_s=0.5, age_s=1.0)
def test_exact_samples_of_a_steady_turn_propagate_exactly(
        speed: float, heading0: float, bank_deg: float, climb: float, spacing_s: float,
        age_s: float) -> None:
    """Unquantized samples of a steady turn within the bank bound: the arc is the truth."""
    rate = GRAVITY_MPS2 * math.tan(math.radians(bank_deg)) / speed
    table = NeighbourTable()
    t1 = 5.0
    for t in (t1 - spacing_s, t1):
        table.update(4, t, *turning(t, speed, heading0, rate, climb))
    got = fresh(table, t1 + age_s)
    true_pos, true_vel = turning(t1 + age_s, speed, heading0, rate, climb)
    np.testing.assert_allclose(got.pos_ned_m[0], true_pos, atol=1e-6)
    np.testing.assert_allclose(got.vel_ned_mps[0], true_vel, atol=1e-6)


def test_extrapolation_is_bounded() -> None:
    table = NeighbourTable()
    pos, vel = np.array([1.0, 2.0, -30.0]), np.array([18.0, 0.0, -1.0])
    table.update(2, 10.0, pos, vel)
    got = fresh(table, 10.8, max_extrap_s=0.3)  # heard 0.8 s ago: kept, moved 0.3 s only
    np.testing.assert_allclose(got.pos_ned_m[0], pos + 0.3 * vel, atol=1e-12)
    got = fresh(table, 9.5, max_extrap_s=0.3)  # newer than the hearer's clock: back 0.3 s
    np.testing.assert_allclose(got.pos_ned_m[0], pos - 0.3 * vel, atol=1e-12)


def test_turn_rate_is_bounded_to_a_coordinated_turn() -> None:
    table = NeighbourTable()
    table.update(2, 1.0, np.zeros(3), np.array([18.0, 0.0, 0.0]))
    table.update(2, 1.05, np.zeros(3), np.array([0.0, 18.0, 0.0]))  # 90 deg in 50 ms: a glitch
    bound = GRAVITY_MPS2 * math.tan(math.radians(40.0)) / 18.0
    np.testing.assert_allclose(table.turn_rate_radps(), [bound])
    table.update(2, 1.10, np.zeros(3), np.array([18.0, 0.0, 0.0]))  # and back, to the left
    np.testing.assert_allclose(table.turn_rate_radps(), [-bound])


def test_turn_rate_needs_two_close_samples_at_speed() -> None:
    table = NeighbourTable()
    table.update(2, 1.0, np.zeros(3), np.array([18.0, 0.0, 0.0]))
    assert table.turn_rate_radps()[0] == 0.0  # one sample: unknown, flown straight
    table.update(2, 3.0, np.zeros(3), np.array([0.0, 18.0, 0.0]))  # 2 s gap: not a rate
    assert table.turn_rate_radps()[0] == 0.0
    slow = NeighbourTable()  # on the ground, heading is noise
    slow.update(2, 1.0, np.zeros(3), np.array([0.1, 0.0, 0.0]))
    slow.update(2, 1.05, np.zeros(3), np.array([0.0, 0.1, 0.0]))
    assert slow.turn_rate_radps()[0] == 0.0


def test_stale_states_are_dropped_and_only_allowed_ids_returned() -> None:
    table = NeighbourTable()
    for sysid, t in ((5, 9.5), (3, 8.9), (2, 9.9), (1, 9.9)):
        table.update(sysid, t, np.full(3, float(sysid)), np.zeros(3))
    got = table.fresh(10.0, TIMEOUT_S, {2, 3, 5}, max_extrapolation_s=MAX_EXTRAP_S)
    assert got.ids.tolist() == [2, 5]  # 3 is 1.1 s old, 1 is not heard by this agent
    np.testing.assert_allclose(got.pos_ned_m[:, 0], [2.0, 5.0])
    assert table.fresh(20.0, TIMEOUT_S, ALL, max_extrapolation_s=MAX_EXTRAP_S).ids.size == 0
    assert NeighbourTable().fresh(0.0, TIMEOUT_S, ALL,
                                  max_extrapolation_s=MAX_EXTRAP_S).ids.size == 0


def test_older_sample_does_not_replace_a_newer_one() -> None:
    table = NeighbourTable()
    v = np.array([18.0, 0.0, 0.0])
    table.update(2, 1.00, np.zeros(3), v)
    table.update(2, 1.05, np.array([0.9, 0.0, 0.0]), v)
    table.update(2, 0.95, np.array([-50.0, 0.0, 0.0]), np.array([0.0, 18.0, 0.0]))  # late
    got = fresh(table, 1.05)
    np.testing.assert_allclose(got.pos_ned_m[0], [0.9, 0.0, 0.0])
    assert table.turn_rate_radps()[0] == 0.0  # nor does it enter the turn-rate pair
    # a repeat of the held sample's time replaces it without becoming its own predecessor
    table.update(2, 1.05, np.array([0.9, 0.0, 0.0]), np.array([18.0, 0.9, 0.0]))
    assert table.prev_t_s[0] == 1.00


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=30, unique=True), st.randoms())
def test_held_state_is_the_newest_whatever_the_arrival_order(
        times_ms: list[int], rnd: random.Random) -> None:
    arrival = list(times_ms)
    rnd.shuffle(arrival)
    table = NeighbourTable()
    for ms in arrival:
        table.update(7, ms * 1e-3, np.array([ms * 1e-3, 0.0, 0.0]), np.zeros(3))
    newest = max(times_ms) * 1e-3
    got = table.fresh(newest, TIMEOUT_S, {7}, max_extrapolation_s=MAX_EXTRAP_S)
    assert got.pos_ned_m[0, 0] == newest


def test_propagation_is_vectorized_over_neighbours() -> None:
    """Many rows at once give the same answer as each row alone."""
    rng = np.random.default_rng(1)
    m = 300
    pos, vel = rng.normal(size=(m, 3)) * 50, rng.normal(size=(m, 3)) * 10
    omega, dt = rng.uniform(-0.5, 0.5, m), rng.uniform(0, 1, m)
    all_pos, all_vel = propagate_arc(pos, vel, omega, dt)
    for k in (0, 17, m - 1):
        p, v = propagate_arc(pos[k:k + 1], vel[k:k + 1], omega[k:k + 1], dt[k:k + 1])
        np.testing.assert_allclose(all_pos[k], p[0], rtol=1e-12)
        np.testing.assert_allclose(all_vel[k], v[0], rtol=1e-12)


def test_update_many_is_update_one_by_one() -> None:
    """A host's pass hands an agent its neighbours' rows at once: the same table as one
    update each, in order (new ids, older and equal times, an id twice)."""
    rng = np.random.default_rng(2)
    a, b = NeighbourTable(), NeighbourTable()
    for _ in range(60):
        n = int(rng.integers(1, 12))
        ids = rng.integers(2, 30, size=n).tolist()
        t = np.round(rng.uniform(0.0, 5.0, size=n), 2)
        t[::4] = 1.0  # equal times
        pos, vel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        a.update_many(ids, t, pos, vel)
        for k, s in enumerate(ids):
            b.update(s, float(t[k]), pos[k], vel[k])
        for name in ("ids", "t_s", "pos_ned_m", "vel_ned_mps", "prev_t_s", "prev_vel_ned_mps"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert a._row == b._row


# The numpy formulas the compiled kernels replaced, kept as the oracle they must equal bit for bit.
def _numpy_turn_rates(t_s: FloatArray, prev_t_s: FloatArray, vel: FloatArray,
                      prev_vel: FloatArray, max_bank_rad: float, window_s: float,
                      min_speed_mps: float) -> FloatArray:
    v1, v0 = vel[:, :2], prev_vel[:, :2]
    with np.errstate(invalid="ignore"):
        dt = t_s - prev_t_s
    cross = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    dot = np.einsum("ij,ij->i", v0, v1)
    speed = np.hypot(v1[:, 0], v1[:, 1])
    known = (dt > 0.0) & (dt <= window_s) & (speed >= min_speed_mps) \
        & (np.hypot(v0[:, 0], v0[:, 1]) >= min_speed_mps)
    rate = np.zeros(len(t_s))
    rate[known] = np.arctan2(cross[known], dot[known]) / dt[known]
    bound = np.zeros(len(t_s))
    bound[known] = GRAVITY_MPS2 * math.tan(max_bank_rad) / speed[known]
    result: FloatArray = np.clip(rate, -bound, bound)
    return result


def _numpy_propagate_arc(pos: FloatArray, vel: FloatArray, omega: FloatArray,
                         dt_s: FloatArray) -> tuple[FloatArray, FloatArray]:
    theta = omega * dt_s
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    s = dt_s * np.sinc(theta / math.pi)
    c = dt_s * (theta / 2.0) * np.sinc(theta / (2.0 * math.pi)) ** 2
    vn, ve, vd = vel[:, 0], vel[:, 1], vel[:, 2]
    out_pos = pos + np.column_stack((vn * s - ve * c, vn * c + ve * s, vd * dt_s))
    out_vel = np.column_stack((vn * cos_t - ve * sin_t, vn * sin_t + ve * cos_t, vd))
    return out_pos, out_vel


def test_compiled_turn_rates_and_arcs_are_the_numpy_formulas_bit_for_bit() -> None:
    from agent.neighbours import turn_rates_radps

    rng = np.random.default_rng(7)
    m = 4000
    t = rng.uniform(0.0, 10.0, m)
    prev_t = t - rng.choice([0.05, 0.0, 1.0, 1.5, 0.2, -0.1], m)
    prev_t[rng.random(m) < 0.1] = -math.inf  # one sample only
    t[rng.random(m) < 0.02] = -math.inf  # never heard: -inf - -inf
    vel = rng.normal(0.0, 12.0, (m, 3))
    prev_vel = vel + rng.normal(0.0, 1.0, (m, 3))
    vel[rng.random(m) < 0.05, :2] = 0.0
    prev_vel[rng.random(m) < 0.05, :2] = -0.0
    vel[rng.random(m) < 0.05, :2] *= 1e-3  # below the turn speed
    kw: dict[str, float] = dict(max_bank_rad=math.radians(40.0), window_s=1.0,
                                min_speed_mps=1.0)
    got = turn_rates_radps(t, prev_t, vel, prev_vel, **kw)
    want = _numpy_turn_rates(t, prev_t, vel, prev_vel, **kw)
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
    # strided views (the vectorized agents' columns) as well as contiguous rows
    got_view = turn_rates_radps(t[::2], prev_t[::2], vel[::2], prev_vel[::2],
                                **kw)
    np.testing.assert_array_equal(got_view.view(np.int64), want[::2].view(np.int64))

    omega = np.concatenate([want, rng.normal(0.0, 0.5, m), np.zeros(m), np.full(m, 1e-12)])
    dt = rng.uniform(-1.0, 1.0, omega.size)
    dt[:50] = 0.0
    pos = rng.normal(0.0, 500.0, (omega.size, 3))
    vel4 = np.concatenate([vel, vel, vel, vel])
    for got_a, want_a in zip(propagate_arc(pos, vel4, omega, dt),
                             _numpy_propagate_arc(pos, vel4, omega, dt), strict=True):
        np.testing.assert_array_equal(got_a.view(np.int64), want_a.view(np.int64))


def test_fresh_is_the_numpy_selection_and_propagation_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        m = int(rng.integers(1, 12))
        table = NeighbourTable()
        ids = rng.choice(np.arange(1, 40), m, replace=False)
        for _ in range(3):  # three samples each, some late, some missing
            for s in ids:
                if rng.random() < 0.8:
                    table.update(int(s), float(rng.uniform(0.0, 3.0)),
                                 rng.normal(0.0, 50.0, 3), rng.normal(0.0, 15.0, 3))
        allowed = frozenset(int(s) for s in ids if rng.random() < 0.8)
        now = float(rng.uniform(0.0, 4.0))
        got = table.fresh(now, TIMEOUT_S, allowed, max_extrapolation_s=0.5)
        age = now - table.t_s
        keep = (age <= TIMEOUT_S) & np.array([int(i) in allowed for i in table.ids], dtype=bool)
        omega = _numpy_turn_rates(table.t_s, table.prev_t_s, table.vel_ned_mps,
                                  table.prev_vel_ned_mps, table.max_bank_rad,
                                  table.turn_rate_window_s, table.min_turn_speed_mps)[keep]
        pos, vel = _numpy_propagate_arc(table.pos_ned_m[keep], table.vel_ned_mps[keep], omega,
                                        np.clip(age[keep], -0.5, 0.5))
        np.testing.assert_array_equal(got.ids, table.ids[keep])
        np.testing.assert_array_equal(got.pos_ned_m.view(np.int64), pos.view(np.int64))
        np.testing.assert_array_equal(got.vel_ned_mps.view(np.int64), vel.view(np.int64))


_COLUMNS = ("ids", "t_s", "pos_ned_m", "vel_ned_mps", "prev_t_s", "prev_vel_ned_mps")


@pytest.mark.parametrize("seed", range(6))
def test_host_columns_queue_as_each_table_updates(seed: int) -> None:
    """HostNeighbours (an agent host's tables as one set of columns, a pass's rows written
    at once) leaves every table as its own update_many / update would, in the same order:
    new ids, repeats (equal times), late samples, an id twice in a pass, single updates
    and reads between passes."""
    rng = np.random.default_rng(seed)
    n_tables = 5
    ref = [NeighbourTable() for _ in range(n_tables)]
    tables = [NeighbourTable() for _ in range(n_tables)]
    host = HostNeighbours(tables)
    written = 0
    for step in range(40):
        n = int(rng.integers(1, 60))
        sysid = rng.integers(1, 30, size=n).astype(np.int64)
        ms = (step * 50 + rng.integers(-120, 60, size=n)).astype(np.uint32)
        pos, vel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        host.rows_from(sysid, ms, pos, vel)
        free = list(range(n))
        rng.shuffle(free)
        while free:
            a = int(rng.integers(0, n_tables))
            k = int(rng.integers(1, 8))
            rows, free = sorted(free[:k]), free[k:]
            if rng.random() < 0.5:  # distinct ids only (as a run of neighbours usually is)
                rows = sorted({int(sysid[r]): r for r in rows}.values())
            host.queue(tables[a], rows)
            r = np.array(rows, dtype=np.int64)
            ref[a].update_many(sysid[r].tolist(), ms[r].astype(np.float64) * 1e-3, pos[r], vel[r])
            written += len(rows)
            if rng.random() < 0.1:  # a single update (a lone row): after what was queued
                one = int(rng.integers(1, 30))
                p, v = rng.normal(size=3), rng.normal(size=3)
                tables[a].update(one, step * 0.05, p, v)
                ref[a].update(one, step * 0.05, p, v)
        if rng.random() < 0.3:  # a read flushes first
            got = tables[0].fresh(step * 0.05, 1.0, set(range(30)), max_extrapolation_s=0.5)
            want = ref[0].fresh(step * 0.05, 1.0, set(range(30)), max_extrapolation_s=0.5)
            assert np.array_equal(got.ids, want.ids)
            assert np.array_equal(got.pos_ned_m, want.pos_ned_m)
        host.flush()
        for table, want_table in zip(tables, ref, strict=True):
            for name in _COLUMNS:
                assert np.array_equal(getattr(table, name), getattr(want_table, name)), name
    assert written > 500
    start = host.start.tolist()
    for a, table in enumerate(tables):  # each table's arrays: its block of the host's columns
        assert np.shares_memory(table.t_s, host.t_s) or not table.t_s.size
        assert np.array_equal(host.ids[start[a]:start[a + 1]], table.ids)
    host.detach()
    HostNeighbours(tables)  # given back: another host may take them
