"""Reaching an MQTT broker: where and how (TLS, credentials), and staying connected.

Every fsitl MQTT client (the agents' radio, ``fsitl mqtt-bridge``, ``fsitl run --mqtt``'s
bridge and ``fsitl monitor --mqtt``) is opened here, from one ``MqttSettings``:

- ``BrokerAddress``: host, port and whether TLS is on; ``broker_arg`` parses ``HOST:PORT``,
  ``mqtt://HOST[:PORT]`` and ``mqtts://HOST[:PORT]`` (TLS, default port 8883).
- ``MqttAuth``: TLS (``--mqtt-tls``; ``--mqtt-ca FILE`` to trust a private CA, which implies
  TLS; ``--mqtt-cert FILE`` / ``--mqtt-key FILE``, a client certificate) and the broker's
  username and password. Those come from ``$FSITL_MQTT_USERNAME`` / ``$FSITL_MQTT_PASSWORD``
  or from ``--mqtt-credentials-file PATH`` (one line ``username:password``, mosquitto_passwd's
  own form), never from a flag: any user can read a command line (ps), as with the signing
  key. ``add_mqtt_arguments(parser)``, ``auth_from_args(args, environ)`` (ValueError naming
  the missing or unreadable file, which the CLIs print as one line and exit 2).
- ``MqttSettings(address, auth).client(identifier, will=...)``: the aiomqtt.Client, with the
  TLS context (server certificate and host name verified) and credentials.
  ``MqttAuth.child_args()`` / ``child_env()`` hand the same settings to a child process
  (`fsitl run`'s agents and bridge): file paths as flags, the secrets in its environment.

Interface: ``keep_connected(connect, serve, lost, stop)``. Until ``stop`` is set: open a
client (``connect()``, an aiomqtt.Client), run ``serve(client, connected)`` on it, and when
the broker goes (aiomqtt.MqttError) call ``lost(err, retry_in_s)`` and wait that long (or
until ``stop``) before the next attempt. The wait starts at BACKOFF_FIRST_S and doubles to
BACKOFF_MAX_S; ``serve`` calls ``connected()`` once it counts itself connected (subscribed,
presence published), which resets the wait: a broker that accepts the connection but fails
what follows keeps backing off.

The agents' MQTT radio (agent/mqtt_radio.py) and ``fsitl mqtt-bridge``'s publishers
(gcs_tools/mqtt_bridge.py) use it; aiomqtt is imported only when it runs. Both open their
clients with ``SOCKET_OPTIONS`` (aiomqtt's ``socket_options``): TCP_NODELAY, since a state is
one small packet a period and Nagle's algorithm would hold each behind the broker's delayed
ACK (~40 ms): a lockstep paper flight over the MQTT radio waited ~45 ms a tick for it. The
broker's own sends need ``set_tcp_nodelay true`` in mosquitto.conf (README, "The MQTT radio").
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import socket
import ssl
from collections.abc import Awaitable, Callable, Mapping
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scenarios.links import DEFAULT_HOST, parse_host_port, parse_port

if TYPE_CHECKING:
    import aiomqtt

USERNAME_ENV = "FSITL_MQTT_USERNAME"
PASSWORD_ENV = "FSITL_MQTT_PASSWORD"
MQTT_PORT = 1883
MQTTS_PORT = 8883
BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 5.0
# (level, option, value) for aiomqtt.Client(socket_options=...): no Nagle (module doc)
SOCKET_OPTIONS = ((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),)


async def keep_connected(connect: Callable[[], AbstractAsyncContextManager[Any]],
                         serve: Callable[[Any, Callable[[], None]], Awaitable[None]],
                         lost: Callable[[Exception, float], None],
                         stop: asyncio.Event) -> None:
    """The reconnect loop (module doc)."""
    import aiomqtt

    backoff_s = BACKOFF_FIRST_S

    def connected() -> None:
        nonlocal backoff_s
        backoff_s = BACKOFF_FIRST_S

    while not stop.is_set():
        try:
            async with connect() as client:
                await serve(client, connected)
        except aiomqtt.MqttError as err:
            lost(err, backoff_s)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=backoff_s)
            backoff_s = min(backoff_s * 2, BACKOFF_MAX_S)


@dataclass(frozen=True)
class BrokerAddress:
    host: str = DEFAULT_HOST
    port: int = MQTT_PORT
    tls: bool = False  # mqtts://

    def __str__(self) -> str:
        """``HOST:PORT``, or ``mqtts://HOST:PORT`` with TLS: what ``parse_broker`` reads."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"mqtts://{host}:{self.port}" if self.tls else f"{host}:{self.port}"


def parse_broker(text: str) -> BrokerAddress:
    """``HOST:PORT``, ``mqtt://HOST[:PORT]`` or ``mqtts://HOST[:PORT]``; ValueError why not."""
    scheme, sep, rest = text.partition("://")
    if not sep:
        host, port = parse_host_port(text)
        return BrokerAddress(host, port)
    if scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"broker {text!r}: scheme must be mqtt:// or mqtts://")
    tls = scheme == "mqtts"
    rest = rest.rstrip("/")
    if not rest:
        raise ValueError(f"broker {text!r}: no host")
    if (rest.startswith("[") and rest.endswith("]")) or ":" not in rest:
        return BrokerAddress(rest.strip("[]"), MQTTS_PORT if tls else MQTT_PORT, tls)
    host, port = parse_host_port(rest)
    return BrokerAddress(host, port, tls)


def broker_arg(text: str) -> BrokerAddress:
    """argparse type of ``parse_broker``."""
    try:
        return parse_broker(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


@dataclass(frozen=True)
class MqttAuth:
    """TLS and credentials, the same for every broker a process talks to (module doc)."""

    tls: bool = False
    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None
    username: str | None = None
    password: str | None = field(default=None, repr=False)

    def ssl_context(self, address: BrokerAddress) -> ssl.SSLContext | None:
        """The TLS context for ``address`` (None: plain TCP): the server's certificate
        checked against ``ca_file`` (else the system's CAs) and its host name."""
        if not (self.tls or address.tls):
            return None
        ctx = ssl.create_default_context(
            cafile=str(self.ca_file) if self.ca_file is not None else None)
        if self.cert_file is not None:
            ctx.load_cert_chain(str(self.cert_file),
                                str(self.key_file) if self.key_file is not None else None)
        return ctx

    def child_args(self) -> list[str]:
        """These settings as flags for a child fsitl process (no secret among them)."""
        out = ["--mqtt-tls"] if self.tls else []
        for flag, path in (("--mqtt-ca", self.ca_file), ("--mqtt-cert", self.cert_file),
                           ("--mqtt-key", self.key_file)):
            if path is not None:
                out += [flag, str(path)]
        return out

    def child_env(self) -> dict[str, str]:
        """The credentials for a child's environment (readable by its owner only)."""
        out = {}
        if self.username is not None:
            out[USERNAME_ENV] = self.username
        if self.password is not None:
            out[PASSWORD_ENV] = self.password
        return out


@dataclass(frozen=True)
class MqttSettings:
    address: BrokerAddress = BrokerAddress()
    auth: MqttAuth = MqttAuth()

    @property
    def tls(self) -> bool:
        return self.auth.tls or self.address.tls

    def __str__(self) -> str:
        return str(BrokerAddress(self.address.host, self.address.port, self.tls))

    def client(self, identifier: str, *, will: aiomqtt.Will | None = None, keepalive: int = 5,
               max_queued_incoming: int | None = None) -> aiomqtt.Client:
        """An aiomqtt client for this broker (``max_queued_incoming``: messages read but not
        yet taken beyond which paho drops: a flood must not grow memory without bound)."""
        import aiomqtt

        return aiomqtt.Client(
            self.address.host, self.address.port, identifier=identifier, will=will,
            keepalive=keepalive, socket_options=SOCKET_OPTIONS,
            username=self.auth.username, password=self.auth.password,
            tls_context=self.auth.ssl_context(self.address),
            max_queued_incoming_messages=max_queued_incoming)


def add_mqtt_arguments(parser: argparse.ArgumentParser) -> None:
    """TLS and the credentials file, for every broker this command talks to (module doc)."""
    parser.add_argument("--mqtt-tls", action="store_true",
                        help="TLS to the MQTT broker (as mqtts://), server certificate "
                             "checked against the system's CAs or --mqtt-ca")
    parser.add_argument("--mqtt-ca", type=Path, default=None, metavar="FILE",
                        help="CA certificate (PEM) the broker's certificate must chain to; "
                             "implies TLS")
    parser.add_argument("--mqtt-cert", type=Path, default=None, metavar="FILE",
                        help="client certificate (PEM) for a broker that asks for one")
    parser.add_argument("--mqtt-key", type=Path, default=None, metavar="FILE",
                        help="private key (PEM) of --mqtt-cert")
    parser.add_argument("--mqtt-credentials-file", type=Path, default=None, metavar="FILE",
                        help="file whose first line is username:password for the broker "
                             f"(else ${USERNAME_ENV} / ${PASSWORD_ENV}; never a flag: "
                             "command lines are public)")


def _readable(path: Path, what: str) -> None:
    try:
        with path.open("rb"):
            pass
    except OSError as err:
        raise ValueError(f"{what} {path}: {err.strerror or err}") from None


def auth_from_args(args: argparse.Namespace,
                   environ: Mapping[str, str] = os.environ) -> MqttAuth:
    """``add_mqtt_arguments``' flags and the environment as one MqttAuth, checked (files
    readable, certificates loadable): ValueError with a one-line reason otherwise."""
    ca, cert, key = (getattr(args, "mqtt_ca", None), getattr(args, "mqtt_cert", None),
                     getattr(args, "mqtt_key", None))
    for path, what in ((ca, "--mqtt-ca"), (cert, "--mqtt-cert"), (key, "--mqtt-key")):
        if path is not None:
            _readable(path, what)
    if key is not None and cert is None:
        raise ValueError("--mqtt-key needs --mqtt-cert (the certificate it belongs to)")
    username, password = environ.get(USERNAME_ENV) or None, environ.get(PASSWORD_ENV) or None
    creds = getattr(args, "mqtt_credentials_file", None)
    if creds is not None:
        _readable(creds, "--mqtt-credentials-file")
        try:
            first = creds.read_text(encoding="utf-8").splitlines()[:1]
        except UnicodeDecodeError:
            raise ValueError(f"--mqtt-credentials-file {creds}: not UTF-8 text") from None
        user, sep, pw = (first[0] if first else "").partition(":")
        if not sep or not user:
            raise ValueError(f"--mqtt-credentials-file {creds}: first line must be "
                             "username:password")
        username, password = user, pw
    if password is not None and username is None:
        raise ValueError(f"${PASSWORD_ENV} is set but no username (${USERNAME_ENV})")
    auth = MqttAuth(tls=bool(getattr(args, "mqtt_tls", False)) or ca is not None,
                    ca_file=ca, cert_file=cert, key_file=key, username=username,
                    password=password)
    try:
        auth.ssl_context(BrokerAddress(tls=True))  # a bad PEM fails here, not mid-flight
    except (ssl.SSLError, OSError) as err:
        raise ValueError(f"MQTT TLS files (--mqtt-ca/--mqtt-cert/--mqtt-key): {err}") from None
    return auth


def settings_of(broker: BrokerAddress | tuple[str, int] | MqttSettings | None,
                auth: MqttAuth | None = None) -> MqttSettings:
    """MqttSettings from an address (``(host, port)`` as older callers give it)."""
    if isinstance(broker, MqttSettings):
        return broker
    if broker is None:
        address = BrokerAddress()
    elif isinstance(broker, BrokerAddress):
        address = broker
    else:
        address = BrokerAddress(broker[0], parse_port(str(broker[1])))
    return MqttSettings(address, auth or MqttAuth())
