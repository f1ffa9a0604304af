"""The MQTT radio across hosts (issue 12): the broker and the fdm on one host, the agents in
two processes on another, hearing each other only through the broker.

The two network namespaces joined by a veth pair of tests/closedloop/test_netns.py
(10.200.0.1 the fdm's and the broker's host, 10.200.0.2 the agents'):
  fdm host:    mosquitto listening on 10.200.0.1:P
               fsitl record flight.tlog --listen 10.200.0.1:G
               fsitl fdm --lockstep --no-radio --bind 10.200.0.1 --gcs 10.200.0.1:G
                         --agent-host 10.200.0.2 --agent-base-port B
  agents host: fsitl agent --ids 1 ... --radio mqtt --broker 10.200.0.1:P
               fsitl agent --ids 2,3 ... --radio mqtt --broker 10.200.0.1:P
The fdm relays no neighbour state, so the formation holds only if the radio crosses the
link; in lockstep with no loss no agent may ever have to give up waiting for a neighbour.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from gcs_tools.ports import free_udp_block
from tests.closedloop.proc_tools import FSITL, REPO_ROOT, Lines, flown_report, spawn, stop_all
from tests.closedloop.test_netns import AGENT_ADDR, FDM_ADDR, Hosts, hosts  # noqa: F401
from tests.mosquitto import MOSQUITTO, Mosquitto

pytestmark = [pytest.mark.closedloop, pytest.mark.netns, pytest.mark.mqtt]
# the start's 1.98 m pair is separated within the first second (test_shipped_scenarios), and
# every period waits for the broker: 8 s (160 periods) shows both
DURATION_S = 8.0


def test_agents_on_another_host_hear_each_other_through_the_broker(
        hosts: Hosts, tmp_path: Path) -> None:  # noqa: F811 - the fixture
    if MOSQUITTO is None:
        pytest.fail("mosquitto is not installed: .ci/run installs it with apt-get")
    broker = Mosquitto(tmp_path, host=FDM_ADDR, netns=hosts.fdm_ns)
    base, gcs_port = free_udp_block(3), free_udp_block(1)
    tlog = tmp_path / "flight.tlog"
    procs: list[subprocess.Popen[str]] = []
    radio = ["--radio", "mqtt", "--broker", broker.address]
    try:
        broker.start(30.0)
        recorder = spawn([*FSITL, "record", str(tlog), "--listen", f"{FDM_ADDR}:{gcs_port}"],
                         netns=hosts.fdm_ns)
        procs.append(recorder)
        rec_lines = Lines(recorder)
        rec_lines.wait_for("listening on", 60.0)
        for ids in ("1", "2,3"):
            procs.append(spawn([*FSITL, "agent", "paper_three_drones", "--ids", ids,
                                "--lockstep", "--listen", AGENT_ADDR, "--base-port", str(base),
                                *radio], netns=hosts.agent_ns,
                               log=tmp_path / f"agents{ids}.log"))
        fdm = subprocess.run(
            ["ip", "netns", "exec", hosts.fdm_ns, *FSITL, "fdm", "paper_three_drones",
             "--lockstep", "--no-radio", "--duration", f"{DURATION_S:g}", "--bind", FDM_ADDR,
             "--gcs", f"{FDM_ADDR}:{gcs_port}", "--agent-host", AGENT_ADDR,
             "--agent-base-port", str(base), "--lockstep-timeout", "60"],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
        recorder.terminate()
        recorder.wait(timeout=15)
        rec_lines.rest()
    finally:
        stop_all(procs)
        broker.stop()
    logs = "\n".join(p.read_text() for p in sorted(tmp_path.glob("agents*.log")))
    assert fdm.returncode == 0, fdm.stdout + fdm.stderr + logs
    assert "Traceback" not in logs, logs
    assert "without waiting" not in logs, logs  # every neighbour's every tick came through
    report = flown_report(tlog, (1, 2, 3), DURATION_S)
    # without the radio the article's start (2 and 3 at 1.98 m) would not be separated
    assert report["collisions"] == 0 and report["min_separation_m"] > 1.9
