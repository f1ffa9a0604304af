"""The MQTT radio: agents hear their neighbours through a real broker, not the fdm's radio.

Each agent publishes its own vehicle's state (``scenarios.mqtt.VehicleState``, from the
GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD and HEARTBEAT it reads anyway) on
``<prefix>/<sysid>/state`` once per control period, and its host subscribes to the states of
the neighbours its agents' topology rows name. A heard state goes into the agent's
NeighbourTable exactly as a relayed GLOBAL_POSITION_INT would: the payload carries the same
quantized numbers (lat/lon 1e-7 deg, alt mm, velocity cm/s, time ms) scaled the same way, so
the agent cannot tell the radios apart.

Threads. The agent host loop is synchronous: one selector over the UDP links, and in lockstep
every answer goes out within the pass that allows it. aiomqtt is asyncio. So the MQTT I/O
runs on a thread of its own with its own event loop; the host hands it states to publish
with ``call_soon_threadsafe`` (never waits), and takes heard states from a deque, woken by a
socketpair that sits in the host's selector. A slow or dead broker then never blocks a
control tick: publishing is fire-and-forget (dropped and counted while disconnected), and
reconnecting, with backoff, happens on the radio thread.

Lockstep (``LockstepGate``): an agent answers tick k once it holds every neighbour's state
sampled at t_k, or once ``radio.neighbour_timeout_s`` wall seconds have passed since the
marker (simulation time stands still while the fleet waits); a neighbour that timed out is
not waited for again until it is heard, so a dead broker costs at most one such wait per
neighbour, not one per tick. A neighbour never heard at all is waited for longer
(``START_WAIT_S``): its host may still be starting (loading its kernels, connecting to the
broker, a second behind on a loaded machine), and giving up on it at the first tick would
fly the start, the tightest moment of the article's scenario, without it. With no loss the
flight is the fdm radio's, state for state.

Security (README, "Securing the MQTT radio"). The broker is reached as ``MqttSettings``
say (scenarios/mqtt_session.py: TLS, credentials). With a radio key every state published
is signed and every state heard is checked (scenarios/mqtt_auth.py): unsigned, wrongly
tagged, replayed, dated past this host's clock by more than the agents' bound
(``radio.ahead_s``; the tables check again by each agent's own clock), oversized,
undecodable (NaN included) or on another vehicle's topic: dropped, counted in ``stats``, and
never more than a counter: the radio thread only drops, whatever arrives. The counts go in
the host's exit summary (``radio-summary {json}``, which `fsitl run` puts in run.json) and in
each state the agents publish (``dropped``, shown by ``fsitl monitor --mqtt``). Without a key
the radio warns once that it is unauthenticated.

Interface: ``MqttRadio(broker, prefix, hears, name, key=None)`` ``.start(timeout_s)``
(connected and subscribed, or ``RadioError``), ``.close()``, ``.stats``,
``.summary_line()``; it implements ``agent.process.HostRadio`` for ``run_agents(...,
radio=...)``. ``attach(agents, radio)`` switches agents over to it.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from agent.neighbours import LOCKSTEP_AHEAD_S, REALTIME_AHEAD_S
from agent.process import Agent, StateNed, position_ints_to_ned
from agent.summary import RADIO_PREFIX
from scenarios.frames import ned_to_local
from scenarios.links import MODE_FAILSAFE, MODE_NAMES
from scenarios.mqtt import (
    QOS,
    RadioDrops,
    ValidationError,
    VehicleState,
    gpi_fields,
    state_topic,
)
from scenarios.mqtt_auth import CHECKS_OFF_ENV, StateCheck, StateSigner, Verdict, checks_off
from scenarios.mqtt_session import BrokerAddress, MqttSettings, keep_connected, settings_of

# A state not superseded for this long is published again: in lockstep the fleet may stand
# at one tick, and a host that subscribed after the first copy would otherwise wait for it.
REPUBLISH_S = 0.5
# how long a neighbour never yet heard is waited for (module doc): a host's start, not a loss
START_WAIT_S = 30.0
MAX_QUEUED = 10_000
# messages paho has read but the radio thread not yet checked: a flood beyond it is dropped
# by paho (aiomqtt's max_queued_incoming_messages) instead of growing memory
MAX_QUEUED_INCOMING = 10_000


class RadioError(Exception):
    """The broker could not be reached (or subscribed) at start."""


@dataclass
class RadioStats:
    published: int = 0
    received: int = 0  # states that passed every check
    dropped: int = 0  # not published: broker away
    # heard and dropped (scenarios.mqtt_auth.Verdict):
    oversized: int = 0
    unsigned: int = 0
    bad_tag: int = 0
    invalid: int = 0  # not JSON, not a state, NaN or out-of-range fields
    wrong_topic: int = 0  # a payload whose sysid is not its topic's
    replayed: int = 0
    future: int = 0
    others: int = 0  # states published by someone other than an agent (mqtt-bridge)
    connects: int = 0

    @property
    def bad(self) -> int:
        """Payloads that were no state of their topic at all."""
        return self.oversized + self.invalid + self.wrong_topic

    def drops(self) -> RadioDrops:
        return RadioDrops(unsigned=self.unsigned, bad_tag=self.bad_tag,
                          replayed=self.replayed, future=self.future, invalid=self.invalid,
                          oversized=self.oversized, wrong_topic=self.wrong_topic)


@dataclass
class LockstepGate:
    """When an agent may answer a lockstep tick (module doc). Pure logic, wall time passed in."""

    sysid: int
    hears: frozenset[int]
    wait_s: float
    start_wait_s: float = START_WAIT_S
    absent: set[int] = field(default_factory=set)
    ever_heard: set[int] = field(default_factory=set)
    _tick_ms: int | None = None
    _tick_wall: float = 0.0
    _deadline_wall: float = math.inf

    def heard(self, sysid: int) -> None:
        self.absent.discard(sysid)

    def ready(self, tick_ms: int, held_ms: dict[int, int], now_wall: float) -> bool:
        """``held_ms``: sample time of the newest state held of each neighbour."""
        if tick_ms != self._tick_ms:
            self._tick_ms, self._tick_wall = tick_ms, now_wall
        missing = sorted(j for j in self.hears - self.absent if held_ms.get(j, -1) < tick_ms)
        if not missing:
            return True
        self.ever_heard.update(held_ms)
        never_heard = any(j not in self.ever_heard for j in missing)
        self._deadline_wall = self._tick_wall + (
            max(self.wait_s, self.start_wait_s) if never_heard else self.wait_s)
        if now_wall < self._deadline_wall:
            return False
        self.absent.update(missing)
        waited_s = self._deadline_wall - self._tick_wall
        print(f"agent {self.sysid}: radio: no state of sysid {', '.join(map(str, missing))} "
              f"for t={tick_ms / 1000:.2f} s within {waited_s:g} s; flying on without "
              "waiting for it until heard again", file=sys.stderr, flush=True)
        return True

    def deadline_wall(self) -> float:
        return self._deadline_wall


def own_state(agent: Agent, dropped: RadioDrops | None = None) -> VehicleState | None:
    """The agent's vehicle as a radio payload (None before its first GLOBAL_POSITION_INT,
    or when its vehicle reports what is no state, e.g. a NaN attitude); ``dropped``: the
    radio's counts, carried along for ``fsitl monitor``."""
    gpi = agent.own_gpi
    pos = agent.own.pos_ned_m
    if gpi is None or pos is None:
        return None
    local = ned_to_local(pos)
    mode = agent.own.mode  # decoded from the heartbeat in its own encoding
    try:
        return VehicleState.model_validate({
            **gpi_fields(gpi.time_boot_ms, gpi.lat, gpi.lon, gpi.alt, gpi.vx, gpi.vy, gpi.vz),
            "sysid": agent.cfg.sysid, "source": "agent",
            "x_m": float(local[0]), "y_m": float(local[1]), "local_alt_m": float(local[2]),
            "roll_deg": math.degrees(agent.own.roll_rad),
            "pitch_deg": math.degrees(agent.own.pitch_rad),
            "yaw_deg": math.degrees(agent.own.yaw_rad),
            "airspeed_mps": float(agent.own.airspeed_mps),
            "mode": "UNKNOWN" if mode is None else MODE_NAMES[mode], "armed": agent.own.armed,
            "failsafe": mode == MODE_FAILSAFE, "dropped": dropped})
    except ValidationError:
        return None


def attach(agents: Sequence[Agent], radio: MqttRadio) -> None:
    """Agents hear their neighbours from ``radio`` only; in lockstep each waits as above.
    The radio's date bound is theirs (agent/neighbours.py)."""
    if any(a.cfg.lockstep for a in agents):
        radio.ahead_s = LOCKSTEP_AHEAD_S
    else:
        radio.ahead_s = REALTIME_AHEAD_S
    if checks_off():
        radio.ahead_s = math.inf
    for agent in agents:
        agent.external_radio = True
        if agent.cfg.lockstep:
            agent.gate = LockstepGate(agent.cfg.sysid, frozenset(agent.hears),
                                      agent.scenario.radio.neighbour_timeout_s)


class MqttRadio:
    """One MQTT connection per agent host: publishes its agents' states, hears their
    neighbours' (module doc)."""

    def __init__(self, broker: MqttSettings | BrokerAddress | tuple[str, int], prefix: str,
                 hears: set[int], name: str, key: bytes | None = None) -> None:
        self.settings = settings_of(broker)
        self.key = key
        self._signer = StateSigner(key) if key is not None else None
        self._check = StateCheck(key, enabled=not checks_off())
        # this host's clock (its agents' newest own time, 0 before any) and the bound past
        # it of a state's date (attach sets the agents'; until then nothing is refused)
        self.clock_s = 0.0
        self.ahead_s = math.inf
        self.prefix = prefix
        self.hears = frozenset(hears)
        self.name = name  # MQTT client id, and how log lines name this host
        self.stats = RadioStats()
        self._inbox: deque[VehicleState] = deque()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue[VehicleState] | None = None
        self._stop: asyncio.Event | None = None
        self._connected = threading.Event()
        self._ended = threading.Event()
        self._first_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"mqtt-radio-{name}", daemon=True)
        self._latest: dict[int, tuple[VehicleState, float]] = {}  # own sysid -> (state, wall)
        self._touched: set[int] = set()  # id() of the agents a delivery reached this pass
        self._hearers_key: tuple[int, ...] = ()
        self._hearers: dict[int, list[Agent]] = {}

    # -- host side (the agent loop's thread) ---------------------------------------------
    def start(self, timeout_s: float) -> None:
        self._thread.start()
        if self.key is None:  # once per host process: its agents share the radio
            print(f"{self.name}: radio: WARNING: no radio key: states are neither signed nor "
                  "checked, so anyone who can publish on the broker can steer this formation "
                  "(give --radio-key-file, $FSITL_RADIO_KEY or a MAVLink signing key)",
                  file=sys.stderr, flush=True)
        if not self._check.enabled:
            print(f"{self.name}: radio: WARNING: ${CHECKS_OFF_ENV}=1: every "
                  "check on heard states is OFF (a test's control run)", file=sys.stderr,
                  flush=True)
        if not self._connected.wait(timeout_s):
            why = self._first_error or "no answer"
            self.close()
            raise RadioError(f"MQTT broker {self.settings} not reachable "
                             f"within {timeout_s:g} s ({why})")

    def summary_line(self) -> str:
        """The host's radio counts as one stderr line (`fsitl run` puts them in run.json)."""
        import json

        record = {"name": self.name, "signed": self.key is not None,
                  "checks": self._check.enabled} | asdict(self.stats)
        return RADIO_PREFIX + json.dumps(record, sort_keys=True)

    def fileno(self) -> int:
        return self._wake_r.fileno()

    def publish(self, state: VehicleState) -> None:
        self.publish_many([state])

    def publish_many(self, states: Sequence[VehicleState]) -> None:
        """Hand states to the radio thread in one wake-up (a pass's own states at once)."""
        loop, queue = self._loop, self._queue
        if loop is None or queue is None or not states:
            return
        with contextlib.suppress(RuntimeError):  # loop closed: we are stopping
            loop.call_soon_threadsafe(self._enqueue_many, list(states))

    def take(self) -> list[VehicleState]:
        with contextlib.suppress(BlockingIOError, InterruptedError):
            while self._wake_r.recv(4096):
                pass
        out: list[VehicleState] = []
        while self._inbox:
            out.append(self._inbox.popleft())
        return out

    def deliver(self, agents: Sequence[Agent]) -> None:
        """Heard states into the neighbour tables of the agents that hear them."""
        states = self.take()
        if not states:
            return
        # GLOBAL_POSITION_INT's integers again, through the link path's one conversion
        units = np.array([s.gpi_units() for s in states], dtype=np.int64)
        by_home: dict[int, StateNed] = {}
        hearers = self._hearers_of(agents)
        # state by state, each to the agents that hear it: every table gets its states in
        # arrival order, as agent by agent would, without visiting every agent per state
        for k, s in enumerate(states):
            for agent in hearers.get(s.sysid, ()):
                home = agent.scenario.home
                ned = by_home.get(id(home))
                if ned is None:
                    ned = by_home[id(home)] = position_ints_to_ned(
                        units[:, 1:].astype(np.float64), home)
                pos, vel = ned
                agent.neighbours.update(s.sysid, int(units[k, 0]) * 1e-3, pos[k], vel[k])
                if agent.gate is not None:
                    agent.gate.heard(s.sysid)
                self._touched.add(id(agent))

    def _hearers_of(self, agents: Sequence[Agent]) -> dict[int, list[Agent]]:
        """sysid -> the agents of ``agents`` that hear it (cached while the set stands)."""
        key = tuple(map(id, agents))
        if key != self._hearers_key:
            self._hearers_key = key
            self._hearers = {}
            for agent in agents:
                for j in agent.hears:
                    if j != agent.cfg.sysid:
                        self._hearers.setdefault(j, []).append(agent)
        return self._hearers

    def after_pass(self, agents: Sequence[Agent]) -> None:
        """Publish each agent's new own state; answer the ticks the gates now allow: those
        of agents that heard a state or their own vehicle this pass, or whose wait ran out
        (a pass per heard state would otherwise ask every agent's gate each time)."""
        touched, self._touched = self._touched, set()
        now = time.monotonic()
        fresh: list[VehicleState] = []
        retry: list[Agent] = []
        if agents:  # before any answer leaves: a neighbour's next tick needs it first
            self.clock_s = max(self.clock_s, max(a.own.t_s for a in agents))
        drops: RadioDrops | None = None
        for agent in agents:
            own = agent.own_gpi_fresh
            if own:
                agent.own_gpi_fresh = False
                if drops is None:
                    drops = self.stats.drops()
                state = own_state(agent, drops)
                if state is not None:
                    fresh.append(state)
            gate = agent.gate  # (retry_pending answers only a gated agent's held tick)
            if gate is not None and agent.pending_marker_ms is not None and (
                    own or id(agent) in touched or now >= gate.deadline_wall()):
                retry.append(agent)
        self.publish_many(fresh)
        for agent in retry:
            agent.retry_pending()

    def timeout_s(self, agents: Sequence[Agent]) -> float:
        """How long the host may wait in select: until the next gate deadline."""
        now = time.monotonic()
        waits = [a.gate.deadline_wall() - now for a in agents
                 if a.gate is not None and a.pending_marker_ms is not None]
        return max(0.0, min(waits)) if waits else math.inf

    def close(self) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not self._ended.is_set():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        if self._thread.is_alive():
            self._thread.join(timeout=3.0)
        self._wake_r.close()
        self._wake_w.close()

    # -- radio thread --------------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        finally:
            self._ended.set()

    def _enqueue_many(self, states: list[VehicleState]) -> None:
        assert self._queue is not None
        now = time.monotonic()
        for state in states:
            self._latest[state.sysid] = (state, now)
            if not self._connected.is_set():
                self.stats.dropped += 1  # stale by the time a broker is back: drop, count
                continue
            try:
                self._queue.put_nowait(state)
            except asyncio.QueueFull:
                self.stats.dropped += 1

    def _hear(self, topic: str, payload: bytes) -> None:
        # the bridge's dashboard feed shares the topic (Verdict.OTHERS): the radio is agent
        # to agent; everything else but OK is an attack or a fault, dropped and counted
        verdict, state = self._check.check(topic, payload, self.clock_s + self.ahead_s)
        if verdict is not Verdict.OK or state is None:
            setattr(self.stats, verdict.value, getattr(self.stats, verdict.value) + 1)
            return
        self.stats.received += 1
        self._inbox.append(state)
        with contextlib.suppress(BlockingIOError, InterruptedError):
            self._wake_w.send(b"\0")  # a full pipe already wakes the host

    async def _main(self) -> None:
        import aiomqtt

        self._loop = asyncio.get_running_loop()
        queue: asyncio.Queue[VehicleState] = asyncio.Queue(maxsize=MAX_QUEUED)
        self._queue = queue
        self._stop = stop = asyncio.Event()
        where = str(self.settings)

        async def serve(client: aiomqtt.Client, connected: Callable[[], None]) -> None:
            for j in sorted(self.hears):
                await client.subscribe(state_topic(self.prefix, j), qos=QOS)
            self.stats.connects += 1
            if self.stats.connects > 1:
                print(f"{self.name}: radio: reconnected to {where}", file=sys.stderr,
                      flush=True)
            self._connected.set()
            connected()
            await self._serve(client, stop)

        def lost(err: Exception, retry_s: float) -> None:
            was_connected = self._connected.is_set()
            self._connected.clear()
            self._first_error = self._first_error or str(err)
            while not queue.empty():
                queue.get_nowait()
                self.stats.dropped += 1
            if was_connected:
                print(f"{self.name}: radio: broker {where}: {err}; neighbours go "
                      f"stale; retrying in {retry_s:g} s", file=sys.stderr, flush=True)
            elif self.stats.connects:
                print(f"{self.name}: radio: broker {where} still away ({err}); "
                      f"retrying in {retry_s:g} s", file=sys.stderr, flush=True)

        await keep_connected(
            lambda: self.settings.client(self.name, max_queued_incoming=MAX_QUEUED_INCOMING),
            serve, lost, stop)

    async def _serve(self, client: object, stop: asyncio.Event) -> None:
        import aiomqtt

        assert isinstance(client, aiomqtt.Client)

        async def receive() -> None:
            async for message in client.messages:
                payload = message.payload
                if isinstance(payload, (bytes, bytearray)):
                    self._hear(str(message.topic), bytes(payload))

        async def send() -> None:
            queue = self._queue
            assert queue is not None
            # a burst's publishes awaited together: one loop pass hands them all to paho
            # (awaited one by one, each costs its own event-loop round trip, ~0.15 ms)
            client.pending_calls_threshold = MAX_QUEUED  # a burst is not a backlog
            while True:
                try:
                    burst = [await asyncio.wait_for(queue.get(), timeout=REPUBLISH_S)]
                except TimeoutError:
                    await self._republish(client)
                    continue
                while not queue.empty():
                    burst.append(queue.get_nowait())
                await asyncio.gather(*(client.publish(state_topic(self.prefix, s.sysid),
                                                      self._payload(s), qos=QOS)
                                       for s in burst))
                self.stats.published += len(burst)

        tasks = [asyncio.create_task(receive()), asyncio.create_task(send()),
                 asyncio.create_task(stop.wait())]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
        for t in done:
            t.result()  # re-raises the MqttError that ended the connection

    async def _republish(self, client: object) -> None:
        import aiomqtt

        assert isinstance(client, aiomqtt.Client)
        now = time.monotonic()
        for sysid, (state, wall) in list(self._latest.items()):
            if now - wall >= REPUBLISH_S:
                # signed again: the same bytes would be a replay to those that had them
                await client.publish(state_topic(self.prefix, sysid), self._payload(state),
                                     qos=QOS)
                self._latest[sysid] = (state, now)
                self.stats.published += 1

    def _payload(self, state: VehicleState) -> bytes:
        """The state's bytes as published: signed (a new counter each time) with a key."""
        if self._signer is None:
            return state.to_json()
        return self._signer.sign(state_topic(self.prefix, state.sysid), state)
