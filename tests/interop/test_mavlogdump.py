"""pymavlink's mavlogdump.py reads a tlog recorded from the fdm's GCS link.

The test records the GCS link itself (conftest.GcsRelay as a plain listener) and writes the
standard tlog layout by hand: per packet an 8-byte big-endian count of microseconds since the
Unix epoch, then the raw MAVLink packet. Writing it here rather than through gcs_tools keeps
this a test of the fdm's packets and of the format, not of our own writer.
"""

from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_tools.ports import free_udp_port

from .conftest import PAPER_SYSIDS, FdmProcess, GcsRelay, wait_until

pytestmark = [pytest.mark.interop, pytest.mark.timeout(90)]

MAVLOGDUMP = shutil.which("mavlogdump.py")
HOME_LAT_DEG, HOME_LON_DEG = 30.0, 120.0  # paper_three_drones home


def _write_tlog(path: Path, datagrams: list[tuple[float, bytes]]) -> dict[int, int]:
    """Write every MAVLink packet of the datagrams; returns GLOBAL_POSITION_INT count by sysid."""
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    counts: dict[int, int] = {}
    with path.open("wb") as f:
        for wall_s, data in datagrams:
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                f.write(struct.pack(">Q", round(wall_s * 1e6)) + bytes(msg.get_msgbuf()))
                if msg.get_type() == "GLOBAL_POSITION_INT":
                    counts[msg.get_srcSystem()] = counts.get(msg.get_srcSystem(), 0) + 1
    return counts


def _dump(*args: str) -> str:
    assert MAVLOGDUMP is not None
    done = subprocess.run(
        [MAVLOGDUMP, *args], capture_output=True, text=True, timeout=30, check=False
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.skipif(MAVLOGDUMP is None, reason="mavlogdump.py not on PATH")
def test_mavlogdump_reads_gcs_tlog_with_all_sysids(
    tmp_path: Path,
    start_fdm: Callable[..., FdmProcess],
    make_relay: Callable[..., GcsRelay],
) -> None:
    gcs_port = free_udp_port()
    listener = make_relay(gcs_port)  # no client: record only
    fdm = start_fdm(gcs_port=gcs_port)

    def enough() -> bool:
        # a second of simulation from every vehicle: about ten positions each at 10 Hz
        latest = [listener.latest(s, "GLOBAL_POSITION_INT") for s in PAPER_SYSIDS]
        return all(seen is not None and seen.msg.time_boot_ms >= 1000 for seen in latest)

    wait_until(enough, 30, "1 s of GLOBAL_POSITION_INT from sysids 1, 2, 3", fdm)
    listener.close()
    tlog = tmp_path / "gcs.tlog"
    written = _write_tlog(tlog, list(listener.datagrams))
    assert set(written) == set(PAPER_SYSIDS)

    out = _dump("--types", "GLOBAL_POSITION_INT", "--show-source", str(tlog))
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert lines and all(": GLOBAL_POSITION_INT {" in ln for ln in lines), out[:2000]
    per_sysid: dict[int, list[dict[str, int]]] = {}
    for ln in lines:
        src = re.search(r"srcSystem=(\d+) srcComponent=(\d+)", ln)
        assert src is not None, ln
        assert src.group(2) == "1"
        fields = {k: int(v) for k, v in re.findall(r"(\w+) : (-?\d+)", ln)}
        per_sysid.setdefault(int(src.group(1)), []).append(fields)
    assert set(per_sysid) == set(PAPER_SYSIDS)
    # mavlogdump saw every position we recorded, no more, no less
    assert {s: len(v) for s, v in per_sysid.items()} == written
    for sysid, rows in per_sysid.items():
        times = [r["time_boot_ms"] for r in rows]
        assert times == sorted(times), f"sysid {sysid}: time_boot_ms goes backwards"
        for r in rows:
            # the paper's start is ~1 km N, ~4.3 km E of home: well within 0.1 degree
            assert abs(r["lat"] / 1e7 - HOME_LAT_DEG) < 0.1, r
            assert abs(r["lon"] / 1e7 - HOME_LON_DEG) < 0.1, r
            assert 480_000 < r["relative_alt"] < 520_000, r

    # the 8-byte header is read as the record's time: the first JSON timestamp is ours
    first = json.loads(_dump("--types", "GLOBAL_POSITION_INT", "--format", "json",
                             str(tlog)).splitlines()[0])
    first_gpi_wall_s = next(
        wall_s
        for wall_s, data in listener.datagrams
        if any(m.get_type() == "GLOBAL_POSITION_INT"
               for m in mavlink2.MAVLink(None).parse_buffer(data) or [])
    )
    assert first["meta"]["timestamp"] == pytest.approx(first_gpi_wall_s, abs=1e-5)
