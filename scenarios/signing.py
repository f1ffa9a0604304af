"""MAVLink 2 message signing: the shared key, signing what a process sends, checking what it gets.

Both ends of a link need the same 32-byte secret: the fdm checks, the agents and ground
stations sign. What lives here is what they agree on (the flag set, the key's formats, the
environment variable `fsitl run` hands the key down by) and the signing spec's two halves:

- ``sign_outgoing(mav, key, link_id)`` makes a pymavlink encoder sign every frame;
  ``refresh_timestamp(mav)`` keeps its timestamp on the wall clock (pymavlink only adds 1 per
  frame, so a long run would fall minutes behind and a restarted receiver refuse it).
- ``SignatureCheck(key)`` checks one received frame by the spec's rules: HMAC over header,
  payload, CRC, link id and timestamp; the timestamp must exceed the last one accepted on its
  stream (link id, sysid, compid), and a stream never seen must be no more than a minute behind
  the receiver's clock. pymavlink's own check is not used: it records a frame's timestamp
  before verifying its signature, so one forged frame with a far-future timestamp would make
  every genuine frame of that stream a "replay" afterwards.

Interface:
    KEY_ENV                                   # FSITL_SIGNING_KEY: hex key from `fsitl run`
    parse_key_hex(text) -> bytes, read_key_file(path) -> bytes   # ValueError naming the fault
    add_signing_arguments(parser); key_from_args(args, environ) -> bytes | None
    add_key_arguments(parser, flag=, env=, what=, purpose=); key_from(args, flag=, ...):
        the same for any fsitl key (the MQTT radio's: scenarios/mqtt_auth.py)
    signing_timestamp(unix_s) -> int          # the spec's 10 us units since 2015-01-01
    sign_outgoing(mav, key, link_id); refresh_timestamp(mav)
    Verdict; SignatureCheck(key, now=time.time).check(frame: bytes) -> Verdict
"""

from __future__ import annotations

import argparse
import enum
import hashlib
import hmac
import os
import struct
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:  # the CLIs import this module; pymavlink's dialect costs ~0.2 s to import
    from pymavlink.dialects.v20 import common as mavlink2

KEY_BYTES: Final = 32
KEY_ENV: Final = "FSITL_SIGNING_KEY"
SIGNING_EPOCH_UNIX_S: Final = 1_420_070_400  # 2015-01-01T00:00:00Z
NEW_STREAM_WINDOW: Final = 6_000_000  # one minute in 10 us units (the spec's limit)
_SIGNATURE_LEN: Final = 13  # link id (1) + timestamp (6) + signature (6)
_V2_HEADER_LEN: Final = 10
_MAGIC_V2: Final = 0xFD
_IFLAG_SIGNED: Final = 0x01


def parse_key_hex(text: str, what: str = "signing key") -> bytes:
    """A 32-byte key from 64 hex digits; ValueError naming what is wrong (``what`` the key)."""
    digits = text.strip()
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise ValueError(f"{what} must be hexadecimal (64 hex digits)") from None
    if len(key) != KEY_BYTES:
        raise ValueError(f"{what} must be {KEY_BYTES} bytes (64 hex digits), "
                         f"got {len(key)} bytes")
    return key


def read_key_file(path: str | Path, what: str = "signing key") -> bytes:
    """The key in a file: 64 hex digits (whitespace around them ignored)."""
    try:
        text = Path(path).read_text(encoding="ascii", errors="strict")
    except (OSError, UnicodeDecodeError) as err:
        why = err.strerror if isinstance(err, OSError) and err.strerror else "not ASCII text"
        raise ValueError(f"cannot read {what} file {path}: {why}") from None
    try:
        return parse_key_hex(text, what)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def add_key_arguments(parser: argparse.ArgumentParser, *, flag: str, env: str, what: str,
                      purpose: str) -> None:
    """``--<flag> HEX | --<flag>-file PATH`` for a 32-byte key (a bad key is argparse's
    exit 2); the values land in ``<flag>`` and ``<flag>_from_file`` (dashes as underscores).
    Every fsitl key (MAVLink signing, the MQTT radio's) is given this one way."""
    dest = flag.replace("-", "_")

    def key_arg(text: str) -> bytes:
        try:
            return parse_key_hex(text, what)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    def key_file_arg(text: str) -> bytes:
        try:
            return read_key_file(text, what)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    group = parser.add_mutually_exclusive_group()
    group.add_argument(f"--{flag}", type=key_arg, default=None, metavar="HEX", dest=dest,
                       help=f"{purpose}, 64 hex digits (32 bytes); visible to ps, "
                            f"prefer --{flag}-file or ${env}")
    group.add_argument(f"--{flag}-file", type=key_file_arg, default=None, metavar="PATH",
                       dest=f"{dest}_from_file",
                       help=f"file holding the {what} as 64 hex digits")


def key_from(args: argparse.Namespace, *, flag: str, env: str, what: str,
             environ: Mapping[str, str] = os.environ) -> bytes | None:
    """The key of ``add_key_arguments``' flags, else of ``$env``, else None.

    Raises ValueError for a malformed environment key (the flags are checked by argparse).
    """
    dest = flag.replace("-", "_")
    key: bytes | None = getattr(args, dest, None) or getattr(args, f"{dest}_from_file", None)
    if key is not None:
        return key
    text = environ.get(env)
    if text:
        try:
            return parse_key_hex(text, what)
        except ValueError as err:
            raise ValueError(f"${env}: {err}") from None
    return None


def add_signing_arguments(parser: argparse.ArgumentParser) -> None:
    """--signing-key HEX | --signing-key-file PATH (a bad key is argparse's exit 2)."""
    add_key_arguments(parser, flag="signing-key", env=KEY_ENV, what="signing key",
                      purpose="MAVLink 2 signing key")


def key_from_args(args: argparse.Namespace,
                  environ: Mapping[str, str] = os.environ) -> bytes | None:
    """The key of the flags, else of $FSITL_SIGNING_KEY, else None (no signing).

    Raises ValueError for a malformed environment key (the flags are checked by argparse).
    """
    return key_from(args, flag="signing-key", env=KEY_ENV, what="signing key",
                    environ=environ)


def signing_timestamp(unix_s: float) -> int:
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 1e5))


def sign_outgoing(mav: mavlink2.MAVLink, key: bytes, link_id: int) -> None:
    """Make ``mav`` sign every frame it packs with ``key`` on ``link_id``."""
    mav.signing.secret_key = key
    mav.signing.link_id = link_id & 0xFF
    mav.signing.sign_outgoing = True
    refresh_timestamp(mav)


def refresh_timestamp(mav: mavlink2.MAVLink, unix_s: float | None = None) -> None:
    """Bring the encoder's signing timestamp up to the wall clock (never backwards)."""
    now = signing_timestamp(time.time() if unix_s is None else unix_s)
    mav.signing.timestamp = max(mav.signing.timestamp, now)


class Verdict(enum.Enum):
    OK = "signed"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"
    REPLAY = "replayed (old timestamp)"
    STALE_STREAM = "new stream more than a minute old"


_TS = struct.Struct("<IH")


class SignatureCheck:
    """The receiving half of the signing spec for one system (one per vehicle).

    Streams are keyed (link id, sysid, compid), shared by every physical link of the vehicle,
    so a frame captured on one link and replayed on another is a replay too. A stream's
    timestamp and the local clock move only on frames whose signature verifies.
    """

    def __init__(self, key: bytes, now: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes")
        self._key = key
        self._now = now
        self._local = signing_timestamp(now())
        self.streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray) -> Verdict:
        """The verdict on one whole MAVLink frame as received (a v1 frame is unsigned)."""
        if (len(frame) < _V2_HEADER_LEN + 2 + _SIGNATURE_LEN
                or frame[0] != _MAGIC_V2 or not frame[2] & _IFLAG_SIGNED):
            return Verdict.UNSIGNED
        link_id = frame[-13]
        low, high = _TS.unpack_from(frame, len(frame) - 12)
        timestamp = low | (high << 32)
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return Verdict.BAD_SIGNATURE
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return Verdict.REPLAY
        else:
            self._local = max(self._local, signing_timestamp(self._now()))
            if timestamp + NEW_STREAM_WINDOW < self._local:
                return Verdict.STALE_STREAM
        self.streams[stream] = timestamp
        self._local = max(self._local, timestamp)
        return Verdict.OK
