"""`fsitl mqtt-bridge`: fan the GCS link's telemetry out to remote consumers through MQTT.

Listens on a UDP port of the GCS link like any ground station and publishes every decoded
MAVLink message as JSON to ``<prefix>/<sysid>/<MESSAGE_NAME>`` on a real broker (mosquitto),
so dashboards and loggers on other machines subscribe instead of opening MAVLink links.
Uses aiomqtt (the maintained asyncio MQTT client). Reconnects to the broker with backoff;
messages that arrive while the broker is away are dropped and counted, never buffered
without bound.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import signal
import sys
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from scenarios.datagrams import DatagramParser
from scenarios.links import DEFAULT_HOST, GCS_PORT, address_arg, listen_arg


@dataclass
class BridgeStats:
    received: int = 0
    published: int = 0
    dropped: int = 0
    invalid: int = 0  # received pieces that were not MAVLink (scenarios/datagrams.py)


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return value.decode(errors="replace").rstrip("\x00")
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


def message_payload(msg: mavlink.MAVLink_message) -> bytes:
    fields = {k: _jsonable(v) for k, v in msg.to_dict().items()}
    fields["sysid"] = msg.get_srcSystem()
    fields["compid"] = msg.get_srcComponent()
    return json.dumps(fields, separators=(",", ":")).encode()


class _UdpInbox(asyncio.DatagramProtocol):
    def __init__(self, queue: asyncio.Queue[mavlink.MAVLink_message], stats: BridgeStats,
                 types: set[str] | None) -> None:
        self.queue = queue
        self.stats = stats
        self.types = types
        self.parser = DatagramParser()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        msgs, bad = self.parser.parse(data)
        self.stats.invalid += bad
        for msg in msgs:
            name = msg.get_type()
            if self.types is not None and name not in self.types:
                continue
            self.stats.received += 1
            try:
                self.queue.put_nowait(msg)
            except asyncio.QueueFull:
                self.stats.dropped += 1


async def bridge(listen: tuple[str, int], broker: tuple[str, int], prefix: str,
                 types: set[str] | None, stop: asyncio.Event,
                 stats: BridgeStats | None = None) -> BridgeStats:
    import aiomqtt

    stats = stats or BridgeStats()
    queue: asyncio.Queue[mavlink.MAVLink_message] = asyncio.Queue(maxsize=10000)
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _UdpInbox(queue, stats, types), local_addr=listen)
    backoff_s = 0.5
    try:
        while not stop.is_set():
            try:
                async with aiomqtt.Client(broker[0], broker[1],
                                          identifier=f"fsitl-bridge-{listen[1]}") as client:
                    backoff_s = 0.5
                    while not stop.is_set():
                        try:
                            msg = await asyncio.wait_for(queue.get(), timeout=0.2)
                        except TimeoutError:
                            continue
                        topic = f"{prefix}/{msg.get_srcSystem()}/{msg.get_type()}"
                        await client.publish(topic, message_payload(msg), qos=0)
                        stats.published += 1
            except aiomqtt.MqttError as err:
                print(f"mqtt-bridge: broker {broker[0]}:{broker[1]}: {err}; retrying in "
                      f"{backoff_s:g} s", file=sys.stderr, flush=True)
                while not queue.empty():  # stale telemetry is worthless: drop, count
                    queue.get_nowait()
                    stats.dropped += 1
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), timeout=backoff_s)
                backoff_s = min(backoff_s * 2, 10.0)
    finally:
        transport.close()
    return stats


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=listen_arg, default=(DEFAULT_HOST, GCS_PORT),
                        metavar="HOST:PORT", help="GCS-link UDP address to listen on")
    parser.add_argument("--broker", type=address_arg, default=(DEFAULT_HOST, 1883),
                        metavar="HOST:PORT", help="MQTT broker (default 127.0.0.1:1883)")
    parser.add_argument("--prefix", default="fsitl", help="topic prefix (default fsitl)")
    parser.add_argument("--types", default=None,
                        help="comma-separated MAVLink message names to publish (default all)")


def run(args: argparse.Namespace) -> int:
    types = {t.strip().upper() for t in args.types.split(",")} if args.types else None

    async def main() -> BridgeStats:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        print(f"mqtt-bridge: {args.listen[0]}:{args.listen[1]} -> mqtt://{args.broker[0]}:"
              f"{args.broker[1]}/{args.prefix}/<sysid>/<MESSAGE>", flush=True)
        return await bridge(args.listen, args.broker, args.prefix, types, stop)

    try:
        stats = asyncio.run(main())
    except OSError as err:
        print(f"mqtt-bridge: cannot listen on {args.listen[0]}:{args.listen[1]}: {err}",
              file=sys.stderr)
        return 2
    print(f"mqtt-bridge: {stats.received} received, {stats.published} published, "
          f"{stats.dropped} dropped, {stats.invalid} invalid")
    return 0
