"""Fixtures shared by every test package."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

import scenarios  # noqa: F401 - before any test module loads numpy (scenarios/__init__.py)
from tests.mosquitto import MOSQUITTO, Mosquitto

if TYPE_CHECKING:
    from tests.flights import SharedFlights


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels() -> None:
    """numba's cache filled before any test starts an fdm or agent process (batch.kernels)."""
    from batch.kernels import compile_all

    compile_all()


@pytest.fixture
def mosquitto(tmp_path: Path) -> Iterator[Mosquitto]:
    """A real mosquitto on a free port with a temporary config (tests/mosquitto.py)."""
    if MOSQUITTO is None:
        pytest.fail("mosquitto is not installed: .ci/run installs it with apt-get")
    broker = Mosquitto(tmp_path)
    broker.start()
    try:
        yield broker
    finally:
        broker.stop()


@pytest.fixture(scope="session")
def shared_flights(tmp_path_factory: pytest.TempPathFactory) -> SharedFlights:
    """MAVLink lockstep flights flown once per session (tests/flights.py), by whichever
    pytest-xdist worker needs one first."""
    # imported here: gcs_tools.run costs ~1 s to import, and most sessions never fly
    from tests.flights import SharedFlights

    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return SharedFlights(tmp_path_factory.mktemp("shared-flights"))
    # the workers' base directories share their parent, the session's
    root = tmp_path_factory.getbasetemp().parent / "shared-flights"
    root.mkdir(exist_ok=True)
    return SharedFlights(root)
