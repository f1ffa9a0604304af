"""fdm.clock: pacing in speedup mode, no drift, lockstep never sleeps, exact sim time."""

from __future__ import annotations

import time

import pytest

from fdm.clock import Clock, ClockMode


class FakeWall:
    """A wall clock whose sleep always overshoots by a fixed amount (like a real OS)."""

    def __init__(self, oversleep_s: float = 0.0) -> None:
        self.now = 100.0
        self.oversleep_s = oversleep_s
        self.sleeps: list[float] = []

    def wall(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s + self.oversleep_s


def test_speedup_paces_wall_time_measured_with_monotonic() -> None:
    clock = Clock("speedup", speedup=10.0)
    start = time.monotonic()
    for _ in range(20):  # 1 s of simulation time
        clock.sleep_until_next(0.05)
        clock.advance(0.05)
    elapsed = time.monotonic() - start
    assert clock.sim_time_s == pytest.approx(1.0)
    assert 0.095 <= elapsed < 0.4  # 0.1 s ideal; lenient upper bound for a loaded machine


def test_absolute_schedule_does_not_accumulate_sleep_error() -> None:
    fake = FakeWall(oversleep_s=0.002)
    clock = Clock("realtime", wall=fake.wall, sleep=fake.sleep)
    for _ in range(1000):
        clock.sleep_until_next(0.01)
        clock.advance(0.01)
    # 1000 oversleeps of 2 ms would add 2 s if each sleep were relative; here only the last.
    assert fake.now - 100.0 == pytest.approx(10.0 + 0.002, abs=1e-6)
    assert clock.lag_s() == pytest.approx(0.002, abs=1e-6)


def test_falling_far_behind_reanchors_instead_of_racing() -> None:
    fake = FakeWall()
    clock = Clock("speedup", speedup=2.0, max_lag_s=1.0, wall=fake.wall, sleep=fake.sleep)
    clock.sleep_until_next(0.1)
    clock.advance(0.1)
    fake.now += 5.0  # process suspended
    assert clock.sleep_until_next(0.1) == 0.0
    clock.advance(0.1)
    slept = clock.sleep_until_next(0.1)
    assert slept == pytest.approx(0.05)  # back to normal pacing: 0.1 s sim / K=2


def test_lockstep_never_sleeps() -> None:
    fake = FakeWall()
    clock = Clock(ClockMode.LOCKSTEP, wall=fake.wall, sleep=fake.sleep)
    for _ in range(100):
        assert clock.sleep_until_next(0.05) == 0.0
        clock.advance(0.05)
    assert fake.sleeps == []
    assert clock.lockstep and clock.lag_s() == 0.0
    assert clock.sim_time_s == pytest.approx(5.0)


def test_sim_time_is_exact_integer_microseconds() -> None:
    clock = Clock("lockstep")
    for _ in range(100_000):
        clock.advance(0.01)
    assert clock.sim_time_us == 1_000_000_000
    assert clock.sim_time_s == 1000.0


def test_set_speedup_changes_pacing() -> None:
    fake = FakeWall()
    clock = Clock("speedup", speedup=1.0, wall=fake.wall, sleep=fake.sleep)
    clock.set_speedup(4.0)
    assert clock.sleep_until_next(1.0) == pytest.approx(0.25)


def test_bad_clock_arguments() -> None:
    with pytest.raises(ValueError, match="clock mode"):
        Clock("warp")
    with pytest.raises(ValueError, match="speedup"):
        Clock("speedup", speedup=0.0)
    with pytest.raises(ValueError, match="dt_s"):
        Clock("lockstep").advance(-1.0)
    assert Clock("realtime", speedup=5.0).speedup == 1.0
