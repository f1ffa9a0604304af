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
