"""A real mosquitto broker for the tests: a free port, a temporary config, stop and restart.

Debian's mosquitto (installed by .ci/run). ``Mosquitto.start()`` returns once the port
accepts connections; ``kill()`` is a broker that dies (SIGKILL), ``start()`` again brings it
back on the same port. The ``mosquitto`` fixture (tests/conftest.py) yields a started one and
stops it at the end of the test.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto"
                                          if Path("/usr/sbin/mosquitto").exists() else None)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Mosquitto:
    """``host``/``netns``: listen on that address inside that network namespace (readiness
    is then read from the broker's log, since this process cannot reach the address)."""

    def __init__(self, directory: Path, host: str = "127.0.0.1",
                 netns: str | None = None) -> None:
        if MOSQUITTO is None:
            raise RuntimeError("mosquitto is not installed: .ci/run installs it with apt-get")
        self.port = free_tcp_port()
        self.host = host
        self.netns = netns
        self.address = f"{host}:{self.port}"
        self.conf = directory / "mosquitto.conf"
        self.log = directory / "mosquitto.log"
        # set_tcp_nodelay: as the README asks of a broker for the MQTT radio (Nagle holds
        # each small state behind a delayed ACK, ~40 ms a lockstep tick)
        self.conf.write_text(f"listener {self.port} {host}\nallow_anonymous true\n"
                             "persistence false\nset_tcp_nodelay true\n")
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 10.0) -> None:
        assert MOSQUITTO is not None
        ns = ["ip", "netns", "exec", self.netns] if self.netns else []
        runs_before = self._log_text().count(" running")
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen([*ns, MOSQUITTO, "-c", str(self.conf)], stdout=log,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited {self.proc.returncode}: "
                                   f"{self._log_text()[-500:]}")
            if self.netns is not None:
                if self._log_text().count(" running") > runs_before:  # "mosquitto ... running"
                    return
                time.sleep(0.05)
                continue
            try:
                socket.create_connection((self.host, self.port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.02)
        self.kill()
        raise RuntimeError(f"mosquitto did not listen on {self.port} within {timeout_s:g} s")

    def _log_text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def kill(self) -> None:
        """The broker dies: SIGKILL, no goodbye to its clients."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)
        self.proc = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


class Subscriber:
    """A real MQTT subscriber on a thread of its own, reconnecting (every 50 ms) when the
    broker goes away: ``messages`` holds (wall time, topic, payload) in arrival order."""

    def __init__(self, port: int, topic: str) -> None:
        import threading

        self.port = port
        self.topic = topic
        self.messages: list[tuple[float, str, bytes]] = []
        self.subscriptions = 0  # times subscribed (1 + reconnections)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Subscriber:
        self._thread.start()
        self.wait(lambda: self.subscriptions >= 1, 10.0, "subscribed")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def snapshot(self) -> list[tuple[float, str, bytes]]:
        with self._lock:
            return list(self.messages)

    def wait(self, pred: object, timeout_s: float, what: str) -> None:
        assert callable(pred)
        deadline = time.monotonic() + timeout_s
        while not pred():
            assert time.monotonic() < deadline, f"subscriber: timed out waiting: {what}"
            time.sleep(0.02)

    def _run(self) -> None:
        import asyncio

        asyncio.run(self._main())

    async def _main(self) -> None:
        import asyncio

        import aiomqtt

        async def stopped() -> None:
            while not self._stop.is_set():
                await asyncio.sleep(0.05)

        async def read(client: aiomqtt.Client) -> None:
            # never cancelled mid-message: a cancelled __anext__ can drop the one it took
            async for msg in client.messages:
                payload = msg.payload if isinstance(msg.payload, bytes) else b""
                with self._lock:
                    self.messages.append((time.monotonic(), str(msg.topic), payload))

        stop = asyncio.create_task(stopped())
        while not stop.done():
            try:
                async with aiomqtt.Client("127.0.0.1", self.port, keepalive=5) as client:
                    await client.subscribe(self.topic)
                    self.subscriptions += 1
                    reader = asyncio.create_task(read(client))
                    await asyncio.wait({reader, stop}, return_when=asyncio.FIRST_COMPLETED)
                    if not reader.done():
                        reader.cancel()
                        return
                    reader.result()  # the MqttError of a lost broker
            except aiomqtt.MqttError:
                await asyncio.sleep(0.05)
