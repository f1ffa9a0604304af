"""fsitl monitor: state/neighbours in-process and ``--once`` against a scripted sender."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
from gcs_synth import SynthHome, heartbeat, pack
from rich.console import Console

from gcs_tools.monitor import MonitorState, build_table
from gcs_tools.tlog import PacketDecoder
from scenarios import frames
from scenarios.links import MODE_FAILSAFE, MODE_GUIDED, parse_host_port

REPO = Path(__file__).resolve().parents[2]
HOME = SynthHome()


def _vehicle_packets(sysid: int, east_m: float, mode: int) -> list[bytes]:
    lat, lon, alt = frames.local_to_geodetic(np.array([0.0, east_m, 100.0]), HOME)
    return [
        heartbeat(sysid, mode),
        pack(sysid, lambda m: m.global_position_int_encode(
            1000, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 100000, 0, 0, 0, 0)),
        pack(sysid, lambda m: m.vfr_hud_encode(17.5, 17.5, 90, 50, 100.0, 0.0)),
        pack(sysid, lambda m: m.attitude_encode(1000, 0.0, np.radians(3.0), np.radians(90.0),
                                                0, 0, 0)),
    ]


SCRIPT = [(1, 0.0, MODE_GUIDED), (2, 1.5, MODE_GUIDED), (3, 60.0, MODE_FAILSAFE)]


def test_state_and_table() -> None:
    state = MonitorState()
    dec = PacketDecoder()
    for sysid, east, mode in SCRIPT:
        for p in _vehicle_packets(sysid, east, mode):
            state.update(dec.decode(p), 10.0)
    near = state.neighbours()
    assert near[1][0] == 2 and abs(near[1][1] - 1.5) < 0.02
    assert near[3][0] == 2 and abs(near[3][1] - 58.5) < 0.05
    assert state.vehicles[3].failsafe and state.vehicles[3].mode_name == "FAILSAFE"
    console = Console(width=200, record=True)
    console.print(build_table(state, 10.5, 2.0))
    text = console.export_text()
    assert text.count("<r_min") == 2  # drones 1 and 2, not 3
    assert "GUIDED" in text and "17.5" in text


def test_once_against_scripted_sender() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs_tools", "monitor", "--listen", "127.0.0.1:0", "--once", "1.5"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    line = proc.stderr.readline()
    host, port = parse_host_port(line.split("listening on ")[1].strip())
    done = threading.Event()

    def sender() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            while not done.wait(0.1):  # a 10 Hz vehicle, until the monitor exits
                for sysid, east, mode in SCRIPT:
                    for p in _vehicle_packets(sysid, east, mode):
                        tx.sendto(p, (host, port))

    th = threading.Thread(target=sender)
    th.start()
    try:
        out, err = proc.communicate(timeout=30)
    finally:
        done.set()
        th.join()
    assert proc.returncode == 0, err
    rows = [ln for ln in out.splitlines() if ln.strip().startswith(("│", "|"))]
    sysids = [ln.strip("│| ").split()[0] for ln in rows]
    assert {"1", "2", "3"} <= set(sysids)
    assert out.count("<r_min") == 2
    assert "FAILSAFE" in out and "GUIDED" in out


def test_bad_once_exits_2() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    res = subprocess.run([sys.executable, "-m", "gcs_tools", "monitor", "--once", "-1"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "--once" in res.stderr and "Traceback" not in res.stderr
