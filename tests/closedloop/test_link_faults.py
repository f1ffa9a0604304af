"""Link faults on the agent -> vehicle links in a lockstep `fsitl run` (issue 11).

Loss, latency, duplication and reordering of every agent's setpoints, seeded: the same run
twice gives byte-identical tlogs, and the vehicles ignored and counted (SYS_STATUS
errors_count3) the setpoints that arrived older than the one applied.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from gcs_tools.tlog import read_tlog
from tests.closedloop.proc_tools import FSITL, REPO_ROOT

pytestmark = pytest.mark.closedloop

FAULTS = ["--link-loss", "0.2", "--link-latency-ms", "100", "--link-duplicate", "0.3",
          "--link-reorder-ms", "150"]


def _run(out: Path) -> bytes:
    proc = subprocess.run([*FSITL, "run", "paper_three_drones", "--lockstep", "--duration", "15",
                           *FAULTS, "--out", str(out), "--no-report"],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return (out / "flight.tlog").read_bytes()


def test_link_faults_are_deterministic_and_old_setpoints_counted(tmp_path: Path) -> None:
    first = _run(tmp_path / "a")
    assert _run(tmp_path / "b") == first
    ignored: dict[int, int] = {}
    for _, msg in read_tlog(tmp_path / "a" / "flight.tlog"):
        if msg.get_type() == "SYS_STATUS":
            ignored[msg.get_srcSystem()] = msg.errors_count3
    # 300 periods, 30 % sent twice and 150 ms of reordering: dozens arrive late per vehicle
    assert all(n > 20 for n in ignored.values()) and len(ignored) == 3, ignored
