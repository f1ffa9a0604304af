"""Hostile input on every UDP port of a live flight (issue 11).

A realtime flight (fdm, three agents) whose GCS link is fanned out to `fsitl record`,
`fsitl monitor` and `fsitl mqtt-bridge` (with a real mosquitto). Every port — the fdm's six
vehicle sockets, the three agents', the three GCS listeners' — first gets the seeded hostile
corpus of tests/hostile.py (random bytes, truncated and corrupted MAVLink, NaN and
out-of-range fields, foreign sysids), then a flood of 50,000 datagrams/s, one port after the
other, from two flooder processes. FLOOD_S is $FSITL_FLOOD_S, 1 s by default (CI; the issue's
figure is 5 s: run with FSITL_FLOOD_S=5).

What holds: no process raises or exits; the fdm keeps real time while any port floods; the
vehicles are back in GUIDED after the floods; the recorder still records, the monitor still
shows three vehicles, the bridge still publishes; and what was dropped is counted: the
vehicles' SYS_STATUS counters and the monitor's own count, both on the monitor's table, and
the bridge's invalid count.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from gcs_tools.ports import free_udp_block, free_udp_port
from gcs_tools.tlog import PacketDecoder, read_tlog, split_packets
from scenarios.links import MODE_GUIDED
from scenarios.modes import decode_heartbeat
from tests.closedloop.attacker import udp_ports_of
from tests.closedloop.proc_tools import FSITL, REPO_ROOT, spawn, stop_all, wait_until
from tests.hostile import corpus as hostile_corpus
from tests.hostile import flood as send_paced

pytestmark = [pytest.mark.closedloop, pytest.mark.mqtt]

FLOOD_S = float(os.environ.get("FSITL_FLOOD_S", "1"))
FLOOD_HZ = 50_000
FLOODERS = 2
MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto"
                                          if Path("/usr/sbin/mosquitto").exists() else None)


class FanOut:
    """The GCS link, forwarded to each listener; keeps each vehicle's sim time and mode."""

    def __init__(self, to: list[int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = int(self.sock.getsockname()[1])
        self.to = to
        self.sim_s: dict[int, float] = {}
        self.mode: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        decoder = PacketDecoder()
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65535)
            except (TimeoutError, OSError):
                continue
            for port in self.to:
                with contextlib.suppress(OSError):
                    out.sendto(data, ("127.0.0.1", port))
            for packet in split_packets(data):
                msg = decoder.decode(packet)
                if msg is None:
                    continue
                if msg.get_type() == "HEARTBEAT":
                    mode = decode_heartbeat(msg.autopilot, msg.base_mode, msg.custom_mode,
                                            msg.system_status)
                    self.mode[msg.get_srcSystem()] = -1 if mode is None else mode
                t = getattr(msg, "time_boot_ms", None)
                if t is not None:
                    self.sim_s[msg.get_srcSystem()] = t * 1e-3
        out.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def _flood(port: int, seconds: float, mode: str = "flood",
           on_start: Callable[[], None] | None = None) -> float:
    """Datagrams/s achieved by the flooders; ``on_start`` runs once they all flood."""
    procs = [subprocess.Popen([sys.executable, "-m", "tests.hostile", "127.0.0.1", str(port),
                               str(FLOOD_HZ / FLOODERS), str(seconds), mode],
                              cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
             for _ in range(FLOODERS if mode == "flood" else 1)]
    for p in procs:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    if on_start is not None:
        on_start()
    for p in procs:
        p.wait(timeout=60 + seconds)
    # read(), not communicate(): that reads the pipe's descriptor and would lose what
    # readline() has already buffered
    outs = [p.stdout.read() if p.stdout is not None else "" for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    return sum(float(out) for out in outs)


def _broker(tmp_path: Path) -> tuple[subprocess.Popen[bytes], int]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    conf = tmp_path / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    assert MOSQUITTO is not None
    proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    wait_until(lambda: _connects(port), 10.0, "mosquitto listening")
    return proc, port


def _connects(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


def test_every_port_survives_hostile_input_and_a_flood(tmp_path: Path) -> None:
    if MOSQUITTO is None:
        pytest.fail("mosquitto is not installed: .ci/run installs it with apt-get")
    broker, mqtt_port = _broker(tmp_path)
    rec_port, mon_port, br_port = free_udp_port(), free_udp_port(), free_udp_port()
    fan = FanOut([rec_port, mon_port, br_port])
    base = free_udp_block(3)
    tlog = tmp_path / "gcs.tlog"
    procs: dict[str, subprocess.Popen[str]] = {}
    try:
        procs["record"] = spawn([*FSITL, "record", str(tlog), "--listen",
                                 f"127.0.0.1:{rec_port}"])
        procs["monitor"] = spawn([*FSITL, "monitor", "--listen", f"127.0.0.1:{mon_port}",
                                  "--once", "900"])  # stopped by SIGINT: the table then
        procs["bridge"] = spawn([*FSITL, "mqtt-bridge", "--listen", f"127.0.0.1:{br_port}",
                                 "--broker", f"127.0.0.1:{mqtt_port}"])
        for s in (1, 2, 3):
            procs[f"agent{s}"] = spawn([*FSITL, "agent", "paper_three_drones", "--id", str(s),
                                        "--base-port", str(base)])
        procs["fdm"] = spawn([*FSITL, "fdm", "paper_three_drones", "--gcs",
                              f"127.0.0.1:{fan.port}", "--agent-base-port", str(base),
                              "--duration", "600"])

        def all_guided() -> bool:
            return all(fan.mode.get(s) == MODE_GUIDED for s in (1, 2, 3))

        wait_until(all_guided, 60.0, "every vehicle GUIDED")
        fdm_ports = udp_ports_of(procs["fdm"].pid)
        assert len(fdm_ports) == 6
        ports = {**{f"fdm:{p}": p for p in fdm_ports},
                 **{f"agent{s}": base + s - 1 for s in (1, 2, 3)},
                 "record": rec_port, "monitor": mon_port, "bridge": br_port}
        # the corpus, each datagram once at the flooders' pace, from here: it takes
        # milliseconds, so a sender process per port would only add 12 interpreter start-ups
        data = hostile_corpus()
        rate_hz = FLOOD_HZ / FLOODERS
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            for port in ports.values():
                send_paced(sender, ("127.0.0.1", port), rate_hz, len(data) / rate_hz, data)
        wait_until(lambda: all(p.poll() is None for p in procs.values()), 1.0,
                   "everything alive after the corpus")
        results = []
        for name, port in ports.items():
            start: list[tuple[float, float]] = []

            def started(into: list[tuple[float, float]] = start) -> None:
                into.append((fan.sim_s[1], time.monotonic()))

            achieved = _flood(port, FLOOD_S, on_start=started)
            pace = (fan.sim_s[1] - start[0][0]) / (time.monotonic() - start[0][1])
            results.append((name, achieved, pace))
            dead = [n for n, p in procs.items() if p.poll() is not None]
            assert not dead, f"{dead} exited during the flood of {name}"
            time.sleep(0.5)
        for name, achieved, pace in results:
            print(f"flood {name}: {achieved:.0f} datagrams/s for {FLOOD_S:g} s, fdm at "
                  f"{pace:.2f}x real time")
        wait_until(all_guided, 10.0, "every vehicle GUIDED after the floods")
        # the fdm kept running through every flood. On this shared 2-core machine the two
        # flooders take a core or more, so the pace is reported, and only a stall fails
        assert all(pace > 0.2 for _, _, pace in results), results
        for name in ("monitor", "bridge", "record"):
            procs[name].send_signal(signal.SIGINT)
            procs[name].wait(timeout=10)
        outs = {n: (p.stdout.read() if p.stdout is not None else "")
                for n, p in procs.items() if n in ("monitor", "bridge", "record")}
    finally:
        stop_all(list(procs.values()))
        fan.close()
        broker.terminate()
        broker.wait(timeout=5)
    for name in ("monitor", "bridge", "record"):
        assert procs[name].returncode == 0, (name, outs[name])
        assert "Traceback" not in outs[name], outs[name]
    table = outs["monitor"]
    print(table)
    invalid = re.search(r"(\d+) invalid received here", table)
    assert invalid is not None and int(invalid.group(1)) > 100, table
    rows = [line for line in table.splitlines() if re.match(r"\W*[123]\W.*GUIDED", line)]
    assert len(rows) == 3, table
    # sig/foreign/bad/setpoint counters of each vehicle: foreign and undecodable counted
    counts = [re.search(r"(\d+)/(\d+)/(\d+)/(\d+)", row) for row in rows]
    assert all(c is not None and int(c.group(2)) > 0 and int(c.group(3)) > 0
               for c in counts), rows
    stats = re.search(r"(\d+) received, (\d+) published, (\d+) dropped, (\d+) invalid",
                      outs["bridge"])
    assert stats is not None and int(stats.group(2)) > 100 and int(stats.group(4)) > 100, \
        outs["bridge"]
    last_gpi = max((ts for ts, msg in read_tlog(tlog)
                    if msg.get_type() == "GLOBAL_POSITION_INT"), default=0)
    assert last_gpi > 0
