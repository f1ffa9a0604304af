"""The signing spec's receiving rules (scenarios/signing.py) on frames pymavlink signs, and the
key flags' one-line errors (exit 2) on every command that takes them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as M  # noqa: N812 - MAVLink's own spelling

from scenarios.signing import (
    KEY_ENV,
    NEW_STREAM_WINDOW,
    SignatureCheck,
    Verdict,
    parse_key_hex,
    read_key_file,
    sign_outgoing,
    signing_timestamp,
)

KEY = bytes(range(32))
NOW_S = 1_800_000_000.0
REPO = Path(__file__).resolve().parents[2]


def _encoder(key: bytes | None, link_id: int = 1, sysid: int = 2,
             timestamp: int | None = None) -> M.MAVLink:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=191)
    if key is not None:
        sign_outgoing(mav, key, link_id)
        mav.signing.timestamp = signing_timestamp(NOW_S) if timestamp is None else timestamp
    return mav


def _frame(mav: M.MAVLink) -> bytes:
    return bytes(M.MAVLink_param_set_message(2, 1, b"ASPD_MAX", 20.0, 9).pack(mav))


def _check() -> SignatureCheck:
    return SignatureCheck(KEY, now=lambda: NOW_S)


def test_signed_frames_pass_in_order_and_replays_do_not() -> None:
    check = _check()
    mav = _encoder(KEY)
    first, second = _frame(mav), _frame(mav)
    assert check.check(first) is Verdict.OK
    assert check.check(second) is Verdict.OK
    assert check.check(first) is Verdict.REPLAY  # captured and sent again
    assert check.check(second) is Verdict.REPLAY
    # what pymavlink's own check makes of them (its receiver agrees on genuine frames)
    rx = M.MAVLink(None)
    rx.signing.secret_key = KEY
    assert rx.parse_buffer(_frame(_encoder(KEY, timestamp=signing_timestamp(NOW_S) + 9)))


def test_unsigned_wrong_key_and_tampered_frames_fail() -> None:
    check = _check()
    assert check.check(_frame(_encoder(None))) is Verdict.UNSIGNED
    assert check.check(_frame(_encoder(bytes(32)))) is Verdict.BAD_SIGNATURE
    tampered = bytearray(_frame(_encoder(KEY)))
    tampered[12] ^= 0x01  # one payload bit
    assert check.check(bytes(tampered)) is Verdict.BAD_SIGNATURE
    assert check.check(b"\xfd\x01") is Verdict.UNSIGNED  # too short to carry a signature


def test_streams_are_per_link_sysid_compid() -> None:
    check = _check()
    t = signing_timestamp(NOW_S)
    assert check.check(_frame(_encoder(KEY, link_id=1, timestamp=t))) is Verdict.OK
    # the same timestamp on another link or from another system is another stream
    assert check.check(_frame(_encoder(KEY, link_id=2, timestamp=t))) is Verdict.OK
    assert check.check(_frame(_encoder(KEY, sysid=3, timestamp=t))) is Verdict.OK
    assert check.check(_frame(_encoder(KEY, link_id=1, timestamp=t))) is Verdict.REPLAY


def test_a_new_stream_more_than_a_minute_old_is_refused() -> None:
    check = _check()
    t = signing_timestamp(NOW_S)
    old = _frame(_encoder(KEY, link_id=5, timestamp=t - NEW_STREAM_WINDOW - 10))
    assert check.check(old) is Verdict.STALE_STREAM
    recent = _frame(_encoder(KEY, link_id=6, timestamp=t - NEW_STREAM_WINDOW + 100))
    assert check.check(recent) is Verdict.OK


def test_a_forged_future_timestamp_does_not_poison_the_stream() -> None:
    """pymavlink records the timestamp before checking the signature; the spec does not."""
    check = _check()
    t = signing_timestamp(NOW_S)
    forged = _frame(_encoder(bytes(32), timestamp=t + 10**9))
    assert check.check(forged) is Verdict.BAD_SIGNATURE
    assert check.check(_frame(_encoder(KEY, timestamp=t))) is Verdict.OK


def test_key_formats(tmp_path: Path) -> None:
    assert parse_key_hex("  " + KEY.hex().upper() + "\n") == KEY
    with pytest.raises(ValueError, match="32 bytes"):
        parse_key_hex("abcd")
    with pytest.raises(ValueError, match="hexadecimal"):
        parse_key_hex("zz" * 32)
    path = tmp_path / "k"
    path.write_text(KEY.hex())
    assert read_key_file(path) == KEY
    with pytest.raises(ValueError, match="cannot read"):
        read_key_file(tmp_path / "missing")


@pytest.mark.parametrize("command", ["fdm", "agent --id 1", "run"])
@pytest.mark.parametrize(("args", "env", "message"), [
    (["--signing-key", "abcd"], None, "must be 32 bytes"),
    (["--signing-key", "xy" * 32], None, "must be hexadecimal"),
    (["--signing-key-file", "/nonexistent/key"], None, "cannot read signing key file"),
    ([], "12", f"${KEY_ENV}: signing key must be 32 bytes"),
])
def test_bad_keys_exit_2_with_one_line(command: str, args: list[str], env: str | None,
                                       message: str, tmp_path: Path) -> None:
    environ = {k: v for k, v in os.environ.items() if k != KEY_ENV}
    if env is not None:
        environ[KEY_ENV] = env
    proc = subprocess.run([sys.executable, "-m", "gcs_tools", *command.split(), *args,
                           *(["--out", str(tmp_path / "o")] if command == "run" else [])],
                          cwd=REPO, env=environ, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert message in lines[-1]  # one line says what is wrong (after argparse's usage)
    if env is not None:
        assert len(lines) == 1
