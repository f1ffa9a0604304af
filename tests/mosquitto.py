"""A real mosquitto broker for the tests: a free port, a temporary config, stop and restart.

Debian's mosquitto (installed by .ci/run). ``Mosquitto.start()`` returns once the port
accepts connections; ``kill()`` is a broker that dies (SIGKILL), ``start()`` again brings it
back on the same port. The ``mosquitto`` fixture (tests/conftest.py) yields a started one and
stops it at the end of the test.
"""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import time
from pathlib import Path

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto"
                                          if Path("/usr/sbin/mosquitto").exists() else None)


def wait_readable(fd: int, timeout_s: float = 10.0) -> None:
    """Until ``fd`` (an MqttRadio's wake-up socket) is readable: a state was heard."""
    import select

    ready, _, _ = select.select([fd], [], [], timeout_s)
    assert ready, "no state heard through the broker"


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

    def __init__(self, port: int, topic: str, settings: object = None) -> None:
        """``settings``: a scenarios.mqtt_session.MqttSettings (TLS, credentials) for a
        secured broker; else plain TCP to 127.0.0.1:``port``."""
        import threading

        self.settings = settings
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
                if self.settings is None:
                    client_cm = aiomqtt.Client("127.0.0.1", self.port, keepalive=5)
                else:
                    from scenarios.mqtt_session import MqttSettings

                    assert isinstance(self.settings, MqttSettings)
                    client_cm = self.settings.client(f"subscriber-{id(self)}")
                async with client_cm as client:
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


def _run(*cmd: str | Path) -> None:
    subprocess.run([str(c) for c in cmd], check=True, capture_output=True, timeout=60)


def make_certificates(directory: Path) -> dict[str, Path]:
    """A test CA, a server certificate for 127.0.0.1 / localhost and a client certificate,
    all signed by the CA (openssl; P-256 keys, quick to make)."""
    d = directory
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _run("openssl", "req", "-x509", *ec, "-keyout", d / "ca.key", "-out", d / "ca.crt",
         "-days", "2", "-subj", "/CN=fsitl test CA")
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name in ("server", "client"):
        _run("openssl", "req", *ec, "-keyout", d / f"{name}.key", "-out", d / f"{name}.csr",
             "-subj", f"/CN=fsitl test {name}")
        _run("openssl", "x509", "-req", "-in", d / f"{name}.csr", "-CA", d / "ca.crt",
             "-CAkey", d / "ca.key", "-CAcreateserial", "-out", d / f"{name}.crt", "-days",
             "2", *(["-extfile", d / "san.ext"] if name == "server" else []))
    return {k: d / f"{k}" for k in ("ca.crt", "server.crt", "server.key", "client.crt",
                                     "client.key")}


def acl_text(prefix: str, agents: dict[str, list[int]], bridge: str | None = None,
             watcher: str | None = None) -> str:
    """The README's ACL: agent user -> the sysids it flies; each writes its own states only
    and reads every state; the bridge writes the feed topics only; a watcher reads all."""
    lines = []
    for user, sysids in agents.items():
        lines.append(f"user {user}")
        lines += [f"topic write {prefix}/{s}/state" for s in sysids]
        lines += [f"topic read {prefix}/+/state", ""]
    if bridge is not None:
        lines += [f"user {bridge}", *(f"topic write {prefix}/{t}" for t in
                                      ("+/state", "+/event", "+/online", "swarm")), ""]
    if watcher is not None:
        lines += [f"user {watcher}", f"topic read {prefix}/#", ""]
    return "\n".join(lines)


class SecureMosquitto(Mosquitto):
    """mosquitto as the README's locked-down broker: no anonymous clients, a password file
    made by mosquitto_passwd, an ACL, and TLS only: ``port`` a TLS listener, ``cert_port``
    one that also asks for a client certificate signed by the test CA (``certs``)."""

    def __init__(self, directory: Path, users: dict[str, str], acl: str) -> None:
        super().__init__(directory)
        self.certs = make_certificates(directory)
        self.cert_port = free_tcp_port()
        passwd = directory / "passwd"
        passwd.touch(mode=0o600)
        for user, password in users.items():
            _run("mosquitto_passwd", "-b", passwd, user, password)
        (directory / "acl").write_text(acl)
        tls = (f"cafile {self.certs['ca.crt']}\ncertfile {self.certs['server.crt']}\n"
               f"keyfile {self.certs['server.key']}\n")
        # run as us: started by root, mosquitto would become user "mosquitto", who cannot
        # read our 0600 password and key files
        me = pwd.getpwuid(os.geteuid()).pw_name
        self.conf.write_text(
            f"user {me}\nper_listener_settings false\nallow_anonymous false\n"
            f"password_file {passwd}\nacl_file {directory / 'acl'}\npersistence false\n"
            "set_tcp_nodelay true\nmax_packet_size 4096\n"
            f"listener {self.port} 127.0.0.1\n{tls}"
            f"listener {self.cert_port} 127.0.0.1\n{tls}require_certificate true\n")
        self.address = f"mqtts://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 10.0) -> None:
        """Ready once the TLS port accepts TCP connections (a TLS client is the tests')."""
        super().start(timeout_s)
