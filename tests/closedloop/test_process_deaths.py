"""Processes that die (issue 11): real fsitl processes, killed or signalled, over loopback UDP.

- an agent SIGKILLed mid-flight (speedup): its vehicle enters FAILSAFE within 1.2 s of
  simulation time and says so by STATUSTEXT, the others keep clear of it, a restarted agent
  takes it back to GUIDED and into its slot;
- lockstep, an agent that dies: `fsitl run` ends with exit 1 and a line naming the sysid, the
  tlog frames cleanly to its last record and the report and plots are written; the fdm alone
  gives up after its --lockstep-timeout naming the silent sysid;
- the fdm SIGKILLed (at the end of that same flight, to start the processes once): every
  agent, the restarted one too, reports the lost vehicle within 3 s and exits 1;
- `fsitl run` stopped by SIGINT or SIGTERM: no child left after 3 s, exit 130;
- every long-running command, started with SIGINT ignored as a shell's background job is,
  stops on SIGINT as on SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M  # noqa: N812 - MAVLink's own spelling

from agent.slots import slot_offsets_frd
from gcs_tools.ports import free_udp_block, free_udp_port
from scenarios import load_scenario
from scenarios.frames import geodetic_to_local
from scenarios.links import MODE_FAILSAFE, MODE_GUIDED
from tests.closedloop.proc_tools import (
    FSITL,
    GcsListener,
    Lines,
    agent_pid_once_under_way,
    live_pids_with,
    spawn,
    stop_all,
    tlog_frames_cleanly,
    wait_bound,
    wait_until,
)

pytestmark = pytest.mark.closedloop

IDS = (1, 2, 3)
FS_WITHIN_S = 1.2  # simulated: FS_TIMEOUT_S 1 s + a control period + the next telemetry send
LOST_WITHIN_S = 3.0  # wall: the agents' watchdog (2.5 s) + one pass of their loop


def _agents(base: int, *, lockstep: bool, scenario: str = "paper_three_drones",
            ids: tuple[int, ...] = IDS) -> dict[int, subprocess.Popen[str]]:
    return {s: spawn([*FSITL, "agent", scenario, "--id", str(s), "--base-port", str(base),
                      *(["--lockstep"] if lockstep else [])]) for s in ids}


def _fdm(base: int, gcs_port: int, clock: list[str], scenario: str = "paper_three_drones",
         extra: tuple[str, ...] = ()) -> subprocess.Popen[str]:
    return spawn([*FSITL, "fdm", scenario, *clock, "--gcs", f"127.0.0.1:{gcs_port}",
                  "--agent-base-port", str(base), *extra])


def _all_guided(gcs: GcsListener, ids: tuple[int, ...] = IDS) -> bool:
    return all(gcs.snapshot(s).mode == MODE_GUIDED for s in ids)


# -- lockstep, an agent dies ---------------------------------------------------------------
def test_lockstep_fdm_names_the_silent_sysid_within_its_timeout() -> None:
    base = free_udp_block(len(IDS))
    gcs = GcsListener()
    agents = _agents(base, lockstep=True)
    procs = list(agents.values())
    timeout_s = 4.0
    try:
        wait_bound([base + s - 1 for s in IDS], procs)
        fdm = _fdm(base, gcs.port, ["--lockstep"], extra=("--lockstep-timeout", f"{timeout_s:g}"))
        procs.append(fdm)
        lines = Lines(fdm)
        wait_until(lambda: _all_guided(gcs) and gcs.snapshot(1).t_s > 2.0, 60.0,
                   "a lockstep flight under way")
        agents[2].kill()
        killed = time.monotonic()
        fdm.wait(timeout=timeout_s + 20)
        ended_s = time.monotonic() - killed
        out = lines.rest()
    finally:
        gcs.close()
        stop_all(procs)
    assert fdm.returncode == 1, out
    assert "from sysid 2 after" in out, out  # only the dead agent's vehicle is silent
    assert "sysid 1" not in out and "sysid 2, 3" not in out
    # the timeout counts from the tick the dead agent left unanswered
    assert ended_s <= timeout_s + 1.5, ended_s


def test_lockstep_run_with_a_dead_agent_exits_1_with_a_complete_log(tmp_path: Path) -> None:
    out_dir = tmp_path / "run"
    run = spawn([*FSITL, "run", "paper_three_drones", "--lockstep", "--duration", "200",
                 "--out", str(out_dir)])
    lines = Lines(run)
    procs = [run]
    scenario_yaml = str(out_dir / "scenario.yaml")
    tlog = out_dir / "flight.tlog"
    try:
        # about 4 s simulated (three vehicles stream ~22 kB per simulated second)
        agent2 = agent_pid_once_under_way(out_dir, 2, 90_000)
        os.kill(agent2, signal.SIGKILL)  # by its pid: the run's own agent 2
        killed = time.monotonic()
        # the flight stops at once (the run stops the fdm and the living agents)
        stop_s = wait_until(lambda: not live_pids_with(scenario_yaml), 10.0,
                            "the run's children gone")
        print(f"children gone {stop_s:.2f} s after agent 2 was killed")
        run.wait(timeout=120)  # then report and plots
        ended_s = time.monotonic() - killed
        out = lines.rest()
    finally:
        stop_all(procs)
    assert run.returncode == 1, out
    assert "agent2 (sysid 2) failed (killed by SIGKILL)" in out, out
    assert "agent1" not in out and "agent3" not in out, out  # the living are not blamed
    assert ended_s < 30.0  # the lockstep timeout
    records, last_us = tlog_frames_cleanly(tlog)
    assert last_us > 0
    assert records > 1000
    report = json.loads((out_dir / "report.json").read_text())
    assert report["scenario"] == "paper_three_drones"
    assert 3.0 < report["duration_s"] < 200.0
    assert (out_dir / "report.md").stat().st_size > 0
    assert sorted(p.name for p in out_dir.glob("*.png")), "no plots written"


# -- an agent dies mid-flight, outside lockstep, and is restarted ---------------------------
def _local(fix: tuple[float, float, float, float, float], home: object) -> np.ndarray:
    lla = np.array([[fix[0], fix[1], fix[2]]])
    return np.asarray(geodetic_to_local(lla, home)).reshape(3)  # type: ignore[arg-type]


def test_killed_agent_failsafe_restart_rejoins_then_fdm_killed(tmp_path: Path) -> None:
    sc = load_scenario("paper_turns")  # slots: a 4 m triangle; the first turn is at ~83 s
    base = free_udp_block(len(IDS))
    gcs = GcsListener()
    speedup = ["--speedup", "3"]
    agents = _agents(base, lockstep=False, scenario="paper_turns")
    lines = {s: Lines(p) for s, p in agents.items()}
    procs = list(agents.values())
    try:
        wait_bound([base + s - 1 for s in IDS], procs)
        fdm = _fdm(base, gcs.port, speedup, "paper_turns", ("--duration", "120"))
        procs.append(fdm)
        wait_until(lambda: _all_guided(gcs) and gcs.snapshot(2).t_s >= 15.0, 90.0,
                   "15 s of formation flight")
        agents[2].kill()
        t_kill = gcs.snapshot(2).t_s
        agents[2].wait(timeout=10)

        def failsafe_text() -> list[tuple[float, str]]:
            return [(t, x) for t, x in gcs.snapshot(2).texts if "FAILSAFE on" in x and t >= t_kill]

        wait_until(lambda: bool(failsafe_text()), 10.0, "STATUSTEXT FAILSAFE on from vehicle 2")
        t_fs = failsafe_text()[0][0]
        # the mode shows in the next HEARTBEAT (1 Hz)
        wait_until(lambda: gcs.snapshot(2).mode == MODE_FAILSAFE, 5.0,
                   "HEARTBEAT failsafe from vehicle 2 (PX4: AUTO / LOITER, CRITICAL)")
        # hold the failsafe ~6 s simulated, then restart the agent
        wait_until(lambda: gcs.snapshot(2).t_s >= t_kill + 6.0, 20.0, "6 s of failsafe")
        agents[2] = spawn([*FSITL, "agent", "paper_turns", "--id", "2", "--base-port", str(base)])
        lines[2] = Lines(agents[2])
        procs.append(agents[2])
        wait_until(lambda: gcs.snapshot(2).mode == MODE_GUIDED, 30.0,
                   "vehicle 2 GUIDED again")
        t_back = gcs.snapshot(2).t_s
        wait_until(lambda: gcs.snapshot(2).t_s >= t_back + 15.0, 60.0,
                   "15 s after the restart")
        seen = {s: gcs.snapshot(s) for s in IDS}

        # then the fdm dies: every agent (the restarted one too) reports its lost vehicle
        fdm.kill()
        killed = time.monotonic()
        reported: dict[int, float] = {}
        for s in IDS:  # the report is the line, read as the agent writes it
            lines[s].wait_for(f"agent {s}: vehicle heartbeat lost", 30.0)
            reported[s] = time.monotonic() - killed
        for p in agents.values():
            p.wait(timeout=30)  # the interpreter's teardown takes ~1 s on a loaded machine
        outputs = {s: lines[s].rest() for s in IDS}
    finally:
        gcs.close()
        stop_all(procs)
    assert t_fs - t_kill <= FS_WITHIN_S, (t_kill, t_fs)
    after = [x for t, x in seen[2].texts if t > t_fs]
    print(f"killed at {t_kill:.2f} s, failsafe at {t_fs:.2f} s, GUIDED again at {t_back:.2f} s; "
          f"vehicle 2 said {after}")
    assert any("FAILSAFE off" in x or "GUIDED" in x for x in after), after

    # positions of the three at common times
    times = sorted(set(seen[1].positions) & set(seen[2].positions) & set(seen[3].positions))
    t = np.array(times) * 1e-3
    pos = {s: np.array([_local(seen[s].positions[k], sc.home) for k in times]) for s in IDS}
    down = (t >= t_kill) & (t <= t_back)
    assert down.sum() > 50
    r_min = sc.apf.r_min_m
    for other in (1, 3):  # the others keep clear of the vehicle without its agent
        d = np.linalg.norm(pos[2][down] - pos[other][down], axis=1)
        assert d.min() > r_min, (other, d.min())
    # slot error of 2 in the leader's frame (course from the leader's velocity)
    offsets = slot_offsets_frd(sc)
    f, r = offsets[2][0], offsets[2][1]
    vel1 = np.array([seen[1].positions[k][3:5] for k in times])
    chi = np.arctan2(vel1[:, 1], vel1[:, 0])
    slot = pos[1][:, :2] + np.stack([f * np.cos(chi) - r * np.sin(chi),
                                     f * np.sin(chi) + r * np.cos(chi)], axis=1)
    err = np.linalg.norm(pos[2][:, :2] - slot, axis=1)
    late = t >= t_back + 8.0
    assert late.sum() > 50
    print(f"slot error of 2: before kill {err[t < t_kill][-1]:.2f} m, max while down "
          f"{err[down].max():.2f} m, 8-15 s after the restart max {err[late].max():.2f} m")
    assert err[late].max() < 1.0, err[late].max()

    print(f"fdm killed: agents reported it after {reported} s (wall)")
    for s, p in agents.items():
        assert p.returncode == 1, (s, p.returncode, outputs[s])
        assert "Traceback" not in outputs[s]
    assert max(reported.values()) <= LOST_WITHIN_S, reported


# -- signals --------------------------------------------------------------------------------
def _fake_vehicle_hello(port: int) -> socket.socket:
    """A vehicle's HEARTBEAT to an agent: it answers once its loop (and handler) runs."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, 0, 1,
                                     M.MAV_STATE_ACTIVE, 3).pack(mav)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        sock.sendto(hb, ("127.0.0.1", port))
        try:
            if sock.recv(65535):
                return sock
        except TimeoutError:
            continue
    sock.close()
    raise AssertionError("the agent never answered its vehicle")


COMMANDS = ("fdm", "agent", "record", "monitor", "mqtt-bridge")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_background_commands_stop_on_sigint_as_on_sigterm(tmp_path: Path, signum: int) -> None:
    """Every long-running command at once (one start-up wait for all), SIGINT ignored."""
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(60.0)
    agent_port = free_udp_port()
    with socket.socket() as tcp:  # a broker port nobody listens on: the bridge retries
        tcp.bind(("127.0.0.1", 0))
        broker = tcp.getsockname()[1]
    cmds = {
        "fdm": ["fdm", "--gcs", f"127.0.0.1:{gcs.getsockname()[1]}",
                "--agent-base-port", str(free_udp_block(3))],
        "agent": ["agent", "--id", "1", "--port", str(agent_port)],
        "record": ["record", str(tmp_path / "x.tlog"), "--listen", "127.0.0.1:0"],
        "monitor": ["monitor", "--listen", "127.0.0.1:0"],
        "mqtt-bridge": ["mqtt-bridge", "--listen", "127.0.0.1:0", "--broker",
                        f"127.0.0.1:{broker}"],
    }
    assert tuple(cmds) == COMMANDS
    procs = {name: spawn([*FSITL, *cmd], sigint_ignored=True) for name, cmd in cmds.items()}
    lines = {name: Lines(p) for name, p in procs.items()}
    held = [gcs]
    stopped_s: dict[str, float] = {}
    try:
        # each runs its loop, i.e. has installed its handlers
        assert gcs.recv(65535)  # the fdm streams
        held.append(_fake_vehicle_hello(agent_port))  # the agent answers its vehicle
        lines["mqtt-bridge"].wait_for("mqtt-bridge:", 60.0)
        lines["record"].wait_for("listening on", 60.0)
        lines["monitor"].wait_for("listening on", 60.0)
        for p in procs.values():
            p.send_signal(signum)
        sent = time.monotonic()
        for name, p in procs.items():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.1, sent + 10.0 - time.monotonic()))
            stopped_s[name] = time.monotonic() - sent
        outs = {name: lines[name].rest(1.0) for name in procs}
    finally:
        stop_all(list(procs.values()))
        for sock in held:
            sock.close()
    for name, p in procs.items():
        assert p.returncode == 0, (name, p.returncode, outs.get(name))
        assert "Traceback" not in outs[name], outs[name]
    assert max(stopped_s.values()) < 3.0, stopped_s


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_run_stops_every_child_within_3_s_no_orphan(tmp_path: Path, signum: int) -> None:
    out_dir = tmp_path / "run"
    # started like a shell's background job: SIGINT ignored, so it must install its own
    run = spawn([*FSITL, "run", "paper_three_drones", "--lockstep", "--duration", "300",
                 "--no-report", "--out", str(out_dir)], sigint_ignored=True)
    lines = Lines(run)
    scenario_yaml = str(out_dir / "scenario.yaml")
    tlog = out_dir / "flight.tlog"
    try:
        wait_until(lambda: tlog.exists() and tlog.stat().st_size > 20_000, 120.0,
                   "the flight under way")
        children = live_pids_with(scenario_yaml)
        assert len(children) == 4, children  # the fdm and three agents
        run.send_signal(signum)
        took_s = wait_until(lambda: not live_pids_with(scenario_yaml), 3.0,
                            "every child of the run gone")
        run.wait(timeout=60)
        out = lines.rest()
    finally:
        stop_all([run])
        for pid in live_pids_with(scenario_yaml):  # never leave ours behind, even on failure
            os.kill(pid, signal.SIGKILL)
    print(f"children gone {took_s:.2f} s after {signal.Signals(signum).name}")
    assert run.returncode == 130, out  # interrupted, as by Ctrl-C
    assert "Traceback" not in out, out
    records, _ = tlog_frames_cleanly(tlog)  # the recorder closed the log cleanly
    assert records > 100
