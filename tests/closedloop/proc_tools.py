"""Helpers for the tests that start, signal and kill real fsitl processes (issue 11).

Everything found by process id or by a unique path in the command line, read from /proc:
no psutil, and never a broad name match that could touch a process the test did not start.
"""

from __future__ import annotations

import contextlib
import json
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from agent.process import Agent, AgentConfig, run_agents
from gcs_tools.tlog import PacketDecoder, packet_length, split_packets
from scenarios.modes import decode_heartbeat

REPO_ROOT = Path(__file__).resolve().parents[2]
FSITL = [sys.executable, "-m", "gcs_tools"]
_TS = struct.Struct(">Q")  # a tlog record's big-endian microseconds


def ignore_sigint() -> None:
    """preexec_fn: start the child as a non-interactive shell starts a background job."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def spawn(cmd: Sequence[str], *, sigint_ignored: bool = False, log: Path | None = None,
          netns: str | None = None) -> subprocess.Popen[str]:
    """A child with stdout and stderr merged into a pipe (or ``log``), in ``netns`` if given."""
    argv = [*(["ip", "netns", "exec", netns] if netns else []), *cmd]
    out: IO[Any] | int = open(log, "w") if log is not None else subprocess.PIPE  # noqa: SIM115
    try:
        return subprocess.Popen(argv, cwd=REPO_ROOT, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, text=True,
                                preexec_fn=ignore_sigint if sigint_ignored else None)
    finally:
        if log is not None and not isinstance(out, int):
            out.close()


class Lines:
    """The output lines of a child, read by a thread so a test can wait for one."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._stream = proc.stdout
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self._stream:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_for(self, text: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        for line in self.lines:
            if text in line:
                return line
        while True:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no line with {text!r} in {timeout_s:g} s: {self.lines}"
            try:
                got = self._queue.get(timeout=remaining)
            except queue.Empty:
                continue
            assert got is not None, f"output ended without {text!r}: {self.lines}"
            self.lines.append(got)
            if text in got:
                return got

    def rest(self, timeout_s: float = 5.0) -> str:
        """Everything, once the child has closed its output."""
        self._thread.join(timeout_s)
        while True:
            try:
                line = self._queue.get_nowait()
            except queue.Empty:
                break
            if line is not None:
                self.lines.append(line)
        return "\n".join(self.lines)


def live_pids_with(text: str, exclude: Sequence[int] = ()) -> dict[int, str]:
    """pid -> command line of every live (not zombie) process whose command line has ``text``."""
    found: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in exclude:
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue  # gone meanwhile
        if text in cmd and state not in ("Z", "X"):
            found[int(entry.name)] = cmd
    return found


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str,
               poll_s: float = 0.02) -> float:
    """Seconds it took for ``pred`` to hold; fails the test after ``timeout_s``."""
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout_s, f"timed out after {timeout_s:g} s: {what}"
        time.sleep(poll_s)
    return time.monotonic() - t0


def wait_bound(ports: Sequence[int], procs: Sequence[subprocess.Popen[str]],
               timeout_s: float = 60.0, host: str = "127.0.0.1") -> None:
    """Until every port is bound by someone (we cannot bind it) or a child has exited."""
    pending = set(ports)

    def bound() -> bool:
        for port in list(pending):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind((host, port))
                except OSError:
                    pending.discard(port)
        assert all(p.poll() is None for p in procs), "a child exited before binding"
        return not pending

    wait_until(bound, timeout_s, f"ports {sorted(pending)} bound", poll_s=0.05)


@dataclass
class VehicleSeen:
    t_s: float = -1.0  # the newest time_boot_ms heard from it
    mode: int | None = None  # scenarios.links MODE_*, decoded in the heartbeat's encoding
    modes: list[tuple[float, int | None]] = field(default_factory=list)  # (t, mode) changes
    texts: list[tuple[float, str]] = field(default_factory=list)
    positions: dict[int, tuple[float, float, float, float, float]] = field(default_factory=dict)


class GcsListener:
    """A ground station's socket: decodes the GCS link on a thread, keeps per-vehicle state."""

    def __init__(self, host: str = "127.0.0.1") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(0.1)
        self.port: int = self.sock.getsockname()[1]
        self.vehicles: dict[int, VehicleSeen] = {}
        self.datagrams = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        decoder = PacketDecoder()
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65535)
            except (TimeoutError, OSError):
                continue
            with self._lock:
                self.datagrams += 1
                for packet in split_packets(data):
                    msg = decoder.decode(packet)
                    if msg is not None:
                        self._add(msg)

    def _add(self, msg: Any) -> None:
        v = self.vehicles.setdefault(msg.get_srcSystem(), VehicleSeen())
        kind = msg.get_type()
        t_ms = getattr(msg, "time_boot_ms", None)
        if t_ms is not None:
            v.t_s = max(v.t_s, t_ms * 1e-3)
        if kind == "HEARTBEAT":
            mode = decode_heartbeat(msg.autopilot, msg.base_mode, msg.custom_mode,
                                    msg.system_status)
            if mode != v.mode:
                v.modes.append((v.t_s, mode))
            v.mode = mode
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            v.texts.append((v.t_s, text.rstrip("\x00")))
        elif kind == "GLOBAL_POSITION_INT":
            v.positions[msg.time_boot_ms] = (msg.lat * 1e-7, msg.lon * 1e-7,
                                             msg.relative_alt * 1e-3, msg.vx * 1e-2,
                                             msg.vy * 1e-2)

    def snapshot(self, sysid: int) -> VehicleSeen:
        with self._lock:
            v = self.vehicles.get(sysid, VehicleSeen())
            return VehicleSeen(v.t_s, v.mode, list(v.modes), list(v.texts),
                               dict(v.positions))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def agent_pid_once_under_way(out_dir: Path, sysid: int, tlog_bytes: int,
                             timeout_s: float = 120.0) -> int:
    """The pid of the agent process of ``sysid`` of the `fsitl run` writing to ``out_dir``,
    once its flight.tlog holds ``tlog_bytes`` (the flight under way)."""
    tlog = out_dir / "flight.tlog"
    wait_until(lambda: tlog.exists() and tlog.stat().st_size > tlog_bytes, timeout_s,
               "the flight under way")
    pids = [pid for pid, cmd in live_pids_with(str(out_dir / "scenario.yaml")).items()
            if "-m agent" in cmd and f"--id {sysid} " in cmd + " "]
    assert len(pids) == 1, pids
    return pids[0]


@contextlib.contextmanager
def agent_against_fdm(tmp_path: Path, gcs_port: int, speedup: float,
                      heartbeat_timeout_s: float) -> Iterator[Agent]:
    """The leader's agent of paper_three_drones flying in this process (its state open to
    the test) against an fdm process on free ports; 2 and 3 have no agent and hold. The fdm
    is stopped and the agent's thread joined on the way out."""
    from gcs_tools.ports import free_udp_block
    from scenarios import load_scenario

    scenario = load_scenario("paper_three_drones")
    base = free_udp_block(len(scenario.drone_ids))
    agent = Agent(AgentConfig(scenario, 1, port=base, heartbeat_timeout_s=heartbeat_timeout_s))
    log = (tmp_path / "fdm.log").open("wb")
    fdm = subprocess.Popen(
        [sys.executable, "-m", "fdm", "paper_three_drones", "--speedup", f"{speedup:g}",
         "--gcs", f"127.0.0.1:{gcs_port}", "--agent-base-port", str(base)],
        stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    flying = threading.Thread(target=run_agents, args=([agent], 30.0), daemon=True)
    flying.start()
    try:
        yield agent
    finally:
        fdm.terminate()
        fdm.wait(timeout=10)
        log.close()
        flying.join(timeout=heartbeat_timeout_s + 10.0)  # it stops on losing the fdm
    assert not flying.is_alive()


def tlog_frames_cleanly(path: Path) -> tuple[int, int]:
    """(records, last timestamp us) of a tlog; fails if any record is cut or unframed."""
    data = path.read_bytes()
    offset = records = last_us = 0
    while offset < len(data):
        n = packet_length(data, offset + _TS.size)
        assert n is not None, f"unframed bytes at offset {offset} of {len(data)}"
        assert offset + _TS.size + n <= len(data), f"record cut at offset {offset}"
        (last_us,) = _TS.unpack_from(data, offset)
        offset += _TS.size + n
        records += 1
    return records, last_us


def flown_report(tlog: Path, ids: Sequence[int], duration_s: float) -> dict[str, Any]:
    """`fsitl report --json` of a recorded flight, after checking from the tlog that every
    vehicle in ``ids`` went GUIDED (its agent flew it) and was heard to the flight's end."""
    from gcs_tools.tlog import read_tlog
    from scenarios.links import MODE_GUIDED
    from scenarios.modes import decode_heartbeat

    last_ms: dict[int, int] = {}
    guided: set[int] = set()
    for _ts, msg in read_tlog(tlog):
        s = msg.get_srcSystem()
        if msg.get_type() == "GLOBAL_POSITION_INT":
            last_ms[s] = max(last_ms.get(s, 0), msg.time_boot_ms)
        elif msg.get_type() == "HEARTBEAT" and decode_heartbeat(
                msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status) == MODE_GUIDED:
            guided.add(s)
    assert guided == set(ids)
    assert all(last_ms.get(s, 0) >= (duration_s - 0.5) * 1000 for s in ids), last_ms
    rep = subprocess.run([*FSITL, "report", str(tlog), "--scenario", "paper_three_drones",
                          "--json"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    report: dict[str, Any] = json.loads(rep.stdout)
    return report


def stop_all(procs: Sequence[subprocess.Popen[str]]) -> None:
    """Teardown: kill (by pid) whatever the test started and is still running."""
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=10)
        if p.stdout is not None:
            p.stdout.close()
