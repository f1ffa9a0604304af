"""gcs_tools/ports.py: free ports, and which ports are bound, checked without binding them."""

from __future__ import annotations

import socket

import pytest

from gcs_tools import ports


def test_bound_udp_ports_names_the_bound_ones_only() -> None:
    base = ports.free_udp_block(3)
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("127.0.0.1", base + 1))
    try:
        assert ports.bound_udp_ports([base, base + 1, base + 2]) == {base + 1}
    finally:
        held.close()
    assert ports.bound_udp_ports([base + 1]) == set()


def test_checking_a_port_never_takes_it() -> None:
    """While a port is checked (over and over, as fsitl run waits for its agents), a process
    binding it must succeed: the check reads the kernel's socket table (Linux)."""
    base = ports.free_udp_block(1)
    if not any(p.exists() for p in ports._PROC_UDP):
        pytest.skip("no socket table here: the check binds, and the agents retry (agent/link)")
    import threading

    stop = threading.Event()

    def check() -> None:
        while not stop.is_set():
            ports.bound_udp_ports([base])

    checker = threading.Thread(target=check)
    checker.start()
    try:
        for _ in range(200):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", base))  # raises if a check held it
    finally:
        stop.set()
        checker.join()
