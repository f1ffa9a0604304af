"""agent.link.receive (many links' datagrams, GLOBAL_POSITION_INT decoded column-wise) against
AgentLink.drain (pymavlink, one link at a time), over real sockets: the same messages in the
same order, the same vehicle address learnt, the same count of what was dropped, on the
fdm's kind of datagrams (own telemetry and ~20 relayed neighbours) and on hostile ones."""

from __future__ import annotations

import socket
from typing import Any

import numpy as np
import pytest

from agent import link as link_module
from agent.link import AgentLink, GlobalPosition, StreamRow, receive
from scenarios.signing import sign_outgoing
from tests.scenarios.test_mavwire import _datagram, _position

from pymavlink.dialects.v20 import common as mavlink2  # isort: skip

M = mavlink2


def _fdm_datagram(rng: np.random.Generator, own: int) -> bytes:
    """Own telemetry, then neighbours' positions, as an fdm agent link carries them."""
    mav = M.MAVLink(None, srcSystem=own, srcComponent=1)
    out = [M.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav),
           _position(rng).pack(mav)]
    for j in rng.choice(np.arange(1, 200), size=int(rng.integers(0, 25)), replace=False):
        nb = M.MAVLink(None, srcSystem=int(j), srcComponent=1)
        nb.seq = int(rng.integers(0, 256))
        out.append(_position(rng).pack(nb))
    if rng.random() < 0.2:  # a signed one, and one from another component
        signed = M.MAVLink(None, srcSystem=own, srcComponent=1)
        sign_outgoing(signed, bytes(32), 0)
        out.append(_position(rng).pack(signed))
        out.append(_position(rng).pack(M.MAVLink(None, srcSystem=own, srcComponent=190)))
    out.append(M.MAVLink_vfr_hud_message(15.0, 15.5, 90, 50, 300.0, -0.25).pack(mav))
    for extra in (M.MAVLink_local_position_ned_message(7, 1.5, -2.25, 3.0, 0.5, 0.0, -1e-3),
                  M.MAVLink_servo_output_raw_message(9, 0, *range(1000, 2600, 100)),
                  M.MAVLink_battery_status_message(0, 1, 2, 3, [4] * 10, 5, 6, 7, 8)):
        if rng.random() < 0.5:
            out.append(extra.pack(mav))
    if rng.random() < 0.1:
        out.append(M.MAVLink_heartbeat_message(1, 12, 217, 0x03040000, 4, 3).pack(mav))
    out.append(M.MAVLink_system_time_message(1, 5).pack(mav))
    return b"".join(bytes(b) for b in out)


def _same(a: Any, b: Any, got: Any) -> None:
    """b: a drained pymavlink message; a: receive's item (a row or a message)."""
    if isinstance(a, StreamRow):  # the message's type, source and every field, as pymavlink's
        assert not b._signed
        assert (a.kind, a.src, a.compid) == (b.get_type(), b.get_srcSystem(),
                                             b.get_srcComponent())
        assert a.fields._asdict() == {f: getattr(b, f) for f in b.get_fieldnames()}
        assert all(type(v) is type(getattr(b, f)) for f, v in a.fields._asdict().items())
    elif isinstance(a, int):
        assert b.get_type() == "GLOBAL_POSITION_INT" and not b._signed
        assert (got.sysid[a], got.compid[a]) == (b.get_srcSystem(), b.get_srcComponent())
        assert got.time_boot_ms[a] == b.time_boot_ms
        assert got.position(a) == GlobalPosition(*(getattr(b, f) for f in GlobalPosition._fields))
    else:  # the same object as pymavlink's, attribute for attribute
        assert type(a) is type(b)
        assert {**vars(a), "_header": vars(a._header)} == {**vars(b), "_header": vars(b._header)}


@pytest.mark.parametrize("column_wise_from", [0, link_module.COLUMN_WISE_FROM_BYTES])
def test_receive_is_drain(column_wise_from: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every pass column-wise (0), or as run (small passes by pymavlink)."""
    monkeypatch.setattr(link_module, "COLUMN_WISE_FROM_BYTES", column_wise_from)
    rng = np.random.default_rng(21)
    n = 6
    pairs = [(AgentLink(s, "127.0.0.1", 0), AgentLink(s, "127.0.0.1", 0)) for s in range(1, n + 1)]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.bind(("127.0.0.1", 0))
        rows = streamed = 0
        for _ in range(15):
            for k, (a, b) in enumerate(pairs):
                for _ in range(int(rng.integers(0, 4))):
                    data = _fdm_datagram(rng, k + 1) if rng.random() < 0.7 else _datagram(rng)
                    for link in (a, b):
                        tx.sendto(data, link.sock.getsockname())
            # (read's time bound, 5 ms, would cut a pass short on a loaded machine: not tested here)
            got = receive([(a, a.read(max_s=60.0)) for a, _ in pairs])
            rows += got.positions.size
            for (a, b), items in zip(pairs, got.items, strict=True):
                ref = b.drain(max_s=60.0)
                streamed += sum(isinstance(x, StreamRow) for x in items)
                assert len(items) == len(ref)
                for x, y in zip(items, ref, strict=True):
                    _same(x, y, got)
                assert a.vehicle_addr == b.vehicle_addr
                assert a.dropped == b.dropped
        assert rows > 500
        assert streamed > 100  # own streams decoded column-wise (ATTITUDE, VFR_HUD, ...)
        assert all(a.vehicle_addr is not None for a, _ in pairs)
        assert sum(a.dropped for a, _ in pairs) > 5
    finally:
        tx.close()
        for a, b in pairs:
            a.close()
            b.close()


def test_a_port_busy_for_a_moment_is_retried_and_one_that_stays_taken_fails() -> None:
    """A launcher's listening check binds the port for an instant (fsitl run's); the agent's
    bind at that moment retries instead of failing. A port held longer than BIND_RETRY_S
    fails with the bind's error (test_process: exit 2, naming the agent)."""
    import threading

    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = int(holder.getsockname()[1])
    release = threading.Timer(link_module.BIND_RETRY_S / 5, holder.close)
    release.start()
    try:
        link = AgentLink(2, "127.0.0.1", port)  # the holder lets go while it retries
        assert link.sock.getsockname()[1] == port
        link.close()
    finally:
        release.join()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        with pytest.raises(OSError):
            AgentLink(2, "127.0.0.1", int(taken.getsockname()[1]))
