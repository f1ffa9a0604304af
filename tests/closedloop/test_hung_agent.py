"""A hung agent under lockstep `fsitl run` (issue 11): SIGSTOP, not death.

A stopped agent never exits, so only the fdm's lockstep timeout notices it. The run then
ends with exit 1 and a line naming the silent agent and sysid (and that it was stopped), the
fdm is not blamed, the tlog frames cleanly, and no child is left behind.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from tests.closedloop.proc_tools import (
    FSITL,
    Lines,
    agent_pid_once_under_way,
    live_pids_with,
    spawn,
    stop_all,
    tlog_frames_cleanly,
)

pytestmark = pytest.mark.closedloop

TIMEOUT_S = 4.0


def test_lockstep_run_names_a_stopped_agent(tmp_path: Path) -> None:
    out_dir = tmp_path / "run"
    run = spawn([*FSITL, "run", "paper_three_drones", "--lockstep", "--duration", "200",
                 "--lockstep-timeout", f"{TIMEOUT_S:g}", "--out", str(out_dir), "--no-report"])
    lines = Lines(run)
    scenario_yaml = str(out_dir / "scenario.yaml")
    tlog = out_dir / "flight.tlog"
    stopped: list[int] = []
    try:
        agent3 = agent_pid_once_under_way(out_dir, 3, 60_000)
        os.kill(agent3, signal.SIGSTOP)  # by its pid: the run's own agent 3
        stopped.append(agent3)
        hung = time.monotonic()
        run.wait(timeout=120)
        ended_s = time.monotonic() - hung
        out = lines.rest()
        assert not live_pids_with(scenario_yaml), "a child of the run is left"
    finally:
        for pid in stopped:  # by its pid, only if it is still the run's agent
            if pid in live_pids_with(scenario_yaml):
                os.kill(pid, signal.SIGKILL)
        stop_all([run])
    print(out)
    assert run.returncode == 1, out
    assert ("agent3 (sysid 3) failed (silent: no setpoint for t=" in out
            and "within the lockstep timeout; the process was stopped)" in out), out
    assert "fdm failed" not in out and "agent1" not in out and "agent2" not in out, out
    assert TIMEOUT_S <= ended_s < TIMEOUT_S + 20.0, ended_s
    records, last_us = tlog_frames_cleanly(tlog)
    assert records > 500 and last_us > 0

