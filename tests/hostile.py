"""Hostile UDP input for the tests of issue 11: a seeded corpus and a paced flood.

``corpus(seed)``: random bytes, random bytes behind a MAVLink magic byte, well-formed frames
with NaN / infinite / out-of-range fields and foreign or broadcast target sysids, and
truncated and bit-flipped copies of them. ``flood(sock, addr, rate_hz, seconds, corpus)``
sends the corpus round and round at the rate (in bursts every millisecond) and returns the
rate achieved (a loaded machine may not reach it).
"""

from __future__ import annotations

import math
import random
import socket
import time

from pymavlink.dialects.v20 import common as M  # noqa: N812 - MAVLink's own spelling


def _frames(rng: random.Random) -> list[bytes]:
    out = []
    nan, inf = math.nan, math.inf
    for sysid in (1, 2, 3, 0, 77, 255):
        mav = M.MAVLink(None, srcSystem=rng.choice([sysid, 255, 9]), srcComponent=191)
        msgs = [
            M.MAVLink_set_position_target_local_ned_message(
                rng.randrange(2**32), sysid, 1, M.MAV_FRAME_LOCAL_NED, 0b110111000111,
                nan, inf, -inf, nan, 1e38, -1e38, 0, 0, 0, 0, 0),
            M.MAVLink_set_attitude_target_message(rng.randrange(2**32), sysid, 1, 7,
                                                  [nan, 0.0, inf, 0.0], 0, 0, 0, nan),
            M.MAVLink_param_set_message(sysid, 1, b"ASPD_MAX", nan, 9),
            M.MAVLink_param_set_message(sysid, 1, b"FS_TIMEOUT_S", -1e30, 9),
            M.MAVLink_command_long_message(sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           33.0, -inf, nan, 0, 0, 0, 0),
            M.MAVLink_command_long_message(sysid, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0,
                                           21196.0, 0, 0, 0, 0, 0),
            M.MAVLink_mission_count_message(sysid, 1, 65535, 0),
            M.MAVLink_mission_item_int_message(sysid, 1, 0, 3, 16, 0, 1, nan, inf, 0, 0,
                                               2**31 - 1, -2**31, nan, 0),
            M.MAVLink_global_position_int_message(rng.randrange(2**32), 2**31 - 1, -2**31,
                                                  2**31 - 1, -2**31, 32767, -32768, 0, 65535),
            M.MAVLink_attitude_message(rng.randrange(2**32), nan, inf, -inf, nan, 0, 0),
            M.MAVLink_heartbeat_message(rng.randrange(256), rng.randrange(256), 255,
                                        2**32 - 1, 255, 3),
            M.MAVLink_param_value_message(b"ASPD_MIN", nan, 9, 65535, 65535),
            M.MAVLink_system_time_message(2**64 - 1, 2**32 - 1),
        ]
        out += [bytes(m.pack(mav)) for m in msgs]
    return out


def corpus(seed: int = 11, n_random: int = 300) -> list[bytes]:
    rng = random.Random(seed)
    frames = _frames(rng)
    out = [rng.randbytes(rng.randrange(0, 1400)) for _ in range(n_random)]
    out += [b"\xfd" + rng.randbytes(rng.randrange(0, 300)) for _ in range(n_random)]
    out += [b"\xfe" + rng.randbytes(rng.randrange(0, 300)) for _ in range(n_random // 3)]
    out += frames
    out += [b"".join(rng.sample(frames, 5)) for _ in range(50)]
    for f in frames:
        out.append(f[:rng.randrange(1, len(f))])  # truncated
        flipped = bytearray(f)
        flipped[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
        out.append(bytes(flipped))
    out += [b"", b"\xfd", b"\xfd\xff" + b"\x00" * 8]
    rng.shuffle(out)
    return out


def flood(sock: socket.socket, addr: tuple[str, int], rate_hz: float, seconds: float,
          datagrams: list[bytes]) -> float:
    """Send datagrams at rate_hz for seconds; returns the rate achieved."""
    sent = 0
    k = 0
    t0 = time.monotonic()
    end = t0 + seconds
    while (now := time.monotonic()) < end:
        due = int((now - t0) * rate_hz) - sent
        for _ in range(min(due, 2000)):
            try:  # noqa: SIM105 - suppress() would cost the flood's loop ~1 us a datagram
                sock.sendto(datagrams[k], addr)
            except OSError:
                pass  # our send buffer is full: the flood goes on
            sent += 1
            k = (k + 1) % len(datagrams)
        if due <= 0:
            time.sleep(0.0005)
    return sent / (time.monotonic() - t0)


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.hostile HOST PORT RATE_HZ SECONDS [corpus|flood]``: prints the rate.

    Its own process, so a test's threads are not starved while it floods.
    """
    import sys

    args = sys.argv[1:] if argv is None else argv
    host, port, rate_hz, seconds = args[0], int(args[1]), float(args[2]), float(args[3])
    data = corpus()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        if len(args) > 4 and args[4] == "corpus":  # each datagram of the corpus once
            seconds = len(data) / rate_hz
        print("ready", flush=True)  # start-up (imports, corpus) is over: the flood starts
        achieved = flood(sock, (host, port), rate_hz, seconds, data)
    print(f"{achieved:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
