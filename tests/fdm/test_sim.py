"""The fdm's flight behaviour and clock over loopback UDP: tracking, limits, failsafe, lockstep.

Settling criteria come from fdm.analysis.analyse_loops (the linearized loops at cruise) with a
stated margin, since the simulated plant is nonlinear (bank saturation, speed-dependent gains).
"""

from __future__ import annotations

import math
import selectors
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm.analysis import analyse_loops
from fdm.loops import TABLE2_GAINS
from scenarios.links import MODE_FAILSAFE, MODE_GUIDED

from .conftest import (
    REPO_ROOT,
    FdmHandle,
    MavClient,
    bind_block,
    guided_agent,
    mode_of,
    set_guided,
    velocity_setpoint,
)

M = mavlink2
Start = Callable[..., FdmHandle]
SETTLING_MARGIN = 1.5  # nonlinear plant vs the linear prediction: allow 50 % more


def _settling(loop: str) -> float:
    return next(r.settling_time_s for r in analyse_loops(TABLE2_GAINS) if r.loop == loop)


def _ang_err_deg(a_rad: float, b_rad: float) -> float:
    return abs(math.degrees((a_rad - b_rad + math.pi) % (2 * math.pi) - math.pi))


def _track(
    agent: MavClient, sysid: int, sp: Callable[[int], object],
    commanded: Callable[[object], bool], inside: Callable[[object], bool], band_type: str,
    sim_s: float,
) -> tuple[float, float]:  # fmt: skip
    """Stream setpoints (one per GLOBAL_POSITION_INT) and time the response.

    Returns (t_cmd, t_settled): t_cmd is the first NAV_CONTROLLER_OUTPUT showing the command
    in force (so client lag does not count), t_settled the start of the last entry into the
    `inside` band of a message that stayed inside it for 3 s of simulated time.
    """
    t_cmd: float | None = None
    t_in: float | None = None
    deadline: float | None = None
    while deadline is None or agent.sim_time_s < deadline:
        msg = agent.wait(
            lambda m: m.get_srcSystem() == sysid and m.get_type() in
            ("GLOBAL_POSITION_INT", "NAV_CONTROLLER_OUTPUT", "ATTITUDE"), 10.0,
        )  # fmt: skip
        mtype = msg.get_type()
        if mtype == "GLOBAL_POSITION_INT":
            agent.send(sp(msg.time_boot_ms), sysid)
        if mtype == "NAV_CONTROLLER_OUTPUT":
            if t_cmd is None and commanded(msg):
                t_cmd = agent.sim_time_s
                deadline = t_cmd + sim_s
            continue
        if t_cmd is None or not hasattr(msg, "time_boot_ms"):
            continue
        t = msg.time_boot_ms / 1000.0
        if inside(msg):
            t_in = t if t_in is None else t_in
            if t - t_in >= 3.0:
                return t_cmd, t_in
        elif mtype == band_type:
            t_in = None
    raise AssertionError(f"not settled within {sim_s} s of simulated time")


def test_velocity_setpoints_turn_to_heading_and_speed(fdm: Start) -> None:
    # computed before engaging: a PX4 vehicle left without setpoints fails safe to HOLD
    budget = SETTLING_MARGIN * max(_settling("yaw"), _settling("speed"))
    h = fdm(speedup=20.0)
    agent = guided_agent(h, 1)
    heading = math.radians(45.0 + 40.0)
    speed = 21.0
    vn, ve = speed * math.cos(heading), speed * math.sin(heading)

    def commanded(m: Any) -> bool:  # a pymavlink message (untyped)
        return bool(abs(m.nav_bearing - 85) <= 1 and abs(m.aspd_error) > 1.0)

    def inside_velocity(m: object) -> bool:
        if m.get_type() != "GLOBAL_POSITION_INT":  # type: ignore[attr-defined]
            return True
        hdg = math.radians(m.hdg / 100.0)  # type: ignore[attr-defined]
        v = math.hypot(m.vx, m.vy) / 100.0  # type: ignore[attr-defined]
        return _ang_err_deg(hdg, heading) < 2.0 and abs(v - speed) < 0.4

    t_cmd, t_in = _track(agent, 1, lambda t: velocity_setpoint(1, t, vn, ve, 0.0), commanded,
                         inside_velocity, "GLOBAL_POSITION_INT", budget + 3.0)
    assert t_in - t_cmd <= budget


def test_attitude_setpoint_rolls_to_bank(fdm: Start) -> None:
    budget = SETTLING_MARGIN * _settling("roll") + 0.1  # + one telemetry period
    h = fdm()
    agent = guided_agent(h, 2)
    roll = math.radians(25.0)
    q = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]

    def sp(t_ms: int) -> object:
        return M.MAVLink_set_attitude_target_message(t_ms, 2, 1, 0b111, q, 0, 0, 0, 0.6)

    def commanded(m: Any) -> bool:  # a pymavlink message (untyped)
        return bool(abs(m.nav_roll - 25.0) < 0.5)

    def inside_roll(m: object) -> bool:
        if m.get_type() != "ATTITUDE":  # type: ignore[attr-defined]
            return True
        return abs(math.degrees(m.roll - roll)) < 1.0  # type: ignore[attr-defined]

    t_cmd, t_in = _track(agent, 2, sp, commanded, inside_roll, "ATTITUDE", budget + 3.0)
    assert t_in - t_cmd <= budget


def test_speed_limit_holds(fdm: Start) -> None:
    h = fdm(speedup=20.0)
    agent = guided_agent(h, 1)
    top = 0.0
    t_end = agent.sim_time_s + 25.0
    while agent.sim_time_s < t_end:
        msg = agent.wait(lambda m: m.get_type() in ("GLOBAL_POSITION_INT", "VFR_HUD"), 10.0)
        if msg.get_type() == "VFR_HUD":
            top = max(top, msg.airspeed)
        else:
            agent.send(velocity_setpoint(1, msg.time_boot_ms, 42.4, 42.4, 0.0), 1)  # 60 m/s
    assert 24.0 < top <= 25.0 + 0.05  # ASPD_MAX


def test_set_gain_changes_behaviour(fdm: Start) -> None:
    h = fdm()
    agent = h.agents[1]
    agent.wait_type("HEARTBEAT", 1)
    for name in (b"YAW_KP", b"YAW_KI", b"YAW_KD"):
        agent.send(M.MAVLink_param_set_message(1, 1, name, 0.0, M.MAV_PARAM_TYPE_REAL32), 1)
        assert agent.wait_type("PARAM_VALUE", 1).param_value == 0.0
    set_guided(agent, 1)
    heading = math.radians(45.0 + 90.0)

    def max_bank_deg(seconds: float) -> float:
        """Stream the 135 deg heading setpoint for ``seconds`` of sim time; the largest bank."""
        bank = 0.0
        t_end = agent.sim_time_s + seconds
        while agent.sim_time_s < t_end:
            msg = agent.wait(lambda m: m.get_type() in ("GLOBAL_POSITION_INT", "ATTITUDE"), 10.0)
            if msg.get_type() == "ATTITUDE":
                bank = max(bank, abs(math.degrees(msg.roll)))
            else:
                v_n, v_e = 18 * math.cos(heading), 18 * math.sin(heading)
                agent.send(velocity_setpoint(1, msg.time_boot_ms, v_n, v_e, 0.0), 1)
        return bank

    assert max_bank_deg(3.0) < 1.0  # yaw loop off: a heading error commands no bank
    agent.send(M.MAVLink_param_set_message(1, 1, b"YAW_KP", 1.2, M.MAV_PARAM_TYPE_REAL32), 1)
    agent.wait_type("PARAM_VALUE", 1)
    assert max_bank_deg(3.0) > 20.0  # gain restored: the same error banks it hard


@pytest.mark.parametrize("autopilot", ["fsitl", "generic"])
def test_failsafe_and_recovery(fdm: Start, autopilot: str) -> None:
    """The stream lost: a failsafe hold, CRITICAL. fsitl (default, PX4's conventions):
    reported as AUTO / LOITER, it leaves OFFBOARD, and only a new OFFBOARD request with the
    stream back ends it;
    generic: still guided (custom_mode FAILSAFE), the next setpoint resumes it."""
    h = fdm("paper_three_drones", "--autopilot", autopilot)
    agent = guided_agent(h, 3)
    last_sp = 0.0
    t_end = agent.sim_time_s + 2.0
    while agent.sim_time_s < t_end:
        msg = agent.wait_type("GLOBAL_POSITION_INT", 3)
        agent.send(velocity_setpoint(3, msg.time_boot_ms, 12.7, 12.7, 0.0), 3)
        last_sp = agent.sim_time_s
    text = agent.wait(lambda m: m.get_type() == "STATUSTEXT" and "FAILSAFE on" in m.text, 10.0)
    assert text.severity == M.MAV_SEVERITY_CRITICAL
    delay = agent.sim_time_s - last_sp
    assert 0.9 <= delay <= 1.2 + 1e-9, delay  # float sums of 0.05 s ticks
    hb = agent.wait(lambda m: m.get_type() == "HEARTBEAT", 10.0)
    assert mode_of(hb) == MODE_FAILSAFE and hb.system_status == M.MAV_STATE_CRITICAL
    if autopilot == "fsitl":
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.custom_mode == (3 << 24) | (4 << 16)
    else:
        assert hb.custom_mode == MODE_FAILSAFE
        assert hb.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    # holding altitude while the stream is gone
    alt0 = agent.wait_type("GLOBAL_POSITION_INT", 3).relative_alt / 1e3
    t_end = agent.sim_time_s + 5.0
    while agent.sim_time_s < t_end:
        msg = agent.wait_type("GLOBAL_POSITION_INT", 3)
        assert abs(msg.relative_alt / 1e3 - alt0) < 3.0
    agent.send(velocity_setpoint(3, msg.time_boot_ms, 12.7, 12.7, 0.0), 3)
    if autopilot == "fsitl":
        # the stream alone does not end a PX4 failsafe: the next heartbeat still holds
        hb = agent.wait(lambda m: m.get_type() == "HEARTBEAT", 10.0)
        assert mode_of(hb) == MODE_FAILSAFE
        set_guided(agent, 3)  # a setpoint, then OFFBOARD (what fsitl's agent does)
    agent.wait(lambda m: m.get_type() == "STATUSTEXT" and "FAILSAFE off" in m.text, 10.0)
    hb = agent.wait(lambda m: m.get_type() == "HEARTBEAT", 10.0)
    assert mode_of(hb) == MODE_GUIDED and hb.system_status == M.MAV_STATE_ACTIVE


def _scripted_answer(sysid: int, t_ms: int) -> M.MAVLink_message:
    turn = 0.3 * sysid * math.sin(t_ms / 1000.0)
    return velocity_setpoint(sysid, t_ms, 18 * math.cos(0.8 + turn),
                             18 * math.sin(0.8 + turn), 0.2)


def _lockstep_run(tmp_path: object, seconds: float, late_repeats: bool = False) -> bytes:
    """One lockstep fdm run answered by a scripted client; returns the GCS byte stream.
    ``late_repeats``: after every 10th answer the client also sends its previous answer
    again, as a loaded agent host answering a resent marker would, late."""
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.setblocking(False)
    base, socks = bind_block(3)
    cmd = [sys.executable, "-m", "fdm", "paper_three_drones", "--lockstep", "--duration",
           str(seconds), "--gcs", f"127.0.0.1:{gcs.getsockname()[1]}", "--agent-base-port",
           str(base), "--lockstep-timeout", "20"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stderr=subprocess.PIPE)
    sel = selectors.DefaultSelector()
    clients = {k + 1: MavClient(s, sysid=k + 1, compid=191) for k, s in enumerate(socks)}
    for sysid, c in clients.items():
        c.sock.setblocking(False)
        sel.register(c.sock, selectors.EVENT_READ, sysid)
    sel.register(gcs, selectors.EVENT_READ, 0)
    stream = bytearray()
    guided: set[int] = set()
    try:
        while proc.poll() is None:
            for key, _ in sel.select(0.2):
                if key.data == 0:
                    with_data = True
                    while with_data:
                        try:
                            stream += gcs.recv(65535)
                        except BlockingIOError:
                            with_data = False
                    continue
                sysid = key.data
                c = clients[sysid]
                while True:
                    try:
                        data, addr = c.sock.recvfrom(65535)
                    except BlockingIOError:
                        break
                    c.peers[sysid] = addr
                    for msg in c.parser.parse_buffer(data) or []:
                        if msg.get_type() != "SYSTEM_TIME" or msg.get_srcSystem() != sysid:
                            continue
                        t = msg.time_boot_ms
                        answer = [_scripted_answer(sysid, t)]
                        if sysid not in guided:
                            # the generic request (GUIDED_ENABLED) after the setpoint:
                            # OFFBOARD on the default PX4 vehicle. In the answer's datagram,
                            # as the agents send it: a later datagram may be read before or
                            # after the tick ends, depending on wall time
                            guided.add(sysid)
                            answer.append(M.MAVLink_set_mode_message(
                                sysid, M.MAV_MODE_FLAG_GUIDED_ENABLED, 0))
                        c.send_together(answer, sysid)
                        if late_repeats and t >= 100 and t % 500 == 0:
                            c.send(_scripted_answer(sysid, t - 50), sysid)
        time.sleep(0.05)
        with_data = True
        while with_data:
            try:
                stream += gcs.recv(65535)
            except BlockingIOError:
                with_data = False
        assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        if proc.stderr:
            proc.stderr.close()
        sel.close()
        gcs.close()
        for c in clients.values():
            c.sock.close()
    return bytes(stream)


def test_lockstep_is_deterministic(tmp_path: object) -> None:
    a = _lockstep_run(tmp_path, 4.0)
    b = _lockstep_run(tmp_path, 4.0)
    assert len(a) > 10_000
    assert a == b
    parser = M.MAVLink(None)
    msgs = parser.parse_buffer(a) or []
    modes = {mode_of(m) for m in msgs if m.get_type() == "HEARTBEAT"}
    assert MODE_GUIDED in modes  # the scripted agents really flew it
    last = max(m.time_boot_ms for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert last >= 3900


def test_a_late_repeated_answer_leaves_a_lockstep_flight_unchanged(tmp_path: object) -> None:
    """A setpoint stamped with a tick already answered (a resent marker answered again, sent
    late by a loaded host) is not the answer to the current tick and is not counted: the GCS
    stream is byte for byte the flight without it. Before, it set the answer back (a 0.5 s
    wait for a resent marker) and counted a rejected setpoint in SYS_STATUS."""
    plain = _lockstep_run(tmp_path, 3.0)
    repeated = _lockstep_run(tmp_path, 3.0, late_repeats=True)
    assert len(plain) > 5_000
    assert repeated == plain


def test_lockstep_timeout_names_silent_sysids() -> None:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    base, socks = bind_block(3)
    try:
        res = subprocess.run(
            [sys.executable, "-m", "fdm", "--lockstep", "--lockstep-timeout", "1", "--gcs",
             f"127.0.0.1:{gcs.getsockname()[1]}", "--agent-base-port", str(base)],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=30,
        )  # fmt: skip
    finally:
        gcs.close()
        for s in socks:
            s.close()
    assert res.returncode == 1
    assert "sysid 1, 2, 3" in res.stderr and "Traceback" not in res.stderr


def test_lockstep_wait_keeps_answered_agents_alive(fdm: Start) -> None:
    """While the fdm waits for a slow host, an agent that answered still hears its vehicle
    (HEARTBEAT keepalives, no resent marker), so its 2.5 s lost-vehicle watchdog stays quiet."""
    h = fdm("paper_three_drones", "--lockstep", "--lockstep-timeout", "20", speedup=None)
    a1 = h.agents[1]
    marker = a1.wait_type("SYSTEM_TIME", 1, 15.0)
    a1.send(velocity_setpoint(1, marker.time_boot_ms, 18.0, 0.0, 0.0), 1)
    heard: list[tuple[float, str]] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.5:  # agents 2 and 3 stay silent: the tick cannot end
        msg = a1.recv(0.2)
        if msg is not None and msg.get_srcSystem() == 1:
            heard.append((time.monotonic() - t0, msg.get_type()))
    beats = [t for t, kind in heard if kind == "HEARTBEAT"]
    assert len(beats) >= 3, heard
    gaps = [b - a for a, b in zip([0.0, *beats], [*beats, 2.5], strict=True)]
    assert max(gaps) < 1.0, beats  # never a second without word
    assert all(kind != "SYSTEM_TIME" for _, kind in heard), heard  # it already answered
    assert a1.sim_time_s == pytest.approx(marker.time_boot_ms / 1000.0)  # time did not move


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_exits_cleanly(fdm: Start, sig: int) -> None:
    h = fdm(speedup=None)
    h.gcs.wait_type("HEARTBEAT")
    h.proc.send_signal(sig)
    assert h.proc.wait(timeout=10) == 0
    assert "Traceback" not in h.output()
