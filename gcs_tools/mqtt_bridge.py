"""`fsitl mqtt-bridge`: the GCS link's telemetry as an MQTT state feed for dashboards.

Listens on a UDP port of the GCS link like any ground station and publishes, on a real broker
(mosquitto), what a dashboard or fleet operator subscribes to (topics and payloads:
``scenarios.mqtt``, schemas in docs/mqtt/): ``<prefix>/<sysid>/state`` at ``--rate`` Hz of
simulation time, ``<prefix>/<sysid>/event`` (STATUSTEXT, mode and failsafe changes),
``<prefix>/swarm`` (count, minimum separation and its pair, formation error against
``--scenario``'s formation) and ``<prefix>/<sysid>/online`` (retained). With ``--raw`` every
decoded message also goes, field for field, to ``<prefix>/<sysid>/<MESSAGE>``.

Each vehicle gets its own MQTT connection, whose last will sets its ``online`` false: a
broker knows one will per connection, and a subscriber must see every vehicle of a vanished
bridge go offline. The swarm summary has a connection of its own. All run on one asyncio loop
with the UDP reader (aiomqtt, the maintained asyncio client). A connection that fails
retries with backoff (0.5 s doubling to 5 s); meanwhile its messages are dropped and
counted, never buffered without bound, so the MAVLink side is never held up. The broker is
reached as ``--broker`` and the TLS / credentials options say (scenarios/mqtt_session.py:
``mqtts://``, ``--mqtt-ca``, ``$FSITL_MQTT_USERNAME`` ...); the bridge subscribes to
nothing, so nothing published on the broker reaches it.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass

from gcs_tools.mqtt_feed import FeedCore, Outgoing
from scenarios.datagrams import DatagramParser
from scenarios.links import DEFAULT_HOST, GCS_PORT, listen_arg, positive_arg
from scenarios.mqtt import DEFAULT_PREFIX, QOS, Online, online_topic
from scenarios.mqtt_session import (
    BrokerAddress,
    MqttSettings,
    add_mqtt_arguments,
    auth_from_args,
    broker_arg,
    keep_connected,
    settings_of,
)

Broker = MqttSettings | BrokerAddress | tuple[str, int]

QUEUE_MAX = 10_000


@dataclass
class BridgeStats:
    received: int = 0  # MAVLink messages decoded
    published: int = 0
    dropped: int = 0  # not published: broker away or a queue full
    invalid: int = 0  # received pieces that were not MAVLink (scenarios/datagrams.py)


class Publisher:
    """One MQTT connection: a queue of messages, reconnect with backoff, an optional
    retained presence topic with its last will."""

    def __init__(self, label: str, broker: Broker, client_id: str,
                 stats: BridgeStats, presence: tuple[str, int] | None) -> None:
        self.label = label
        self.broker = settings_of(broker)
        self.client_id = client_id
        self.stats = stats
        self.presence = presence  # (topic, sysid)
        self.queue: asyncio.Queue[Outgoing] = asyncio.Queue(maxsize=QUEUE_MAX)
        # Only a lost broker drops: before the first connection (milliseconds) messages
        # wait in the queue, so a vehicle's first events are not lost to start-up.
        self.down = False
        self.connections = 0

    def put(self, item: Outgoing) -> None:
        if self.down:
            self.stats.dropped += 1
            return
        try:
            self.queue.put_nowait(item)
        except asyncio.QueueFull:
            self.stats.dropped += 1

    def _online(self, online: bool, reason: str) -> bytes:
        assert self.presence is not None
        return Online(sysid=self.presence[1], online=online, reason=reason).to_json()

    async def run(self, stop: asyncio.Event) -> None:
        import aiomqtt

        where = str(self.broker)
        will = None
        if self.presence is not None:
            will = aiomqtt.Will(self.presence[0], self._online(False, "bridge lost (last will)"),
                                qos=1, retain=True)

        async def serve(client: aiomqtt.Client, connected: Callable[[], None]) -> None:
            if self.presence is not None:
                await client.publish(self.presence[0], self._online(True, "bridge up"),
                                     qos=1, retain=True)
            self.down = False
            connected()
            self.connections += 1
            print(f"mqtt-bridge: {self.label}: connected to {where} (connection "
                  f"{self.connections})", flush=True)
            await self._drain(client, stop)
            if self.presence is not None:  # a clean goodbye: the will is not sent
                await client.publish(self.presence[0], self._online(False, "bridge stopped"),
                                     qos=1, retain=True)

        def lost(err: Exception, retry_s: float) -> None:
            self.down = True
            while not self.queue.empty():  # stale by the time the broker is back
                self.queue.get_nowait()
                self.stats.dropped += 1
            print(f"mqtt-bridge: {self.label}: broker {where}: {err}; retrying in "
                  f"{retry_s:g} s", flush=True)

        await keep_connected(lambda: self.broker.client(self.client_id, will=will),
                             serve, lost, stop)

    async def _drain(self, client: object, stop: asyncio.Event) -> None:
        import aiomqtt

        assert isinstance(client, aiomqtt.Client)
        while True:
            if stop.is_set() and self.queue.empty():
                return
            try:
                item = await asyncio.wait_for(self.queue.get(), timeout=0.2)
            except TimeoutError:
                continue  # a dead broker shows at the next publish (aiomqtt raises)
            await client.publish(item.topic, item.payload, qos=QOS)
            self.stats.published += 1


class _UdpInbox(asyncio.DatagramProtocol):
    """Decodes each datagram, feeds the core, routes what it gives to the publishers."""

    def __init__(self, bridge: Bridge) -> None:
        self.bridge = bridge
        self.parser = DatagramParser()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        msgs, bad = self.parser.parse(data)
        self.bridge.stats.invalid += bad
        core = self.bridge.core
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                continue
            self.bridge.stats.received += 1
            for item in core.handle(msg):
                self.bridge.route(item)
        for item in core.flush():
            self.bridge.route(item)


class Bridge:
    def __init__(self, core: FeedCore, broker: Broker, client_tag: str,
                 stop: asyncio.Event, stats: BridgeStats | None = None) -> None:
        self.core = core
        self.broker = broker
        self.client_tag = client_tag
        self.stop = stop
        self.stats = stats or BridgeStats()
        self.publishers: dict[int | None, Publisher] = {}
        self.tasks: list[asyncio.Task[None]] = []

    def publisher(self, sysid: int | None) -> Publisher:
        pub = self.publishers.get(sysid)
        if pub is None:
            if sysid is None:
                pub = Publisher("swarm", self.broker, f"{self.client_tag}-swarm", self.stats,
                                None)
            else:
                pub = Publisher(f"sysid {sysid}", self.broker, f"{self.client_tag}-{sysid}",
                                self.stats, (online_topic(self.core.prefix, sysid), sysid))
            self.publishers[sysid] = pub
            self.tasks.append(asyncio.get_running_loop().create_task(pub.run(self.stop)))
        return pub

    def route(self, item: Outgoing) -> None:
        self.publisher(item.sysid).put(item)


async def bridge(listen: tuple[str, int], broker: Broker, core: FeedCore,
                 stop: asyncio.Event, stats: BridgeStats | None = None) -> BridgeStats:
    """Serve until ``stop``; then every connection says goodbye (online false) and closes."""
    b = Bridge(core, broker, f"fsitl-bridge-{listen[1]}", stop, stats)
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: _UdpInbox(b), local_addr=listen)
    b.publisher(None)  # the swarm connection from the start, so failures show at once
    try:
        await stop.wait()
    finally:
        transport.close()
        if b.tasks:
            await asyncio.wait(b.tasks, timeout=3.0)
        for t in b.tasks:
            t.cancel()
    return b.stats


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=listen_arg, default=(DEFAULT_HOST, GCS_PORT),
                        metavar="HOST:PORT", help="GCS-link UDP address to listen on")
    parser.add_argument("--broker", type=broker_arg, default=BrokerAddress(),
                        metavar="HOST:PORT", help="MQTT broker: HOST:PORT, mqtt://HOST[:PORT] "
                                                  "or mqtts://HOST[:PORT] (TLS); default "
                                                  "127.0.0.1:1883")
    add_mqtt_arguments(parser)
    parser.add_argument("--prefix", default=DEFAULT_PREFIX,
                        help=f"topic prefix (default {DEFAULT_PREFIX})")
    parser.add_argument("--rate", type=positive_arg, default=2.0, metavar="HZ",
                        help="state and swarm messages per simulated second (default 2)")
    parser.add_argument("--scenario", default=None, metavar="SCENARIO",
                        help="scenario file or shipped name whose formation the swarm's "
                             "formation error is measured against (default: none, no error)")
    parser.add_argument("--raw", action="store_true",
                        help="also publish every message, field for field, to "
                             "<prefix>/<sysid>/<MESSAGE>")
    parser.add_argument("--types", default=None,
                        help="with --raw: comma-separated MAVLink message names (default all)")


def run(args: argparse.Namespace) -> int:
    types = {t.strip().upper() for t in args.types.split(",")} if args.types else None
    if types is not None and not args.raw:
        print("--types applies to --raw only", file=sys.stderr)
        return 2
    if any(c in args.prefix for c in "#+") or not args.prefix or args.prefix.endswith("/"):
        print(f"--prefix {args.prefix!r}: not a topic prefix (no #, + or final /)",
              file=sys.stderr)
        return 2
    try:
        settings = MqttSettings(args.broker, auth_from_args(args))
    except ValueError as err:
        print(f"mqtt-bridge: {err}", file=sys.stderr)
        return 2
    pairs = None
    if args.scenario is not None:
        from scenarios.loader import load_or_report

        scenario = load_or_report(args.scenario)
        if scenario is None:
            return 2
        pairs = list(scenario.formation_pairs())
    core = FeedCore(args.prefix, args.rate, pairs, raw=args.raw, raw_types=types)

    async def main() -> BridgeStats:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        url = str(settings) if settings.tls else f"mqtt://{settings}"
        print(f"mqtt-bridge: {args.listen[0]}:{args.listen[1]} -> {url}/{args.prefix}/ "
              f"(state, event, swarm, online{', raw' if args.raw else ''}) at "
              f"{args.rate:g} Hz", flush=True)
        return await bridge(args.listen, settings, core, stop)

    try:
        stats = asyncio.run(main())
    except OSError as err:
        print(f"mqtt-bridge: cannot listen on {args.listen[0]}:{args.listen[1]}: {err}",
              file=sys.stderr)
        return 2
    print(f"mqtt-bridge: {stats.received} received, {stats.published} published, "
          f"{stats.dropped} dropped, {stats.invalid} invalid", flush=True)
    return 0
