"""An MQTT attacker for the radio's tests (issue 26): `python -m tests.closedloop.mqtt_attacker`.

It connects to the broker the agents use, as any client may on a broker you do not control,
listens to their states on ``<prefix>/+/state`` and, until SIGTERM, publishes as fast as
``--rate`` allows, for each sysid heard in turn, one of each kind:

--mode attack (the signing test's twin):
- forged: the latest genuine state of the sysid moved 1.2 m north and dated one control
  period ahead, unsigned (the issue's measured attack);
- wrong key: the same, signed with a key of its own;
- replayed: a genuine signed payload captured REPLAY_AFTER_S ago, sent again as it was,
  and sent on the other sysids' topics too;
- dated ahead: the genuine latest state dated DATED_AHEAD_S ahead, signed with the real key
  ($FSITL_ATTACK_KEY: an insider, or a sender with a broken clock) and a counter far ahead
  of the sender's: held, it would hide every genuine state for two seconds, and were its
  counter recorded before its date is checked, every later genuine state would look replayed.

--mode flood (bad input): oversized payloads, invalid JSON, NaN fields, a sysid that is not
its topic's, and unsigned copies, on every sysid's state topic (the malformed ones signed
with $FSITL_ATTACK_KEY when given, so each meets the check it is for).

At exit it writes what it sent, by kind, to ``--stats`` as JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import signal
import time
from collections import deque
from pathlib import Path

from scenarios.mqtt import VehicleState, state_topic
from scenarios.mqtt_auth import StateCheck, StateSigner, Verdict, tagged
from scenarios.mqtt_session import BrokerAddress, MqttSettings, parse_broker

CONTROL_PERIOD_S = 0.05
REPLAY_AFTER_S = 0.5
DATED_AHEAD_S = 2.0
NORTH_1_2_M_DEG = 1.2 / 111_320.0  # 1.2 m of latitude


def forged(state: VehicleState) -> VehicleState:
    return state.model_copy(update={
        "time_s": round(state.time_s + CONTROL_PERIOD_S, 3),
        "lat_deg": state.lat_deg + NORTH_1_2_M_DEG, "x_m": state.x_m + 1.2,
        "counter": None, "tag": None})


def flood_payloads(state: VehicleState, prefix: str, sysids: list[int],
                   key: bytes | None) -> list[tuple[str, bytes]]:
    """One of each bad input for ``state``'s sysid. With ``key`` (an insider's, or a bug of
    a keyed sender) the malformed ones are signed, so that each reaches the check it tests
    rather than failing at the tag."""
    s = state.sysid
    topic = state_topic(prefix, s)
    other = next((j for j in sysids if j != s), s % 255 + 1)
    nan = re.sub(rb'"x_m":[-0-9.eE+]+', b'"x_m":NaN', forged(state).to_json(), count=1)
    junk = b'{"sysid": 1, "source": "agent", "time_s": }'

    def signed(t: str, body: bytes) -> bytes:
        return tagged(key, t, body) if key is not None else body

    return [
        (topic, b"{" + b" " * 3000 + b"}"),  # oversized
        (topic, signed(topic, junk)),  # not JSON
        (topic, signed(topic, nan)),  # NaN field
        (state_topic(prefix, other), signed(state_topic(prefix, other),
                                            forged(state).to_json())),  # sysid not the topic's
        (topic, forged(state).to_json()),  # unsigned
    ]


async def main(args: argparse.Namespace) -> dict[str, int]:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    key_hex = os.environ.get("FSITL_ATTACK_KEY")
    key = bytes.fromhex(key_hex) if key_hex else None
    insider = StateSigner(key) if key is not None else None
    genuine = StateCheck(key)  # which of the states heard are the agents' own
    stranger = StateSigner(os.urandom(32))
    sent: dict[str, int] = {}
    latest: dict[int, VehicleState] = {}
    captured: deque[tuple[float, int, bytes]] = deque()  # (wall, sysid, payload)
    settings = MqttSettings(args.broker)
    async with settings.client(f"attacker-{os.getpid()}", max_queued_incoming=1000) as client:
        await client.subscribe(f"{args.prefix}/+/state")

        async def listen() -> None:
            async for msg in client.messages:
                payload = msg.payload
                if not isinstance(payload, bytes):
                    continue
                verdict, state = genuine.check(str(msg.topic), payload, math.inf)
                if verdict is not Verdict.OK or state is None or state.tag is None:
                    continue  # its own forgeries come back too (fsitl run's agents sign)
                latest[state.sysid] = state
                captured.append((time.monotonic(), state.sysid, payload))
                while len(captured) > 2000:
                    captured.popleft()

        async def send(kind: str, topic: str, payload: bytes) -> None:
            await client.publish(topic, payload, qos=0)
            sent[kind] = sent.get(kind, 0) + 1

        listener = asyncio.create_task(listen())
        period_s = 1.0 / args.rate
        next_s = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if now < next_s:
                await asyncio.sleep(next_s - now)
                continue
            next_s += period_s
            if now - next_s > 1.0:
                next_s = now  # behind: no catch-up burst
            sysids = sorted(latest)
            for s in sysids:
                state, topic = latest[s], state_topic(args.prefix, s)
                if args.mode == "flood":
                    kinds = ("oversized", "not_json", "nan", "wrong_topic", "unsigned")
                    bad = flood_payloads(state, args.prefix, sysids, key)
                    for kind, (t, p) in zip(kinds, bad, strict=True):
                        await send(kind, t, p)
                    continue
                fake = forged(state)
                await send("forged", topic, fake.to_json())
                await send("wrong_key", topic, stranger.sign(topic, fake))
                old = next((p for w, j, p in captured
                            if j == s and now - w >= REPLAY_AFTER_S), None)
                if old is not None:
                    for j in sysids:
                        await send("replayed", state_topic(args.prefix, j), old)
                if insider is not None:
                    insider._counter[s] = max(insider._counter.get(s, 0), 2**62)
                    ahead = state.model_copy(update={
                        "time_s": round(state.time_s + DATED_AHEAD_S, 3), "counter": None,
                        "tag": None})
                    await send("dated_ahead", topic, insider.sign(topic, ahead))
        listener.cancel()
    return sent


def cli() -> None:
    parser = argparse.ArgumentParser(prog="python -m tests.closedloop.mqtt_attacker")
    parser.add_argument("--broker", type=parse_broker, default=BrokerAddress())
    parser.add_argument("--prefix", default="fsitl")
    parser.add_argument("--mode", choices=("attack", "flood"), default="attack")
    parser.add_argument("--rate", type=float, default=200.0,
                        help="rounds per second (each round: every kind, every sysid)")
    parser.add_argument("--stats", type=Path, required=True)
    args = parser.parse_args()
    sent = asyncio.run(main(args))
    args.stats.write_text(json.dumps(sent, indent=2) + "\n")


if __name__ == "__main__":
    cli()
