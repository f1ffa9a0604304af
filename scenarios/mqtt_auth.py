"""Signed MQTT radio states: the radio key, signing a state, and the checks a receiver makes.

A broker's credentials and ACL keep strangers off a broker you run; on one you do not (a
shared or public broker, a compromised account) anyone who can publish on ``<prefix>/<s>/state``
could steer the formation. So, given a 32-byte radio key, each agent signs the states it
publishes and each receiver drops, and counts, what fails a check:

- The payload is the state's JSON (``VehicleState``) whose last two members are ``counter``,
  the sender's counter, and ``tag``: 64 hex digits of HMAC-SHA256(key, DOMAIN || topic || 0 ||
  body), where body is the payload's exact bytes up to the tag, closed by ``}``. The tag thus
  covers every field, sysid and time included, the counter, and the topic (a state moved to
  another vehicle's topic fails). It is checked on the bytes received, before the JSON is
  parsed: nothing is re-serialised, and a flood of forgeries costs one HMAC each.
- ``counter``: per sending sysid, larger in every state signed: the wall clock in
  microseconds when the sender starts, then one more per state (and never behind the wall
  clock), so a restarted agent's states are newer than its previous life's.
- A receiver keeps the last counter accepted of each sysid: a state whose counter is not
  newer is a replay. It is recorded only once the state passes every check (tag, topic,
  source, date): a forged or mis-dated state can never make genuine ones look replayed.
- A state dated more than ``ahead_s`` past the receiver's clock (agent/neighbours.py
  ``LOCKSTEP_AHEAD_S`` / ``REALTIME_AHEAD_S``) is dropped: held, it would hide every genuine
  state until its date.

Interface:
    RADIO_KEY_ENV ($FSITL_RADIO_KEY); add_radio_key_arguments(parser);
    radio_key_from_args(args, environ) -> (key | None, where it came from)
    StateSigner(key).sign(topic, state) -> bytes; tagged(key, topic, body) -> bytes
    Verdict; StateCheck(key | None).check(topic, payload, newest_s) -> (Verdict, state|None)
    CHECKS_OFF_ENV: set to 1 in a test only, it turns every check off (tests/closedloop
    test_mqtt_attacker.py proves with it that the checks are what holds the flight)
"""

from __future__ import annotations

import argparse
import enum
import hashlib
import hmac
import os
import time
from collections.abc import Mapping
from typing import Final

from scenarios.mqtt import ValidationError, VehicleState, sysid_of_topic
from scenarios.signing import KEY_ENV, add_key_arguments, key_from, key_from_args

RADIO_KEY_ENV: Final = "FSITL_RADIO_KEY"
CHECKS_OFF_ENV: Final = "FSITL_TEST_RADIO_CHECKS_OFF"
DOMAIN: Final = b"fsitl-mqtt-state-v1\0"
# the radio key derived from a MAVLink signing key: another key for another use, so a tag
# of one protocol is never a valid tag of the other
DERIVE_LABEL: Final = b"fsitl mqtt radio key v1"
MAX_STATE_BYTES: Final = 2048  # a state is ~450 bytes signed; more is not a state
_TAG_HEAD: Final = b',"tag":"'
_TAG_HEX: Final = 64
_TAG_SUFFIX_LEN: Final = len(_TAG_HEAD) + _TAG_HEX + 2  # ..."tag":"<64 hex>"}
_HEX: Final = frozenset(b"0123456789abcdef")
_BRIDGE: Final = b'"source":"bridge"'  # as VehicleState.to_json writes it


def add_radio_key_arguments(parser: argparse.ArgumentParser) -> None:
    add_key_arguments(parser, flag="radio-key", env=RADIO_KEY_ENV, what="radio key",
                      purpose="MQTT radio key: states are signed and checked with it "
                              "(default: derived from the MAVLink signing key, if any)")


def add_radio_client_arguments(parser: argparse.ArgumentParser, flag: str, purpose: str,
                               prefix_of: str) -> None:
    """What every client of the radio's states takes (the agents, `fsitl run`, `fsitl
    monitor`): the broker (``flag``), the topic prefix, the radio key, TLS and credentials."""
    from scenarios.mqtt_session import add_mqtt_arguments, broker_arg

    parser.add_argument(flag, type=broker_arg, default=None, metavar="BROKER",
                        help=f"{purpose}: HOST:PORT, mqtt://HOST[:PORT] or "
                             "mqtts://HOST[:PORT] (TLS)")
    parser.add_argument("--mqtt-prefix", default="fsitl", metavar="PREFIX",
                        help=f"topic prefix of {prefix_of} (default fsitl)")
    add_radio_key_arguments(parser)
    add_mqtt_arguments(parser)


def derive_radio_key(signing_key: bytes) -> bytes:
    return hmac.new(signing_key, DERIVE_LABEL, hashlib.sha256).digest()


def radio_key_from_args(args: argparse.Namespace,
                        environ: Mapping[str, str] = os.environ) -> tuple[bytes | None, str]:
    """The radio key and where it came from: --radio-key(-file), $FSITL_RADIO_KEY, else
    derived from the MAVLink signing key (its flags or $FSITL_SIGNING_KEY), else None.
    ValueError for a malformed environment key."""
    key = key_from(args, flag="radio-key", env=RADIO_KEY_ENV, what="radio key",
                   environ=environ)
    if key is not None:
        given = getattr(args, "radio_key", None) or getattr(args, "radio_key_from_file", None)
        return key, "--radio-key" if given else f"${RADIO_KEY_ENV}"
    signing = key_from_args(args, environ)
    if signing is not None:
        return derive_radio_key(signing), f"the MAVLink signing key (or ${KEY_ENV})"
    return None, "none"


def checks_off(environ: Mapping[str, str] = os.environ) -> bool:
    return environ.get(CHECKS_OFF_ENV) == "1"


def _tag(key: bytes, topic: str, body: bytes) -> bytes:
    return hmac.new(key, DOMAIN + topic.encode() + b"\0" + body, hashlib.sha256).digest()


class StateSigner:
    """Signs the states one host publishes: a counter per sysid (module doc)."""

    def __init__(self, key: bytes) -> None:
        self._key = key
        self._counter: dict[int, int] = {}

    def sign(self, topic: str, state: VehicleState) -> bytes:
        now_us = time.time_ns() // 1000
        counter = max(self._counter.get(state.sysid, 0) + 1, now_us)
        self._counter[state.sysid] = counter
        body = state.model_copy(update={"counter": counter, "tag": None}).to_json()
        return tagged(self._key, topic, body)


def tagged(key: bytes, topic: str, body: bytes) -> bytes:
    """``body`` (a JSON object's bytes, ending ``}``) with the tag as its last member."""
    return body[:-1] + _TAG_HEAD + _tag(key, topic, body).hex().encode() + b'"}'


class Verdict(enum.Enum):
    OK = "ok"
    OVERSIZED = "oversized"
    UNSIGNED = "unsigned"
    BAD_TAG = "bad_tag"
    INVALID = "invalid"  # not JSON, not a state, NaN or out-of-range fields
    WRONG_TOPIC = "wrong_topic"  # sysid not the topic's
    OTHERS = "others"  # a state of mqtt-bridge (the dashboard feed shares the topic)
    REPLAYED = "replayed"  # counter not newer than the last accepted of its sysid
    FUTURE = "future"  # dated too far past the receiver's clock


class StateCheck:
    """The receiver's checks on one payload (module doc), in order: size, tag (with a key),
    decoding, topic, source, counter (with a key), date. ``enabled`` False accepts anything
    that decodes (CHECKS_OFF_ENV: a test's control run)."""

    def __init__(self, key: bytes | None, *, enabled: bool = True,
                 max_bytes: int = MAX_STATE_BYTES) -> None:
        self.key = key
        self.enabled = enabled
        self.max_bytes = max_bytes
        self.last_counter: dict[int, int] = {}

    def _tag_ok(self, topic: str, payload: bytes) -> Verdict:
        n = len(payload)
        if (n <= _TAG_SUFFIX_LEN or not payload.endswith(b'"}')
                or payload[n - _TAG_SUFFIX_LEN:n - _TAG_HEX - 2] != _TAG_HEAD):
            return Verdict.UNSIGNED
        tag_hex = payload[n - _TAG_HEX - 2:n - 2]
        if not _HEX.issuperset(tag_hex):
            return Verdict.BAD_TAG
        body = payload[:n - _TAG_SUFFIX_LEN] + b"}"
        assert self.key is not None
        if not hmac.compare_digest(_tag(self.key, topic, body), bytes.fromhex(tag_hex.decode())):
            return Verdict.BAD_TAG
        return Verdict.OK

    def check(self, topic: str, payload: bytes,
              newest_s: float) -> tuple[Verdict, VehicleState | None]:
        """The verdict on a payload heard on ``topic``; ``newest_s``: the latest sample time
        the receiver takes (its clock plus the bound)."""
        if len(payload) > self.max_bytes and self.enabled:
            return Verdict.OVERSIZED, None
        if self.key is not None and self.enabled:
            verdict = self._tag_ok(topic, payload)
            if verdict is Verdict.UNSIGNED and _BRIDGE in payload:
                # the bridge's feed, unsigned by design (it holds no key): not the radio's,
                # and not an attack to count (a forgery so marked is dropped all the same)
                return Verdict.OTHERS, None
            if verdict is not Verdict.OK:
                return verdict, None
        try:
            state = VehicleState.model_validate_json(payload)
        except ValidationError:
            return Verdict.INVALID, None
        if sysid_of_topic(topic) != state.sysid:
            return Verdict.WRONG_TOPIC, None
        if state.source != "agent":
            return Verdict.OTHERS, None
        if not self.enabled:
            return Verdict.OK, state
        if self.key is not None:
            last = self.last_counter.get(state.sysid)
            if state.counter is None:  # (a tag without a counter: a signer's bug)
                return Verdict.UNSIGNED, None
            if last is not None and state.counter <= last:
                return Verdict.REPLAYED, None
        if state.time_s > newest_s:
            return Verdict.FUTURE, None
        if self.key is not None and state.counter is not None:
            self.last_counter[state.sysid] = state.counter
        return Verdict.OK, state
