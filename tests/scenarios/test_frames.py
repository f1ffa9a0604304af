"""Frame conversions: local <-> NED <-> WGS84 round trips to 1 mm over 10 km."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios import frames, load_scenario
from scenarios.schema import Home

HOME = Home(lat_deg=30.0, lon_deg=120.0, alt_m=0.0)


def _points() -> np.ndarray:
    rng = np.random.default_rng(7)
    p = rng.uniform(-10_000.0, 10_000.0, size=(500, 3))
    p[:, 2] = rng.uniform(0.0, 3000.0, size=500)
    return p


def test_local_ned_axes() -> None:
    ned = frames.local_to_ned([[1.0, 2.0, 3.0], [4.0, -5.0, -6.0]])
    assert ned.tolist() == [[1.0, 2.0, -3.0], [4.0, -5.0, 6.0]]
    assert frames.ned_to_local(ned).tolist() == [[1.0, 2.0, 3.0], [4.0, -5.0, -6.0]]


@pytest.mark.parametrize(
    "home", [HOME, Home(lat_deg=-45.0, lon_deg=-179.9, alt_m=120.0), Home(lat_deg=70.0,
                                                                          lon_deg=10.0)]
)
def test_geodetic_round_trip_10km(home: Home) -> None:
    p = _points()
    lla = frames.local_to_geodetic(p, home)
    assert lla.shape == p.shape
    back = frames.geodetic_to_local(lla, home)
    assert np.abs(back - p).max() < 1e-3


def test_paper_offsets_round_trip_and_direction() -> None:
    s = load_scenario("paper_three_drones")
    p = s.start_positions_m()
    lla = frames.local_to_geodetic(p, s.home)
    assert np.abs(frames.geodetic_to_local(lla, s.home) - p).max() < 1e-3
    # x north / y east: 1 km north is ~0.009 deg of latitude, 4.26 km east ~0.044 deg
    assert lla[0, 0] - s.home.lat_deg == pytest.approx(1037.5 / 110_850.0, rel=0.01)
    assert lla[0, 1] - s.home.lon_deg == pytest.approx(4263.4 / 96_490.0, rel=0.01)


def test_single_point_and_home_itself() -> None:
    lla = frames.local_to_geodetic([0.0, 0.0, 0.0], HOME)
    assert lla.shape == (3,)
    assert lla == pytest.approx([30.0, 120.0, 0.0], abs=1e-9)
    ned = frames.geodetic_to_ned([30.0, 120.0, 10.0], HOME)
    assert ned == pytest.approx([0.0, 0.0, -10.0], abs=1e-6)


def test_bad_shape_rejected() -> None:
    with pytest.raises(ValueError, match="shape"):
        frames.local_to_ned([1.0, 2.0])


def test_geodetic_conversions_give_pymap3d_bits() -> None:
    # the fast paths replay pymap3d's operations: they must give its very bits
    # (the lockstep tlogs depend on them), near home and far, at the centre (its branch)
    import pymap3d

    rng = np.random.default_rng(2)
    for trial in range(300):
        home = Home(lat_deg=float(rng.uniform(-89.0, 89.0)),
                    lon_deg=float(rng.uniform(-180.0, 180.0)), alt_m=float(rng.uniform(0, 3e3)))
        scale = [10.0, 1e3, 1e5, 1e6][trial % 4]
        ned = rng.uniform(-scale, scale, (int(rng.integers(1, 40)), 3))
        lat, lon, alt = pymap3d.ned2geodetic(ned[:, 0], ned[:, 1], ned[:, 2], home.lat_deg,
                                             home.lon_deg, home.alt_m)
        expected = np.stack([lat, lon, alt], axis=-1)
        assert frames.ned_to_geodetic(ned, home).tobytes() == expected.tobytes(), trial
        # and back: geodetic_to_ned replays pymap3d.geodetic2ned
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt, home.lat_deg, home.lon_deg, home.alt_m)
        back = np.stack([n, e, d], axis=-1)
        assert frames.geodetic_to_ned(expected, home).tobytes() == back.tobytes(), trial


def test_wrap_pi_paths_give_the_formula_bits() -> None:
    # below 64 elements cached pi arrays, above a range check that skips np.mod: both must
    # give pi - mod(pi - x, 2 pi) exactly, wraps, boundaries, signed zeros and NaN included
    rng = np.random.default_rng(3)
    specials = [np.pi, -np.pi, 0.0, -0.0, np.nextafter(-np.pi, 0.0), 3 * np.pi, np.nan]
    for trial in range(400):
        n = int(rng.integers(1, 200))
        x = rng.uniform(-10.0, 10.0, n) * (1.0 if trial % 2 else 0.3)
        m = rng.random(n) < 0.1
        x[m] = rng.choice(specials, int(m.sum()))
        with np.errstate(invalid="ignore"):
            expected = np.pi - np.mod(np.pi - x, 2.0 * np.pi)
            assert frames.wrap_pi(x).tobytes() == expected.tobytes(), trial
            out = x.copy()
            frames.wrap_pi_array(out, np.full(n, np.pi), 2.0 * np.pi, out=out)
            assert out.tobytes() == expected.tobytes(), trial
