"""fdm test fixtures: an fdm subprocess on free loopback ports, and a pymavlink client.

Interface:
    MavClient(sock, sysid=255, compid=190)  .recv(timeout_s) / .wait(pred, timeout_s, what)
        .send(msg) (to the vehicle last heard) / .sim_time_s (latest time_boot_ms seen)
    FdmHandle: proc, gcs (MavClient on the GCS port), agents {sysid: MavClient}, stop()
    fdm (fixture, factory): fdm(scenario="paper_three_drones", *args, speedup=10) -> FdmHandle
    guided_agent(handle, sysid) -> MavClient   (heartbeat heard, then GUIDED)
    set_guided(client, sysid)
    mode_of(heartbeat) -> MODE_* | None   (decoded in the heartbeat's own encoding)
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from scenarios.links import MODE_GUIDED
from scenarios.mission_items import MissionItem, to_item_int_message
from scenarios.modes import decode_heartbeat, encoding_of

REPO_ROOT = Path(__file__).resolve().parents[2]
Message = Any  # pymavlink is untyped


def bind_block(n: int) -> tuple[int, list[socket.socket]]:
    """n consecutive bound loopback UDP sockets (agent ports are base + sysid - 1)."""
    for _ in range(100):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        base = int(probe.getsockname()[1])
        socks = [probe]
        try:
            for k in range(1, n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
        except OSError:
            for s in socks:
                s.close()
            continue
        return base, socks
    raise RuntimeError(f"no block of {n} consecutive free UDP ports")


class MavClient:
    """One UDP socket speaking MAVLink 2 to the vehicle(s) that send to it."""

    def __init__(self, sock: socket.socket, sysid: int = 255, compid: int = 190) -> None:
        self.sock = sock
        self.sock.settimeout(0.2)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.encoder = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.peers: dict[int, tuple[str, int]] = {}  # vehicle sysid -> its socket address
        self.sim_time_s = 0.0
        self.raw: list[bytes] = []  # every datagram, for byte-stream comparisons
        self._pending: list[Message] = []

    def recv(self, timeout_s: float = 5.0) -> Message | None:
        deadline = time.monotonic() + timeout_s
        while not self._pending:
            if time.monotonic() > deadline:
                return None
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            self.raw.append(data)
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                self.peers[msg.get_srcSystem()] = addr
                t_ms = getattr(msg, "time_boot_ms", None)
                if t_ms is not None and msg.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                    self.sim_time_s = max(self.sim_time_s, t_ms / 1000.0)
                self._pending.append(msg)
        return self._pending.pop(0)

    def wait(
        self, pred: Callable[[Message], bool], timeout_s: float = 10.0, what: str = "message"
    ) -> Message:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(max(0.01, deadline - time.monotonic()))
            if msg is not None and pred(msg):
                return msg
        raise AssertionError(f"timed out waiting for {what}")

    def wait_type(self, mtype: str, sysid: int | None = None, timeout_s: float = 10.0) -> Message:
        return self.wait(
            lambda m: m.get_type() == mtype and (sysid is None or m.get_srcSystem() == sysid),
            timeout_s, f"{mtype} from {sysid}",
        )  # fmt: skip

    def send(self, msg: Message, sysid: int | None = None) -> None:
        addr = self.peers[sysid] if sysid is not None else next(iter(self.peers.values()))
        self.sock.sendto(bytes(msg.pack(self.encoder)), addr)
        self.encoder.seq = (self.encoder.seq + 1) % 256

    def send_together(self, msgs: Sequence[Message], sysid: int) -> None:
        """Several frames in one datagram, as an agent sends a tick's requests with its
        answer."""
        frames = []
        for msg in msgs:
            frames.append(bytes(msg.pack(self.encoder)))
            self.encoder.seq = (self.encoder.seq + 1) % 256
        self.sock.sendto(b"".join(frames), self.peers[sysid])

    def send_raw(self, data: bytes, sysid: int) -> None:
        self.sock.sendto(data, self.peers[sysid])

    def command(self, sysid: int, command: int, *params: float) -> Message:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.send(mavlink2.MAVLink_command_long_message(sysid, 1, command, 0, *p), sysid)
        return self.wait(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == command
            and m.get_srcSystem() == sysid, 10.0, f"ack of {command}",
        )  # fmt: skip

    def upload_mission(self, sysid: int, items: Sequence[MissionItem],
                       timeout_s: float = 10.0) -> Message:
        """The GCS side of a mission upload (MISSION_COUNT, then each requested item); the
        vehicle's closing MISSION_ACK."""
        self.send(mavlink2.MAVLink_mission_count_message(sysid, 1, len(items), 0), sysid)
        while True:
            reply = self.wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK")
                              and m.get_srcSystem() == sysid, timeout_s, "mission request")
            if reply.get_type() == "MISSION_ACK":
                return reply
            self.send(to_item_int_message(items[reply.seq], sysid, 1), sysid)


def guided_agent(handle: FdmHandle, sysid: int) -> MavClient:
    """The agent-link client of ``sysid`` once its vehicle is heard, switched to GUIDED."""
    agent = handle.agents[sysid]
    agent.wait_type("HEARTBEAT", sysid)
    set_guided(agent, sysid)
    return agent


def set_guided(client: MavClient, sysid: int) -> None:
    """GUIDED in the encoding the vehicle's heartbeat names. PX4 enters OFFBOARD only with a
    recent setpoint: one is sent first, the vehicle's own velocity (it flies on as it was)."""
    hb = client.wait_type("HEARTBEAT", sysid)
    enc = encoding_of(hb.autopilot)
    assert enc is not None, hb
    if enc.px4:
        gpi = client.wait_type("GLOBAL_POSITION_INT", sysid)
        client.send(velocity_setpoint(sysid, gpi.time_boot_ms, gpi.vx / 100, gpi.vy / 100,
                                      gpi.vz / 100), sysid)
    ack = client.command(sysid, mavlink2.MAV_CMD_DO_SET_MODE, *enc.request(MODE_GUIDED))
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED


def mode_of(hb: Message) -> int | None:
    """fsitl's mode (scenarios.links MODE_*) of a HEARTBEAT, whatever its encoding."""
    return decode_heartbeat(hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status)


def velocity_setpoint(sysid: int, t_ms: int, vn: float, ve: float, vd: float) -> Message:
    mask = 0b0000_1100_0000_0111 | (7 << 6)  # ignore position, acceleration, yaw, yaw rate
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        t_ms, sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
    )


@dataclass
class FdmHandle:
    proc: subprocess.Popen[bytes]
    gcs: MavClient
    agents: dict[int, MavClient]
    log_path: Path

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        return int(self.proc.returncode)


def spawn_fdm(
    tmp_path: Path, scenario: str, args: tuple[str, ...], n: int, speedup: float | None
) -> FdmHandle:
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_sock.bind(("127.0.0.1", 0))
    base, agent_socks = bind_block(n)
    pace = ["--speedup", str(speedup)] if speedup else []
    cmd = [
        sys.executable, "-m", "fdm", scenario, "--gcs",
        f"127.0.0.1:{gcs_sock.getsockname()[1]}", "--agent-base-port", str(base), *pace, *args,
    ]  # fmt: skip
    log_path = tmp_path / f"fdm-{time.monotonic_ns()}.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    agents = {k + 1: MavClient(s, sysid=k + 1, compid=191) for k, s in enumerate(agent_socks)}
    return FdmHandle(proc, MavClient(gcs_sock), agents, log_path)


@pytest.fixture
def fdm(tmp_path: Path) -> Iterator[Callable[..., FdmHandle]]:
    started: list[FdmHandle] = []

    def start(
        scenario: str = "paper_three_drones", *args: str, n: int = 3,
        speedup: float | None = 10.0,
    ) -> FdmHandle:  # fmt: skip
        handle = spawn_fdm(tmp_path, scenario, args, n, speedup)
        started.append(handle)
        return handle

    yield start
    for h in started:
        h.stop()
        h.gcs.sock.close()
        for a in h.agents.values():
            a.sock.close()
