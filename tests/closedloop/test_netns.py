"""Several hosts (issue 11): the fdm and the recorder on one host, the agents on another.

Two network namespaces made by this test, joined by a veth pair with a private /30
(10.200.0.1 the fdm's host, 10.200.0.2 the agents' host); nothing is routed anywhere else,
and both namespaces (with the veth pair) are deleted at teardown. Every address is given by
a flag, as on real machines (README "Running on several machines"):
  fdm host:    fsitl record flight.tlog --listen 10.200.0.1:G
               fsitl fdm --lockstep --bind 10.200.0.1 --gcs 10.200.0.1:G
                         --agent-host 10.200.0.2 --agent-base-port B
  agents host: fsitl agent --ids 1-3 --lockstep --listen 10.200.0.2 --base-port B
The paper scenario is flown 20 s simulated in lockstep; the tlog and the report are checked.
Skips, with the reason, where namespaces cannot be made (not root, no `ip`, no CAP_SYS_ADMIN).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from gcs_tools.ports import free_udp_block
from tests.closedloop.proc_tools import (
    FSITL,
    REPO_ROOT,
    Lines,
    flown_report,
    spawn,
    stop_all,
    tlog_frames_cleanly,
)

pytestmark = [pytest.mark.closedloop, pytest.mark.netns]

FDM_ADDR = "10.200.0.1"
AGENT_ADDR = "10.200.0.2"
PREFIX = 30
DURATION_S = 20.0


@dataclass(frozen=True)
class Hosts:
    fdm_ns: str
    agent_ns: str


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): cannot create network namespaces")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CAP_SYS_ADMIN); running as uid "
                    f"{os.geteuid()}")
    tag = f"{os.getpid() % 100000}"
    fdm_ns, agent_ns = f"fsitl-fdm-{tag}", f"fsitl-agt-{tag}"
    veth_fdm, veth_agent = f"fsf{tag}", f"fsa{tag}"  # interface names: <= 15 characters
    made: list[str] = []
    try:
        for ns in (fdm_ns, agent_ns):
            res = _ip("netns", "add", ns)
            if res.returncode != 0:
                pytest.skip(f"cannot create a network namespace: {res.stderr.strip()}")
            made.append(ns)
        steps = [
            ("link", "add", veth_fdm, "type", "veth", "peer", "name", veth_agent),
            ("link", "set", veth_fdm, "netns", fdm_ns),
            ("link", "set", veth_agent, "netns", agent_ns),
            ("-n", fdm_ns, "addr", "add", f"{FDM_ADDR}/{PREFIX}", "dev", veth_fdm),
            ("-n", agent_ns, "addr", "add", f"{AGENT_ADDR}/{PREFIX}", "dev", veth_agent),
            ("-n", fdm_ns, "link", "set", veth_fdm, "up"),
            ("-n", agent_ns, "link", "set", veth_agent, "up"),
            ("-n", fdm_ns, "link", "set", "lo", "up"),
            ("-n", agent_ns, "link", "set", "lo", "up"),
        ]
        for step in steps:
            res = _ip(*step)
            if res.returncode != 0:
                pytest.skip(f"cannot set up the veth pair (ip {' '.join(step)}): "
                            f"{res.stderr.strip()}")
        yield Hosts(fdm_ns, agent_ns)
    finally:
        # deleting a namespace deletes the veth end in it, and so the pair
        for ns in made:
            _ip("netns", "del", ns)
        if _ip("link", "show", veth_fdm).returncode == 0:  # never moved into a namespace
            _ip("link", "del", veth_fdm)


def test_paper_scenario_across_two_hosts_in_lockstep(hosts: Hosts, tmp_path: Path) -> None:
    base = free_udp_block(3)  # any port is free in a fresh namespace; chosen at run time anyway
    gcs_port = free_udp_block(1)
    tlog = tmp_path / "flight.tlog"
    procs: list[subprocess.Popen[str]] = []
    try:
        recorder = spawn([*FSITL, "record", str(tlog), "--listen", f"{FDM_ADDR}:{gcs_port}"],
                         netns=hosts.fdm_ns)
        procs.append(recorder)
        rec_lines = Lines(recorder)
        rec_lines.wait_for("listening on", 60.0)
        agents = spawn([*FSITL, "agent", "paper_three_drones", "--ids", "1-3", "--lockstep",
                        "--listen", AGENT_ADDR, "--base-port", str(base)], netns=hosts.agent_ns,
                       log=tmp_path / "agents.log")
        procs.append(agents)
        # the fdm resends a tick marker every 0.5 s until the agents answer: no need to wait
        # for them to bind first
        fdm = subprocess.run(
            ["ip", "netns", "exec", hosts.fdm_ns, *FSITL, "fdm", "paper_three_drones",
             "--lockstep", "--duration", f"{DURATION_S:g}", "--bind", FDM_ADDR,
             "--gcs", f"{FDM_ADDR}:{gcs_port}", "--agent-host", AGENT_ADDR,
             "--agent-base-port", str(base), "--lockstep-timeout", "60"],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=240)
        recorder.terminate()
        recorder.wait(timeout=15)
        rec_out = rec_lines.rest()
        agents.wait(timeout=30)  # they lose their vehicles when the fdm ends
    finally:
        stop_all(procs)
    agents_log = (tmp_path / "agents.log").read_text()
    assert fdm.returncode == 0, fdm.stdout + fdm.stderr + agents_log
    assert recorder.returncode == 0, rec_out
    assert "Traceback" not in agents_log, agents_log
    assert agents.returncode == 1 and "vehicle heartbeat lost" in agents_log, agents_log

    records, _ = tlog_frames_cleanly(tlog)
    assert records > 1000
    # every vehicle flown by its agent across the link, the whole flight
    report = flown_report(tlog, (1, 2, 3), DURATION_S)
    assert report["collisions"] == 0
    # the article's start has drones 2 and 3 at 1.98 m; the field separates them at once
    assert report["min_separation_m"] > 1.9
