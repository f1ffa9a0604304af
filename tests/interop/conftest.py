"""Interop fixtures: a real fdm subprocess on free loopback ports, and a recording UDP relay.

One concern: run `python3 -m fdm <scenario>` with its GCS link pointed at a port the test
owns, and tear it down (process group, by pid) in the fixture finalizer. Interface:
    (free ports: gcs_tools.ports.free_udp_port; held blocks: tests.fdm.conftest.bind_block)
    start_fdm(scenario="paper_three_drones", *extra_args) -> FdmProcess   (fixture, factory)
    GcsRelay(fdm_facing_port, client_port)   # fdm <-> third-party client, records every datagram
    wait_until(predicate, timeout_s, what, fdm=None)
Env FSITL_INTEROP_FDM_CMD replaces `python3 -m fdm` (e.g. an installed `fsitl fdm`).

The relay is how a test compares what a client (MAVSDK, MAVProxy) shows with what the fdm
actually sent: both ends are real, the relay only forwards and keeps the last 20 messages of
each (sysid, type) plus a timestamped copy of every datagram for a tlog.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_tools.ports import free_udp_port
from tests.fdm.conftest import bind_block

REPO_ROOT = Path(__file__).resolve().parents[2]
PAPER_SCENARIO = "paper_three_drones"
PAPER_SYSIDS = (1, 2, 3)
# The fdm command can be swapped (e.g. for an installed `fsitl fdm`); the rest of the
# command line follows the contract in docs/architecture.md.
FDM_CMD_ENV = "FSITL_INTEROP_FDM_CMD"
STARTUP_TIMEOUT_S = 20.0


@dataclass
class FdmProcess:
    proc: subprocess.Popen[bytes]
    gcs_port: int
    agent_base_port: int
    log_path: Path

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def check_alive(self) -> None:
        code = self.proc.poll()
        if code is not None:
            pytest.fail(f"fdm exited with code {code}; its output:\n{self.output()[-4000:]}")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is not None:
        return
    # the child leads its own session, so its process group is exactly what we started
    try:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=5)
    except (subprocess.TimeoutExpired, ProcessLookupError):
        pass
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)


def spawn(cmd: list[str], log_path: Path, **kwargs: object) -> subprocess.Popen[bytes]:
    """Start a child in its own session with stdout+stderr to log_path."""
    log = log_path.open("wb")
    try:
        return subprocess.Popen(  # type: ignore[call-overload, no-any-return]
            cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, **kwargs
        )
    finally:
        log.close()


@pytest.fixture
def start_fdm(tmp_path: Path) -> Iterator[Callable[..., FdmProcess]]:
    started: list[FdmProcess] = []
    sinks: list[socket.socket] = []

    def _start(
        scenario: str = PAPER_SCENARIO, *extra: str, gcs_port: int | None = None
    ) -> FdmProcess:
        gcs = gcs_port if gcs_port is not None else free_udp_port()
        # the agent links get sockets that stay bound and silent: no agent runs here, and
        # a bound port keeps ICMP "port unreachable" out of the fdm's sends
        agent_base, agent_socks = bind_block(len(PAPER_SYSIDS))
        sinks.extend(agent_socks)
        base_cmd = shlex.split(os.environ.get(FDM_CMD_ENV, "")) or [sys.executable, "-m", "fdm"]
        cmd = [
            *base_cmd,
            scenario,
            "--gcs",
            f"127.0.0.1:{gcs}",
            "--agent-base-port",
            str(agent_base),
            *extra,
        ]
        log_path = tmp_path / f"fdm-{len(started)}.log"
        proc = spawn(cmd, log_path, cwd=REPO_ROOT)
        fdm = FdmProcess(proc, gcs, agent_base, log_path)
        started.append(fdm)
        return fdm

    yield _start
    for fdm in started:
        _stop(fdm.proc)
    for sock in sinks:
        sock.close()


@pytest.fixture
def stop_process() -> Iterator[Callable[[subprocess.Popen[bytes]], None]]:
    """Register another child (a client) for teardown; returns the registrar."""
    procs: list[subprocess.Popen[bytes]] = []
    yield procs.append
    for proc in procs:
        # a client reading commands from a pipe (MAVProxy) quits on EOF but ignores SIGINT:
        # without this, _stop waited its whole 5 s before the SIGKILL
        if proc.stdin is not None and not proc.stdin.closed:
            with contextlib.suppress(OSError):
                proc.stdin.close()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=5)
        _stop(proc)


def wait_until(
    predicate: Callable[[], bool],
    timeout_s: float,
    what: str,
    fdm: FdmProcess | None = None,
    poll_s: float = 0.05,
) -> None:
    """Poll predicate until true; fail naming `what` (and the fdm's output) on timeout."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if fdm is not None:
            fdm.check_alive()
        if time.monotonic() > deadline:
            tail = f"\nfdm output:\n{fdm.output()[-3000:]}" if fdm is not None else ""
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}{tail}")
        time.sleep(poll_s)


@dataclass
class Seen:
    """A message the relay forwarded, with the monotonic wall time it passed."""

    wall_s: float
    msg: mavlink2.MAVLink_message


@dataclass
class GcsRelay:
    """UDP relay: fdm -> fdm_facing_port -> client_port, and client replies back.

    Each fdm source address (one per vehicle link) gets its own client-facing socket, so the
    client sees as many remote endpoints as it would with the fdm sending directly.
    If client_port is None the relay only records (a plain listener on the GCS port).
    """

    fdm_facing_port: int
    client_port: int | None = None
    datagrams: list[tuple[float, bytes]] = field(default_factory=list)  # (unix s, raw)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._recent: dict[tuple[int, str], deque[Seen]] = {}
        self._stop = threading.Event()
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(("127.0.0.1", self.fdm_facing_port))
        self._front.settimeout(0.05)
        self._back: dict[tuple[str, int], socket.socket] = {}
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._threads = [threading.Thread(target=self._pump_front, daemon=True)]
        self._threads[0].start()

    def _pump_front(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._front.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            with self._lock:
                self.datagrams.append((time.time(), data))
                for msg in self._parser.parse_buffer(data) or []:
                    if msg.get_type() != "BAD_DATA":
                        key = (msg.get_srcSystem(), msg.get_type())
                        self._recent.setdefault(key, deque(maxlen=20)).append(Seen(now, msg))
            if self.client_port is None:
                continue
            back = self._back.get(addr)
            if back is None:
                back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                back.bind(("127.0.0.1", 0))
                back.settimeout(0.05)
                self._back[addr] = back
                thread = threading.Thread(target=self._pump_back, args=(back, addr), daemon=True)
                self._threads.append(thread)
                thread.start()
            # client not listening yet: UDP drops, as on a real link
            with contextlib.suppress(OSError):
                back.sendto(data, ("127.0.0.1", self.client_port))

    def _pump_back(self, back: socket.socket, fdm_addr: tuple[str, int]) -> None:
        while not self._stop.is_set():
            try:
                data, _ = back.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                continue  # ICMP unreachable surfaced on this socket; keep relaying
            try:
                self._front.sendto(data, fdm_addr)
            except OSError:
                return

    def latest(self, sysid: int, msg_type: str) -> Seen | None:
        with self._lock:
            recent = self._recent.get((sysid, msg_type))
            return recent[-1] if recent else None

    def recent(self, sysid: int, msg_type: str) -> list[Seen]:
        """The last (up to 20) messages of this type from sysid, oldest first."""
        with self._lock:
            return list(self._recent.get((sysid, msg_type), ()))

    def sysids_with(self, msg_type: str) -> set[int]:
        with self._lock:
            return {s for (s, t) in self._recent if t == msg_type}

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2)
        self._front.close()
        for back in self._back.values():
            back.close()


@pytest.fixture
def make_relay() -> Iterator[Callable[..., GcsRelay]]:
    relays: list[GcsRelay] = []

    def _make(fdm_facing_port: int, client_port: int | None = None) -> GcsRelay:
        relay = GcsRelay(fdm_facing_port, client_port)
        relays.append(relay)
        return relay

    yield _make
    for relay in relays:
        relay.close()


@pytest.fixture
def sdk() -> Iterator[Any]:
    """A MAVSDK ground station (mavsdk 4.x, the in-process C++ core); skipped without it."""
    mavsdk = pytest.importorskip("mavsdk")
    instance = mavsdk.Mavsdk(
        mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    )
    # the C++ core logs every discovery at info level; keep the test output readable
    mavsdk.log_subscribe(lambda level, message, file, line: level < mavsdk.LogLevel.Warn)
    yield instance
    instance.destroy()
