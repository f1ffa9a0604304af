"""MAVProxy detects every fdm vehicle and reads the parameters the fdm serves.

How MAVProxy is driven robustly: it runs interactive (not --non-interactive, which ignores
stdin) with stdin a pipe; its input loop reads lines from the pipe, so the test types commands
once the output shows MAVProxy is ready for them, and EOF on stdin makes it quit. Parameter
download over MAVLink FTP is switched off (`--cmd "set param_ftp 0"`): the fdm serves the
plain parameter protocol (PARAM_REQUEST_LIST / READ), as the contract says. HOME, the working
directory and --state-basedir point at a tmp dir, so its logs and state land there.
The GCS link goes through a recording relay, whose copy of the fdm's PARAM_VALUE is the
reference value.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from gcs_tools.ports import free_udp_port

from .conftest import PAPER_SYSIDS, FdmProcess, GcsRelay, wait_until

pytestmark = [pytest.mark.interop, pytest.mark.timeout(120)]

MAVPROXY = shutil.which("mavproxy.py")


class Console:
    """MAVProxy's combined stdout/stderr, read by a thread; commands go to its stdin."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.proc = proc
        self._text = ""
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        # read1: whatever is there now; MAVProxy prints its prompt without a newline
        while chunk := self.proc.stdout.read1(4096):  # type: ignore[attr-defined]
            with self._lock:
                self._text += chunk.decode(errors="replace")

    @property
    def text(self) -> str:
        with self._lock:
            return self._text

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def wait_for(
        self, pattern: str, timeout_s: float, fdm: FdmProcess, start: int = 0
    ) -> re.Match[str]:
        """First match of pattern in the output after offset `start`; fails on timeout."""
        deadline = time.monotonic() + timeout_s
        while (m := re.search(pattern, self.text[start:])) is None:
            fdm.check_alive()
            if self.proc.poll() is not None:
                pytest.fail(f"MAVProxy exited ({self.proc.returncode}):\n{self.text[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"no /{pattern}/ within {timeout_s:.0f} s in MAVProxy output:\n"
                            f"{self.text[-3000:]}\nfdm output:\n{fdm.output()[-2000:]}")
            time.sleep(0.05)
        return m


@dataclass
class MavProxy:
    proc: subprocess.Popen[bytes]
    console: Console
    client_port: int  # where it listens for the vehicles (udpin)
    home: Path  # its HOME and state directory, under the test's tmp_path


def start_mavproxy(tmp_path: Path, stop_process: Callable[[subprocess.Popen[bytes]], None],
                   *args: str) -> MavProxy:
    """MAVProxy listening on a free port, its files kept in tmp_path, stopped at teardown."""
    assert MAVPROXY is not None
    client_port = free_udp_port()
    home = tmp_path / "mavproxy-home"
    home.mkdir()
    proc = subprocess.Popen(
        [MAVPROXY, f"--master=udpin:127.0.0.1:{client_port}", f"--state-basedir={home}",
         *args, "--cmd=set param_ftp 0"],
        cwd=home, env={**os.environ, "HOME": str(home)}, stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
    )
    stop_process(proc)
    return MavProxy(proc, Console(proc), client_port, home)


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py not on PATH")
def test_mavproxy_detects_vehicles_and_shows_parameter(
    tmp_path: Path,
    start_fdm: Callable[..., FdmProcess],
    make_relay: Callable[..., GcsRelay],
    stop_process: Callable[[subprocess.Popen[bytes]], None],
) -> None:
    mp = start_mavproxy(tmp_path, stop_process)
    proc, console, client_port, home = mp.proc, mp.console, mp.client_port, mp.home

    gcs_port = free_udp_port()
    relay = make_relay(gcs_port, client_port)
    fdm = start_fdm(gcs_port=gcs_port)

    for sysid in PAPER_SYSIDS:
        console.wait_for(rf"Detected vehicle {sysid}:1 on link", 30, fdm)

    # MAVProxy downloads vehicle 1's table by itself once the link is up
    received = console.wait_for(r"Received (\d+) parameters", 30, fdm)
    assert int(received.group(1)) >= 19  # the contract's parameter names, at least

    # ask for SPD_KP once more so the relay holds the fdm's PARAM_VALUE of it, then show it
    mark = len(console.text)
    console.send("param fetch SPD_KP")
    console.wait_for(r"SPD_KP = ", 10, fdm, start=mark)
    mark = len(console.text)
    console.send("param show SPD_KP")
    shown = console.wait_for(r"SPD_KP\s+(-?[0-9.]+(?:[eE][-+]?\d+)?)\s", 10, fdm, start=mark)

    served = [
        s.msg.param_value
        for s in relay.recent(1, "PARAM_VALUE")
        if s.msg.param_id.rstrip("\x00") == "SPD_KP"
    ]
    assert served, "the fdm sent no PARAM_VALUE for SPD_KP"
    assert float(shown.group(1)) == pytest.approx(served[-1], rel=1e-6)
    assert served[-1] > 0.0  # a real gain, not an empty slot

    # its own telemetry log went where we told it to
    wait_until(lambda: (home / "mav.tlog").exists(), 10, "MAVProxy's mav.tlog in tmp")
    proc.stdin.close()  # type: ignore[union-attr]  # EOF: MAVProxy's input loop stops
    deadline = time.monotonic() + 10
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert (home / "mav.tlog").stat().st_size > 0
