"""`fsitl validate`: OK lines for good scenarios, one line per error and exit 2 for bad ones."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gcs_tools.cli import main

REPO = Path(__file__).resolve().parents[2]

BAD = """name: bad
duration_s: 10
home: {lat_deg: 30.0, lon_deg: 120.0}
drones:
  - {id: 1, role: leader, start: {x_m: 0, y_m: 0, alt_m: 100}}
  - {id: 2, role: follower, start: {x_m: 0, y_m: 4, alt_m: nope}}
route: [{x_m: 0, y_m: 0, alt_m: 100}, {x_m: 100, y_m: 0, alt_m: 100}]
apf: {r_min_m: 5}
"""


def test_default_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate"]) == 0
    assert capsys.readouterr().out.startswith("OK paper_three_drones")


def test_all_shipped(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", "--all"]) == 0
    lines = capsys.readouterr().out.splitlines()
    from scenarios import shipped_scenarios

    assert len(lines) == len(shipped_scenarios()) >= 8
    assert all(line.startswith("OK ") for line in lines)


def test_bad_file_one_line_per_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(BAD, encoding="utf-8")
    assert main(["validate", str(bad), "paper_obstacle"]) == 2
    out = capsys.readouterr()
    assert out.out.strip() == "OK paper_obstacle (paper_obstacle: 3 drones, 120 s)"
    assert out.err.splitlines() == [
        f"{bad}: drones.1.start.alt_m: Input should be a valid number",
        f"{bad}: apf.r_min_m: must be less than desired_distance_m (4.0)",
    ]


def test_unknown_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", "no_such_scenario"]) == 2
    assert "no_such_scenario: no such file or shipped scenario" in capsys.readouterr().err


def test_subprocess_exit_code_and_no_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n", encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_tools", "validate", str(bad)],
        capture_output=True, text=True, cwd=REPO, timeout=60, check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert f"{bad}: line 2, column 1: YAML syntax error" in proc.stderr
