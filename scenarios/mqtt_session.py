"""Staying connected to an MQTT broker: the reconnect loop every fsitl MQTT client shares.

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

import asyncio
import contextlib
import socket
from collections.abc import Awaitable, Callable
from contextlib import AbstractAsyncContextManager
from typing import Any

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
