"""Free UDP ports chosen at run time, so parallel runs and tests never collide."""

from __future__ import annotations

import random
import socket


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_udp_block(count: int, host: str = "127.0.0.1", attempts: int = 200) -> int:
    """First port of ``count`` consecutive free UDP ports (agents listen on base + s - 1)."""
    rng = random.Random()
    for _ in range(attempts):
        base = rng.randrange(20000, 60000 - count)
        socks: list[socket.socket] = []
        try:
            for port in range(base, base + count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no block of {count} free UDP ports found on {host}")
