"""The batch engine flies only the profiles it models (fsitl, generic): px4 and ardupilot are
refused with one line (exit 2 from `fsitl run`), never flown as something they are not."""

from __future__ import annotations

from pathlib import Path

import pytest

from batch.engine import BATCH_PROFILES, BatchConfig, BatchFlight, batch_refusal
from batch.stack import RunStack
from gcs_tools.cli import main
from scenarios import load_scenario
from scenarios.autopilots import PROFILES


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_batch_refuses_the_profiles_it_does_not_model(profile: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    why = batch_refusal(profile)
    assert why is not None and "--engine mavlink" in why
    sc = load_scenario("paper_three_drones")
    with pytest.raises(ValueError, match="batch engine flies the fsitl and generic"):
        BatchFlight(BatchConfig(sc, "improved", "velocity", 1.0, profile))
    with pytest.raises(ValueError, match="batch engine flies"):
        RunStack([sc], "improved", 1.0, autopilot=profile)
    rc = main(["run", "--engine", "batch", "--autopilot", profile, "--duration", "1",
               "--no-report", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.strip() == why


def test_the_others_fly() -> None:
    assert set(BATCH_PROFILES) | {"px4", "ardupilot"} == set(PROFILES)
    assert all(batch_refusal(p) is None for p in BATCH_PROFILES)
