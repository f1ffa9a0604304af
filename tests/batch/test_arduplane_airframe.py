"""vehicle.airframe arduplane: the batch engine flies it as the MAVLink lockstep fdm does,
byte for byte (as tests/batch/test_equivalence.py for the default airframe), and it is not
the default's flight. (Velocity output: the attitude-output equivalence case of
test_equivalence.py already fails at this branch's base, main 4987b0f.)"""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs_tools.run import RunConfig, fly
from scenarios import load_scenario
from scenarios.schema import Vehicle
from scenarios.variants import effective_scenario
from tests.batch.test_equivalence import _assert_same_flight

pytestmark = [pytest.mark.closedloop, pytest.mark.timeout(600)]


def test_both_engines_fly_the_arduplane_airframe_identically(tmp_path: Path) -> None:
    base = effective_scenario(load_scenario("paper_turns"), duration_s=8.0)
    sc = base.model_copy(update={"vehicle": Vehicle(airframe="arduplane")})
    tlogs = {}
    for engine in ("mavlink", "batch"):
        result = fly(RunConfig(scenario=sc, out_dir=tmp_path / engine, engine=engine,
                               output="velocity"))
        assert result.ok, f"{engine}: {result.failed} {result.reasons}"
        tlogs[engine] = result.tlog
    _assert_same_flight(tlogs["mavlink"], tlogs["batch"])
    default = fly(RunConfig(scenario=base, out_dir=tmp_path / "default", engine="batch",
                            output="velocity"))
    assert default.tlog.read_bytes() != tlogs["batch"].read_bytes()
