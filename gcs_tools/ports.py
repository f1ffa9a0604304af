"""Free UDP ports chosen at run time, so parallel runs and tests never collide, and which of
them a process has bound (``bound_udp_ports``: fsitl run waits for its agents' ports)."""

from __future__ import annotations

import contextlib
import random
import socket
from collections.abc import Iterable
from pathlib import Path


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


_PROC_UDP = (Path("/proc/net/udp"), Path("/proc/net/udp6"))


def bound_udp_ports(ports: Iterable[int]) -> set[int]:
    """Which of ``ports`` some socket has bound (UDP, this network namespace). Read from the
    kernel's socket table where there is one: a check that binds the port itself holds it
    for an instant, and a process binding it at that instant fails (an agent host exited 2
    so once). Elsewhere, that bind (a port we cannot bind is taken)."""
    wanted = set(ports)
    tables = [p for p in _PROC_UDP if p.exists()]
    if tables:
        found: set[int] = set()
        for table in tables:
            with contextlib.suppress(OSError):
                for line in table.read_text().splitlines()[1:]:
                    fields = line.split()
                    if len(fields) > 1 and ":" in fields[1]:
                        found.add(int(fields[1].rsplit(":", 1)[1], 16))
        return wanted & found
    taken: set[int] = set()
    for port in wanted:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                taken.add(port)
    return taken
