"""MAVLink 2 signing under attack (issue 11): real `fsitl run` flights, a real attacker process.

The signed agents fly the paper scenario in lockstep twice: alone, and while
tests/closedloop/attacker.py sends that fdm unsigned, wrongly signed and replayed setpoints,
PARAM_SETs, disarm and mode commands and mission clears on every one of its ports. The
vehicles' positions in the two tlogs are identical, every vehicle counted refusals in
SYS_STATUS errors_comm and said so once by STATUSTEXT, and the key was on no command line.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from gcs_tools.tlog import read_tlog
from tests.closedloop.attacker import udp_ports_of
from tests.closedloop.proc_tools import FSITL, REPO_ROOT, live_pids_with, wait_until

pytestmark = pytest.mark.closedloop

DURATION_S = "30"


def _can_sniff() -> str | None:
    try:
        socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(3)).close()
    except (OSError, AttributeError) as err:
        return f"capturing the agents' frames for replay needs CAP_NET_RAW: {err}"
    return None


def _fly(out: Path, key_file: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*FSITL, "run", "paper_three_drones", "--lockstep", "--duration", DURATION_S,
         "--signing-key-file", str(key_file), "--out", str(out), "--no-report"],
        cwd=REPO_ROOT, stdout=(out.parent / f"{out.name}.out").open("wb"),
        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _log(out: Path) -> tuple[dict[tuple[int, int], tuple[int, ...]], dict[int, int],
                             dict[int, list[str]]]:
    """Positions by (sysid, time_boot_ms), max SYS_STATUS errors_comm, STATUSTEXTs."""
    positions: dict[tuple[int, int], tuple[int, ...]] = {}
    refused: dict[int, int] = {}
    texts: dict[int, list[str]] = {}
    for _, msg in read_tlog(out / "flight.tlog"):
        sysid = msg.get_srcSystem()
        kind = msg.get_type()
        if kind == "GLOBAL_POSITION_INT":
            positions[(sysid, msg.time_boot_ms)] = (msg.lat, msg.lon, msg.alt, msg.vx, msg.vy,
                                                    msg.vz, msg.hdg)
        elif kind == "SYS_STATUS":
            refused[sysid] = max(refused.get(sysid, 0), msg.errors_comm)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            texts.setdefault(sysid, []).append(text)
    return positions, refused, texts


def test_attacker_changes_nothing_in_a_signed_lockstep_flight(tmp_path: Path) -> None:
    why = _can_sniff()
    if why is not None:
        pytest.skip(why)
    key = os.urandom(32)
    key_file = tmp_path / "key"
    key_file.write_text(key.hex())
    key_file.chmod(0o600)

    ref = _fly(tmp_path / "ref", key_file)
    assert ref.wait(timeout=600) == 0, (tmp_path / "ref.out").read_text()

    out = tmp_path / "attacked"
    run = _fly(out, key_file)
    stats_path = tmp_path / "attack.json"
    attacker: subprocess.Popen[bytes] | None = None
    try:
        scenario_yaml = str(out / "scenario.yaml")

        def fdm_pids() -> list[int]:
            return [pid for pid, cmd in live_pids_with(scenario_yaml).items() if "-m fdm" in cmd]

        wait_until(lambda: len(fdm_pids()) == 1, 120.0, "the run's fdm started")
        (fdm_pid,) = fdm_pids()
        wait_until(lambda: len(udp_ports_of(fdm_pid)) == 6, 60.0, "the fdm's six sockets")
        children = live_pids_with(scenario_yaml)
        assert len(children) == 4, children  # fdm and three agents
        for pid in [*children, run.pid]:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            assert key.hex().encode() not in cmdline, f"the key is on {pid}'s command line"
        attacker = subprocess.Popen(
            [sys.executable, "-m", "tests.closedloop.attacker", "--pid", str(fdm_pid),
             "--stats", str(stats_path)],
            cwd=REPO_ROOT, env={**os.environ, "FSITL_ATTACK_KEY": key.hex()},
            stdout=(tmp_path / "attacker.out").open("wb"), stderr=subprocess.STDOUT)
        assert run.wait(timeout=900) == 0, (tmp_path / "attacked.out").read_text()
    finally:
        if attacker is not None:
            attacker.send_signal(signal.SIGTERM)
            attacker.wait(timeout=10)
        if run.poll() is None:
            run.kill()
            run.wait()
    assert attacker.returncode == 0, (tmp_path / "attacker.out").read_text()
    stats = json.loads(stats_path.read_text())
    print("attack:", stats)
    assert len(stats["ports"]) == 6  # two links per vehicle
    sent = stats["sent"]
    for kind in ("unsigned", "wrong_key", "replayed_capture", "replayed_resigned",
                 "stale_stream"):
        assert sent[kind] > 100, (kind, sent)

    ref_pos, ref_refused, _ = _log(tmp_path / "ref")
    pos, refused, texts = _log(out)
    assert len(ref_pos) >= 3 * 30 * 10  # GLOBAL_POSITION_INT at 10 Hz on the GCS link
    assert pos == ref_pos  # the same flight, to the last bit of every position
    assert ref_refused == {1: 0, 2: 0, 3: 0}
    for sysid in (1, 2, 3):
        assert refused[sysid] > 100, refused
        said = [t for t in texts.get(sysid, []) if t.startswith("Signing: refused")]
        assert len(said) == 1, texts.get(sysid)
        assert not any("Disarmed" in t or "Rejected" in t or "Mode HOLD" in t
                       for t in texts.get(sysid, [])), texts[sysid]
