"""Staying connected to an MQTT broker: the reconnect loop every fsitl MQTT client shares.

Interface: ``keep_connected(connect, serve, lost, stop)``. Until ``stop`` is set: open a
client (``connect()``, an aiomqtt.Client), run ``serve(client, connected)`` on it, and when
the broker goes (aiomqtt.MqttError) call ``lost(err, retry_in_s)`` and wait that long (or
until ``stop``) before the next attempt. The wait starts at BACKOFF_FIRST_S and doubles to
BACKOFF_MAX_S; ``serve`` calls ``connected()`` once it counts itself connected (subscribed,
presence published), which resets the wait: a broker that accepts the connection but fails
what follows keeps backing off.

The agents' MQTT radio (agent/mqtt_radio.py) and ``fsitl mqtt-bridge``'s publishers
(gcs_tools/mqtt_bridge.py) use it; aiomqtt is imported only when it runs.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from contextlib import AbstractAsyncContextManager
from typing import Any

BACKOFF_FIRST_S = 0.5
BACKOFF_MAX_S = 5.0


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
