"""`fsitl airframe-check` against ArduPlane SITL (../shared/ardupilot): a reduced sequence
(a roll step and the turn at the bank limit) through both, its table and JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from gcs_tools.airframe_check import SHORT_SEQUENCE, check
from tests.closedloop.test_ardupilot import AP_DIR, CANDIDATES

pytestmark = [
    pytest.mark.closedloop, pytest.mark.ardupilot,
    pytest.mark.skipif(AP_DIR is None, reason="no ArduPlane SITL binary: looked for "
                       + ", ".join(str(d / "arduplane") for d in CANDIDATES)),
]


def test_short_check_against_arduplane(tmp_path: Path) -> None:
    assert AP_DIR is not None
    doc = check(AP_DIR / "arduplane", AP_DIR / "plane.parm", tmp_path, "default",
                seq=SHORT_SEQUENCE, speedup=8.0, plots=False)
    table = (tmp_path / "airframe-check.md").read_text()
    assert "| turn at 40 deg: rate_dps |" in table
    saved = json.loads((tmp_path / "airframe-check.json").read_text())
    for side in ("fsitl", "ardupilot"):
        assert saved[side] and all(math.isfinite(v) for v in saved[side].values()), side
    # fsitl's turn is coordinated: g tan(phi) / V within a few %
    assert doc["fsitl"]["turn at 40 deg: rate / (g tan(phi)/V)"] == pytest.approx(1.0, abs=0.03)
    # ArduPlane banked where it was told to, and turned the way it was banked
    assert doc["ardupilot"]["turn at 40 deg: bank_deg"] == pytest.approx(40.0, abs=3.0)
    assert doc["ardupilot"]["turn at 40 deg: rate_dps"] > 5.0
