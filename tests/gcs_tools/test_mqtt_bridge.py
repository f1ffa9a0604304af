"""mqtt-bridge against a real mosquitto broker on a free port."""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.ports import free_udp_port

pytestmark = pytest.mark.mqtt

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto"
                                          if Path("/usr/sbin/mosquitto").exists() else None)


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[int]:
    if MOSQUITTO is None:
        pytest.fail("mosquitto is not installed: .ci/run installs it with apt-get")
    port = _free_tcp_port()
    conf = tmp_path / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
    proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("mosquitto did not start")
    yield port
    proc.terminate()
    proc.wait(timeout=5)


def _heartbeat(sysid: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC,
                                      mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2,
                                      mavlink.MAV_STATE_ACTIVE).pack(mav))


def test_bridge_publishes_each_vehicle_heartbeat_as_json(broker: int) -> None:
    import aiomqtt

    udp_port = free_udp_port()
    bridge = subprocess.Popen(
        [sys.executable, "-m", "gcs_tools", "mqtt-bridge", "--listen", f"127.0.0.1:{udp_port}",
         "--broker", f"127.0.0.1:{broker}", "--prefix", "test"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    async def scenario() -> dict[str, dict[str, object]]:
        got: dict[str, dict[str, object]] = {}
        async with aiomqtt.Client("127.0.0.1", broker) as client:
            await client.subscribe("test/#")
            sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

            async def pump() -> None:
                while True:  # keep sending until both arrive: the bridge may still be starting
                    for sysid in (1, 2):
                        sender.sendto(_heartbeat(sysid), ("127.0.0.1", udp_port))
                    await asyncio.sleep(0.1)

            task = asyncio.create_task(pump())
            try:
                async with asyncio.timeout(20):
                    async for message in client.messages:
                        got[str(message.topic)] = json.loads(bytes(message.payload))
                        if {"test/1/HEARTBEAT", "test/2/HEARTBEAT"} <= got.keys():
                            break
            finally:
                task.cancel()
                sender.close()
        return got

    try:
        got = asyncio.run(scenario())
    finally:
        bridge.send_signal(signal.SIGINT)
        out, err = bridge.communicate(timeout=10)
    assert got["test/1/HEARTBEAT"]["sysid"] == 1
    assert got["test/2/HEARTBEAT"]["custom_mode"] == 2
    assert got["test/2/HEARTBEAT"]["type"] == mavlink.MAV_TYPE_FIXED_WING
    assert bridge.returncode == 0, err.decode()
    assert b"published" in out


def test_bridge_rejects_bad_broker_address() -> None:
    proc = subprocess.run([sys.executable, "-m", "gcs_tools", "mqtt-bridge", "--broker", "nope"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert "--broker" in proc.stderr and "HOST:PORT" in proc.stderr
    assert "Traceback" not in proc.stderr
