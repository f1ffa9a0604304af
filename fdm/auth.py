"""Which received messages a vehicle obeys when it has a signing key, and what it refused.

One concern: the vehicle's authorisation of its input. Without a key every message is
admitted (today's behaviour, unchanged). With a key, only frames whose MAVLink 2 signature
verifies (scenarios/signing.py SignatureCheck: the key, the stream's timestamp) are admitted,
except pure reads that change nothing and answer only the asker (HEARTBEAT and the parameter
reads), as ArduPilot lets unsigned RADIO_STATUS through. Commands, mode changes, PARAM_SET,
setpoints, mission uploads and clears, and SETUP_SIGNING all need a signature.

Interface:
    UNSIGNED_ALLOWED                      # message types admitted without a signature
    Authoriser(key: bytes | None)
        .admit(msg) -> Verdict | None     # None: admitted; else why not (counted)
        .rejected                         # refused messages (SYS_STATUS errors_comm)
        .first_refusal() -> str | None    # the one STATUSTEXT to send, once
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from scenarios.signing import SignatureCheck, Verdict

UNSIGNED_ALLOWED = frozenset({"HEARTBEAT", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"})


@dataclass
class Authoriser:
    key: bytes | None
    now: Callable[[], float] | None = None  # wall clock of the signing spec (tests pin it)
    rejected: int = 0
    _check: SignatureCheck | None = field(init=False, default=None)
    _first: str | None = field(init=False, default=None)
    _reported: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        if self.key is not None:
            self._check = (SignatureCheck(self.key) if self.now is None
                           else SignatureCheck(self.key, self.now))

    @property
    def signing(self) -> bool:
        return self._check is not None

    def admit(self, msg: mavlink2.MAVLink_message) -> Verdict | None:
        if self._check is None:
            return None
        verdict = self._check.check(msg.get_msgbuf())
        if verdict is Verdict.OK:
            return None
        if verdict is Verdict.UNSIGNED and msg.get_type() in UNSIGNED_ALLOWED:
            return None
        self.rejected += 1
        if self._first is None:
            self._first = (f"Signing: refused {verdict.name.lower()} {msg.get_type()} "
                           f"from {msg.get_srcSystem()}")
        return verdict

    def first_refusal(self) -> str | None:
        """The STATUSTEXT of the first refusal, returned once (later ones are only counted)."""
        if self._first is None or self._reported:
            return None
        self._reported = True
        return self._first
