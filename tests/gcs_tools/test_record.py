"""fsitl record: in-process loop, SIGKILL survival (pymavlink + mavlogdump.py), bad input."""

from __future__ import annotations

import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from gcs_synth import heartbeat, pack
from pymavlink import mavutil

from gcs_tools.record import SimStamp, record_udp
from gcs_tools.tlog import TlogWriter, read_tlog
from scenarios.links import GCS_SYSID, parse_host_port, sim_time_us

REPO = Path(__file__).resolve().parents[2]


def _position(sysid: int, t_ms: int) -> bytes:
    return pack(sysid, lambda m: m.global_position_int_encode(
        t_ms, 300000000, 1200000000, 100000, 100000, 0, 0, 0, 0))


def _wait_for(pred: object, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def test_record_udp_sim_stamps_and_gcs_heartbeat(tmp_path: Path) -> None:
    out = tmp_path / "r.tlog"
    stop = threading.Event()
    bound: list[tuple[str, int]] = []
    writer = TlogWriter(out)
    th = threading.Thread(target=record_udp, args=("127.0.0.1", 0, writer, stop, "sim", 0.05,
                                                   bound.append))
    th.start()
    _wait_for(lambda: bound)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        tx.sendto(_position(3, 1500), bound[0])
        tx.sendto(heartbeat(3) + _position(3, 1600), bound[0])  # two packets, one datagram
        ready, _, _ = select.select([tx], [], [], 5.0)  # the recorder's GCS heartbeat
        assert ready
        reply = tx.recv(1024)
    _wait_for(lambda: writer.records >= 3)
    stop.set()
    th.join(5)
    writer.close()
    got = list(read_tlog(out))
    assert [m.get_type() for _, m in got] == ["GLOBAL_POSITION_INT", "HEARTBEAT",
                                               "GLOBAL_POSITION_INT"]
    assert [ts for ts, _ in got] == [sim_time_us(1.5), sim_time_us(1.5), sim_time_us(1.6)]
    assert reply[5] == GCS_SYSID


def test_sim_stamp_keeps_newest_time() -> None:
    s = SimStamp()
    assert s(_position(1, 2000)) == sim_time_us(2.0)
    assert s(_position(2, 1000)) == sim_time_us(2.0)  # never goes backwards
    assert s(b"garbage") == sim_time_us(2.0)


def _spawn(*args: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "gcs_tools", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_sigkill_loses_at_most_the_last_second(tmp_path: Path) -> None:
    out = tmp_path / "k.tlog"
    proc = _spawn("record", str(out), "--listen", "127.0.0.1:0")
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on" in line, line
        addr = line.split("listening on ")[1].split(",")[0]
        host, port = parse_host_port(addr)
        sent_at: list[float] = []
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            t0 = time.monotonic()
            k = 0
            while time.monotonic() - t0 < 2.5:
                tx.sendto(_position(1, k * 50), (host, port))
                sent_at.append(time.monotonic())
                k += 1
                time.sleep(0.02)  # pacing a 50 Hz sender, not waiting for a result
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    records = list(read_tlog(out))
    older = sum(1 for t in sent_at if t < killed_at - 1.1)
    assert len(records) >= older > 0
    # pymavlink's own tlog reader and mavlogdump.py read the same file
    mlog = mavutil.mavlink_connection(str(out))
    n = 0
    while mlog.recv_match(type="GLOBAL_POSITION_INT") is not None:
        n += 1
    assert n == len(records)
    dump = shutil.which("mavlogdump.py")
    assert dump is not None
    res = subprocess.run([sys.executable, dump, "--types", "GLOBAL_POSITION_INT", str(out)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    assert res.stdout.count("GLOBAL_POSITION_INT") == len(records)


def test_sigint_closes_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "i.tlog"
    proc = _spawn("record", str(out), "--listen", "127.0.0.1:0")
    assert proc.stdout is not None
    line = proc.stdout.readline()
    host, port = parse_host_port(line.split("listening on ")[1].split(",")[0])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.sendto(_position(2, 0), (host, port))
        _wait_for(lambda: out.stat().st_size > 0)  # synced within a second
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "1 packets written" in err
    assert len(list(read_tlog(out))) == 1


@pytest.mark.parametrize(("argv", "needle"), [
    (["--listen", "nonsense"], "HOST:PORT"),
    (["--listen", "127.0.0.1:70000"], "0..65535"),
])
def test_bad_listen_exits_2(tmp_path: Path, argv: list[str], needle: str) -> None:
    proc = _spawn("record", str(tmp_path / "x.tlog"), *argv)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert needle in err and "Traceback" not in err


def test_missing_directory_exits_2(tmp_path: Path) -> None:
    proc = _spawn("record", str(tmp_path / "nope" / "x.tlog"))
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "does not exist" in err
