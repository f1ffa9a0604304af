"""Slots in the leader's frame and the leader's turn-rate rule, largely as properties."""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from unit_scenario import unit_scenario

from agent.limits import GRAVITY_MPS2, Limits
from agent.slots import (
    SlotConfig,
    SlotFollower,
    envelope_offsets_frd,
    heading_time_constant_s,
    max_formation_turn_rate,
    slot_offsets_frd,
)

FloatArray = NDArray[np.float64]
LIMITS = Limits(airspeed_min_mps=12.0, airspeed_max_mps=30.0,
                pitch_limit_rad=math.radians(20.0), roll_limit_rad=math.radians(45.0))
CFG = SlotConfig()


scenario = unit_scenario


def forward_right(course_rad: float) -> tuple[FloatArray, FloatArray]:
    """NED unit vectors: forward along the course, right 90 degrees clockwise from it seen
    from above (north -> east -> south -> west)."""
    fwd = np.array([math.cos(course_rad), math.sin(course_rad)])
    right = np.array([-fwd[1], fwd[0]])
    return fwd, right


def expected_slot(leader_pos: FloatArray, course_rad: float, offset_frd: FloatArray
                  ) -> FloatArray:
    fwd, right = forward_right(course_rad)
    out = np.asarray(leader_pos, dtype=np.float64).copy()
    out[:2] += offset_frd[0] * fwd + offset_frd[1] * right
    out[2] += offset_frd[2]  # down: vertical whatever the leader's climb
    return out


# -- offsets from the scenario ----------------------------------------------------------------

def test_slot_offsets_are_forward_right_down_relative_to_the_leader() -> None:
    s = scenario(formation={"slots": {
        1: {"x_m": 1.0, "y_m": 2.0, "alt_m": 3.0},
        2: {"x_m": -4.0, "y_m": 2.0, "alt_m": 3.0},   # 5 m behind
        3: {"x_m": 1.0, "y_m": -4.0, "alt_m": 8.0},   # 6 m left, 5 m above
    }})
    off = slot_offsets_frd(s)
    np.testing.assert_allclose(off[1], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(off[2], [-5.0, 0.0, 0.0])
    np.testing.assert_allclose(off[3], [0.0, -6.0, -5.0])
    env = envelope_offsets_frd(s)
    assert env.shape == (3, 3)
    assert slot_offsets_frd(scenario()) == {}
    ring = envelope_offsets_frd(scenario())  # no slots: a ring of the desired distance
    np.testing.assert_allclose(np.hypot(ring[:, 0], ring[:, 1]), 4.0)
    np.testing.assert_allclose(ring[:, 2], 0.0)


# -- the slot frame -----------------------------------------------------------------------------

COURSE = st.floats(-math.pi, math.pi)
SPEED = st.floats(13.0, 28.0)
COORD = st.floats(-500.0, 500.0)
CLIMB = st.floats(-4.0, 4.0)
OFFSET = st.tuples(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0), st.floats(-4.5, 4.5))
LARGE_TAU_S = 12.0  # gain 0.03 /s: no horizontal correction clips within 60 m (vertical: 5 m)


def leader_velocity(course_rad: float, speed_mps: float, climb_mps: float) -> FloatArray:
    fwd, _ = forward_right(course_rad)
    return np.array([speed_mps * fwd[0], speed_mps * fwd[1], -climb_mps])


def probe_slot(leader_pos: FloatArray, leader_vel: FloatArray, offset: FloatArray) -> FloatArray:
    """The world slot a fresh follower steers to, read off its (unclipped, linear) correction:
    placed on the leader, v - v_L = K (slot - own) horizontally and k_z (slot - own) down."""
    follower = SlotFollower(CFG)
    v = follower.velocity(leader_pos, leader_pos, leader_vel, 0.0, offset, LARGE_TAU_S, LIMITS)
    gain = max(1.0 / (4.0 * LARGE_TAU_S), CFG.min_gain_per_s)
    dv = v - leader_vel
    out: FloatArray = leader_pos + np.array([dv[0] / gain, dv[1] / gain,
                                             dv[2] / CFG.vertical_gain_per_s])
    return out


@settings(max_examples=100, deadline=None)
@given(COURSE, SPEED, CLIMB, st.tuples(COORD, COORD, COORD), OFFSET)
def test_follower_in_its_slot_behind_a_straight_leader_flies_the_leaders_velocity(
        course: float, speed: float, climb: float, leader_xyz: tuple[float, float, float],
        offset_t: tuple[float, float, float]) -> None:
    leader_pos = np.array(leader_xyz)
    offset = np.array(offset_t)
    v_l = leader_velocity(course, speed, climb)
    own = expected_slot(leader_pos, course, offset)
    follower = SlotFollower(CFG)
    for k in range(3):  # successive periods, the leader straight: no turn-rate estimate
        t = 0.1 * k
        p_l = leader_pos + v_l * t
        v = follower.velocity(own + v_l * t, p_l, v_l, t, offset, 1.2, LIMITS)
        np.testing.assert_allclose(v, v_l, atol=1e-9)
    assert follower.leader_turn_rate_radps == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(COURSE, SPEED, CLIMB, st.lists(OFFSET, min_size=2, max_size=5))
def test_slot_frame_rotates_rigidly_with_the_leaders_course(
        course: float, speed: float, climb: float,
        offsets_t: list[tuple[float, float, float]]) -> None:
    leader_pos = np.array([120.0, -40.0, -100.0])
    v_l = leader_velocity(course, speed, climb)
    offsets = [np.array(o) for o in offsets_t]
    world = [probe_slot(leader_pos, v_l, o) for o in offsets]
    fwd, right = forward_right(course)
    for o, w in zip(offsets, world, strict=True):
        rel = w - leader_pos
        # Forward is the leader's horizontal velocity, right 90 degrees clockwise of it, and
        # the altitude offset stays vertical even for a climbing leader.
        assert float(rel[:2] @ fwd) == pytest.approx(o[0], abs=1e-6)
        assert float(rel[:2] @ right) == pytest.approx(o[1], abs=1e-6)
        assert float(rel[2]) == pytest.approx(o[2], abs=1e-6)
    for (i, oi), (j, oj) in combinations(enumerate(offsets), 2):  # distances preserved
        assert float(np.linalg.norm(world[i] - world[j])) == pytest.approx(
            float(np.linalg.norm(oi - oj)), abs=1e-6)


def test_slot_frame_axes_at_the_cardinal_courses() -> None:
    p = np.array([0.0, 0.0, -100.0])
    ahead_right = np.array([10.0, 5.0, 0.0])
    cases = {0.0: [10.0, 5.0], math.pi / 2: [-5.0, 10.0], math.pi: [-10.0, -5.0],
             -math.pi / 2: [5.0, -10.0]}  # north, east, south, west
    for course, ne in cases.items():
        w = probe_slot(p, leader_velocity(course, 18.0, 0.0), ahead_right)
        np.testing.assert_allclose(w[:2], ne, atol=1e-6)


def test_steady_leader_turn_feeds_forward_the_rigid_body_velocity() -> None:
    w = 0.12  # rad/s, a right turn
    speed = 18.0
    tau = 0.8
    p0 = np.array([0.0, 0.0, -100.0])
    offsets = {"left (outer)": np.array([0.0, -8.0, 0.0]),
               "right (inner)": np.array([0.0, 8.0, 0.0]),
               "behind": np.array([-6.0, 0.0, 0.0])}
    speeds: dict[str, float] = {}
    for name, offset in offsets.items():
        follower = SlotFollower(CFG)
        v = np.zeros(3)
        course = 0.0
        for k in range(60):  # 3 s at 20 Hz: the turn-rate filter (0.15 s) has settled
            t = 0.05 * k
            course = w * t
            centre = p0[:2] + (speed / w) * np.array([0.0, 1.0])  # right turn about (0, R)
            leader = p0.copy()
            leader[:2] = centre + (speed / w) * np.array([math.sin(course) * 1.0,
                                                          -math.cos(course)])
            v_l = leader_velocity(course, speed, 0.0)
            own = expected_slot(leader, course, offset)
            v = follower.velocity(own, leader, v_l, t, offset, tau, LIMITS)
        assert follower.leader_turn_rate_radps == pytest.approx(w, rel=1e-3)
        fwd, right = forward_right(course)
        o_world = offset[0] * fwd + offset[1] * right
        rigid = v_l[:2] + w * np.array([-o_world[1], o_world[0]])  # v_L + w x r (NED, z down)
        c, s = math.cos(w * tau), math.sin(w * tau)
        lead = np.array([[c, -s], [s, c]]) @ rigid
        np.testing.assert_allclose(v[:2], lead, atol=2e-3 * speed)
        # In the leader's frame the slot moves at (V - w r, w f).
        assert float(np.linalg.norm(v[:2])) == pytest.approx(
            math.hypot(speed - w * offset[1], w * offset[0]), rel=1e-3)
        speeds[name] = float(np.linalg.norm(v[:2]))
    assert speeds["left (outer)"] > speed + 0.9 > speed - 0.9 > speeds["right (inner)"]
    assert speeds["behind"] > speed  # its slot swings sideways as well


# -- the turn-rate rule -------------------------------------------------------------------------

def violations(w: FloatArray, offsets: FloatArray, speed: float, limits: Limits,
               cfg: SlotConfig) -> FloatArray:
    """The worst breach (> 0) of the rule at each rate w over every slot and both turn
    directions; the leader is the slot (0, 0)."""
    o = np.vstack([np.zeros((1, 3)), offsets])
    f, r = o[None, :, 0], o[None, :, 1]
    ws = np.asarray(w, dtype=np.float64).reshape(-1, 1)
    lo = limits.airspeed_min_mps + cfg.speed_margin_mps
    hi = limits.airspeed_max_mps - cfg.speed_margin_mps
    a_max = GRAVITY_MPS2 * math.tan(cfg.bank_fraction * limits.roll_limit_rad)
    worst = np.full(ws.shape[0], -np.inf)
    for sign in (1.0, -1.0):
        vs = np.hypot(speed - sign * ws * r, sign * ws * f)  # |(V - w r, w f)|
        spread = np.abs(vs - speed) - cfg.max_speed_spread_mps
        worst = np.maximum(worst, np.max(np.maximum(np.maximum(np.maximum(lo - vs, vs - hi),
                                                               spread),
                                                    np.abs(ws) * vs - a_max), axis=1))
    return worst


def violation(w: float, offsets: FloatArray, speed: float, limits: Limits,
              cfg: SlotConfig) -> float:
    return float(violations(np.array([w]), offsets, speed, limits, cfg)[0])


def first_violation(offsets: FloatArray, speed: float, limits: Limits, cfg: SlotConfig,
                    upper: float) -> float:
    """The smallest rate in [0, upper] that breaks the rule (fine scan + bisection), or upper."""
    grid = np.linspace(0.0, upper, 8001)
    bad = np.nonzero(violations(grid, offsets, speed, limits, cfg) > 0.0)[0]
    if bad.size == 0:
        return upper
    hi_w = float(grid[bad[0]])
    lo_w = float(grid[max(bad[0] - 1, 0)])
    for _ in range(40):
        mid = 0.5 * (lo_w + hi_w)
        if violation(mid, offsets, speed, limits, cfg) > 0.0:
            hi_w = mid
        else:
            lo_w = mid
    return hi_w


SLOT = st.tuples(st.floats(-25.0, 25.0), st.floats(-25.0, 25.0), st.floats(-5.0, 5.0))
ROLL = st.floats(math.radians(25.0), math.radians(60.0))


@settings(max_examples=60, deadline=None)
@given(st.lists(SLOT, min_size=1, max_size=6), st.floats(14.0, 26.0), ROLL)
def test_turn_rate_rule_holds_for_every_slot_and_is_the_largest(
        slots_t: list[tuple[float, float, float]], speed: float, roll: float) -> None:
    limits = Limits(12.0, 30.0, math.radians(20.0), roll)
    offsets = np.array(slots_t)
    w = max_formation_turn_rate(offsets, speed, limits, CFG)
    bank_rate = GRAVITY_MPS2 * math.tan(CFG.bank_fraction * roll) / speed
    step = bank_rate / 399.0  # the function's grid
    assert 0.0 < w <= bank_rate * (1.0 + 1e-12)
    w_star = first_violation(offsets, speed, limits, CFG, bank_rate)
    if w_star < 0.02:  # nothing reasonable flies: the gentle floor
        assert w == 0.02
        return
    # Every slot, both directions: inside the speed envelope and the bank's lateral accel.
    assert violation(w, offsets, speed, limits, CFG) <= 1e-9
    assert violation(-w, offsets, speed, limits, CFG) <= 1e-9
    # And it is the largest such rate, to the grid's resolution: a slightly larger rate
    # (past the first breach) violates at least one constraint -- at the bank rate it is the
    # leader's own lateral acceleration.
    assert w <= w_star + 1e-12
    assert w >= w_star - step * (1.0 + 1e-9)
    assert violation(w_star * (1.0 + 1e-6) + 1e-9, offsets, speed, limits, CFG) > 0.0


@settings(max_examples=60, deadline=None)
@given(st.lists(SLOT, min_size=1, max_size=6), st.floats(1.05, 4.0), st.floats(14.0, 26.0))
def test_wider_formations_turn_no_faster(slots_t: list[tuple[float, float, float]],
                                         scale: float, speed: float) -> None:
    offsets = np.array(slots_t)
    assume(float(np.max(np.hypot(offsets[:, 0], offsets[:, 1]))) > 1.0)
    narrow = max_formation_turn_rate(offsets, speed, LIMITS, CFG)
    wide = max_formation_turn_rate(offsets * scale, speed, LIMITS, CFG)
    assert wide <= narrow


def test_turn_rate_examples() -> None:
    speed = 18.0
    bank_rate = GRAVITY_MPS2 * math.tan(CFG.bank_fraction * LIMITS.roll_limit_rad) / speed
    alone = max_formation_turn_rate(np.zeros((0, 3)), speed, LIMITS, CFG)
    assert alone == pytest.approx(bank_rate)  # only the leader: the bank limit binds
    # A slot 60 m abeam, no spread rule: the inner slot's speed V - w r reaches ASPD_MIN +
    # margin first.
    wide_open = SlotConfig(max_speed_spread_mps=99.0)
    abeam = max_formation_turn_rate(np.array([[0.0, 60.0, 0.0]]), speed, LIMITS, wide_open)
    w_lo = (speed - (LIMITS.airspeed_min_mps + wide_open.speed_margin_mps)) / 60.0
    assert w_lo - bank_rate / 399.0 <= abeam <= w_lo
    # With the spread rule (20 m abeam), |V -+ w r| - V reaches the spread first.
    spread = max_formation_turn_rate(np.array([[0.0, 20.0, 0.0]]), speed, LIMITS, CFG)
    w_spread = CFG.max_speed_spread_mps / 20.0
    assert w_spread - bank_rate / 399.0 <= spread <= w_spread
    # Racetrack_ten's 4 m grid (+-8 m abeam, 4 m deep): the spread binds, ~0.6 / 8 rad/s.
    grid = np.array([[f, r, 0.0] for f in (0.0, -4.0) for r in (-8.0, -4.0, 0.0, 4.0, 8.0)])
    assert 0.06 < max_formation_turn_rate(grid, speed, LIMITS, CFG) <= 0.6 / 8.0
    # Too slow for the envelope even flying straight: the floor.
    assert max_formation_turn_rate(grid, 12.5, LIMITS, CFG) == 0.02


# -- the heading loop's lag --------------------------------------------------------------------

@pytest.mark.parametrize(("kp", "kd", "speed"), [(1.2, 0.6, 18.0), (1.6, 0.1, 18.0),
                                                 (1.6, 0.1, 25.0), (0.8, 0.0, 14.0)])
def test_heading_time_constant_matches_the_linear_heading_loop(kp: float, kd: float,
                                                               speed: float) -> None:
    """Bank = kp e - kd psi_dot and psi_dot = g tan(bank) / V: a small step in the heading
    command reaches 1 - 1/e of it after tau (the loop's equations solved each step by fixed
    point, not the closed form)."""
    tau = heading_time_constant_s(kp, kd, speed)
    assert tau == pytest.approx((speed + GRAVITY_MPS2 * kd) / (GRAVITY_MPS2 * kp))
    dt = 1e-3
    psi, cmd, t, psi_dot = 0.0, 0.01, 0.0, 0.0
    while psi < cmd * (1.0 - math.exp(-1.0)):
        for _ in range(60):
            bank = kp * (cmd - psi) - kd * psi_dot
            psi_dot = GRAVITY_MPS2 * math.tan(bank) / speed
        psi += psi_dot * dt
        t += dt
    assert t == pytest.approx(tau, rel=5e-3)
    # Slower aircraft and larger kp turn quicker; kd slows the loop.
    assert heading_time_constant_s(kp, kd, speed + 5.0) > tau
    assert heading_time_constant_s(2.0 * kp, kd, speed) < tau
    assert heading_time_constant_s(kp, kd + 0.1, speed) > tau


# -- slotless formations: freezing the converged shape ----------------------------------------

def test_slotless_shape_freezes_when_converged_or_when_the_leader_turns() -> None:
    leader_pos = np.array([0.0, 0.0, -300.0])
    own_pos = np.array([-3.0, 2.0, -300.0])  # 3 m behind, 2 m right of a north-flying leader
    north = np.array([18.0, 0.0, 0.0])
    # Converged: every heard pair within 5 % for 3 s freezes the present offset.
    f = SlotFollower()
    for k in range(70):  # 3.5 s at 20 Hz, pairs 2 % off
        t = 0.05 * k
        f.observe_leader(north, t, LIMITS)
        frozen = f.freeze_check(own_pos, leader_pos, north, np.array([0.02]), t)
        assert frozen == (t >= 3.0 - 1e-9)
    assert f.frozen_offset_frd is not None
    np.testing.assert_allclose(f.frozen_offset_frd, [-3.0, 2.0, 0.0], atol=1e-12)
    # Far from converged, but the leader turns (0.1 rad/s): freeze at once, in the leader's
    # frame of that moment (forward = its course).
    g = SlotFollower()
    frozen_at = None
    for k in range(40):
        t = 0.05 * k
        course = 0.1 * t
        vel = 18.0 * np.array([math.cos(course), math.sin(course), 0.0])
        g.observe_leader(vel, t, LIMITS)
        if g.freeze_check(own_pos, leader_pos, vel, np.array([0.4]), t):
            frozen_at = t
            break
    assert frozen_at is not None and frozen_at < 1.0  # the filter needs a few periods
    assert g.frozen_offset_frd is not None
    c, s = math.cos(0.1 * frozen_at), math.sin(0.1 * frozen_at)
    expected = np.array([c * -3.0 + s * 2.0, -s * -3.0 + c * 2.0, 0.0])
    np.testing.assert_allclose(g.frozen_offset_frd, expected, atol=1e-9)
    # Neither converged nor turning: no freeze.
    h = SlotFollower()
    for k in range(100):
        h.observe_leader(north, 0.05 * k, LIMITS)
        assert not h.freeze_check(own_pos, leader_pos, north, np.array([0.3]), 0.05 * k)
