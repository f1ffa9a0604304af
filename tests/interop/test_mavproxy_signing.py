"""MAVProxy and a signing fdm (issue 11): with the key it can change a parameter, without not.

The fdm gets the key MAVProxy derives from a passphrase (SHA-256 of it, as its signing module
does) in a 0600 key file. MAVProxy first sets a parameter unsigned: the vehicle refuses it
(the value it serves stays, SYS_STATUS errors_comm counts the refusal, one STATUSTEXT says
so). Then `signing setup PASSPHRASE` (which also sends SETUP_SIGNING, refused as well: the
key is set on the fdm's command line) makes MAVProxy sign, and the same `param set` lands.
"""

from __future__ import annotations

import hashlib
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from gcs_tools.ports import free_udp_port

from .conftest import FdmProcess, GcsRelay, wait_until
from .test_mavproxy import MAVPROXY, start_mavproxy

pytestmark = [pytest.mark.interop, pytest.mark.timeout(120)]

PASSPHRASE = "fsitl-issue-11"


def _served(relay: GcsRelay, name: str) -> list[float]:
    return [s.msg.param_value for s in relay.recent(1, "PARAM_VALUE")
            if s.msg.param_id.rstrip("\x00") == name]


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py not on PATH")
def test_mavproxy_changes_a_parameter_only_when_signing(
    tmp_path: Path,
    start_fdm: Callable[..., FdmProcess],
    make_relay: Callable[..., GcsRelay],
    stop_process: Callable[[subprocess.Popen[bytes]], None],
) -> None:
    assert MAVPROXY is not None
    key_file = tmp_path / "signing.key"
    key_file.write_text(hashlib.sha256(PASSPHRASE.encode()).hexdigest() + "\n")
    key_file.chmod(0o600)
    mp = start_mavproxy(tmp_path, stop_process)
    console, client_port = mp.console, mp.client_port
    gcs_port = free_udp_port()
    relay = make_relay(gcs_port, client_port)
    fdm = start_fdm("paper_three_drones", "--signing-key-file", str(key_file),
                    gcs_port=gcs_port)
    console.wait_for(r"Detected vehicle 1:1 on link", 30, fdm)
    console.wait_for(r"Received (\d+) parameters", 30, fdm)  # reads need no signature

    def fetch(name: str) -> float:
        mark = len(relay.recent(1, "PARAM_VALUE"))
        console.send(f"param fetch {name}")
        wait_until(lambda: len(relay.recent(1, "PARAM_VALUE")) > mark or (
            mark == 20 and bool(_served(relay, name))), 10, f"PARAM_VALUE {name}", fdm)
        return _served(relay, name)[-1]

    before = fetch("ASPD_MAX")
    assert before != pytest.approx(27.5)

    def refused() -> int:
        status = relay.recent(1, "SYS_STATUS")
        return status[-1].msg.errors_comm if status else -1

    # MAVProxy's own unsigned requests (data streams, the mission) are refused already
    wait_until(lambda: refused() >= 0, 10, "SYS_STATUS", fdm)
    time.sleep(1.0)  # its start-up requests are over
    mark = refused()
    console.send("param set ASPD_MAX 27.5")  # unsigned
    wait_until(lambda: refused() > mark, 10, "the unsigned PARAM_SET counted", fdm)
    time.sleep(0.5)  # room for a wrongly accepted write to show
    assert fetch("ASPD_MAX") == pytest.approx(before)
    texts = [s.msg.text for s in relay.recent(1, "STATUSTEXT")]
    assert any(t.startswith("Signing: refused unsigned") for t in texts), texts

    console.send(f"signing setup {PASSPHRASE}")
    console.wait_for(r"Setup signing key", 10, fdm)
    console.send("param set ASPD_MAX 27.5")
    wait_until(lambda: bool(_served(relay, "ASPD_MAX"))
               and _served(relay, "ASPD_MAX")[-1] == pytest.approx(27.5), 10,
               "the signed PARAM_SET applied", fdm)
    assert fetch("ASPD_MAX") == pytest.approx(27.5)
    # once reported: later refusals (SETUP_SIGNING) are counted, not announced again
    wait_until(lambda: refused() > mark + 1, 10, "SETUP_SIGNING refused and counted", fdm)
    texts = [s.msg.text for s in relay.recent(1, "STATUSTEXT")]
    assert sum(t.startswith("Signing: refused") for t in texts) == 1, texts
