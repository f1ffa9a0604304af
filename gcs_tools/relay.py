"""The GCS-link relay of ``fsitl run``: records every datagram to a tlog and forwards it.

The fdm sends its GCS link to the relay's private port; the relay writes each packet to
``flight.tlog`` stamped with simulation time (SIM_EPOCH_US + the newest time_boot_ms seen,
so two lockstep runs give identical logs) and, when a ground station address is given,
forwards it there and relays the ground station's replies back to the vehicles. A private
port means parallel runs never fight over 14550, yet QGC / MAVProxy still see the flight.
``mirror_to`` addresses get a one-way copy of the vehicles' datagrams (``fsitl run --mqtt``'s
bridge), with nothing relayed back. The datagrams one drain of the socket finds are stamped
together (``TlogRecorder.datagrams``, SimStamp.stamped: the same stamps as one by one).
"""

from __future__ import annotations

import contextlib
import select
import socket
import threading
from collections.abc import Sequence
from pathlib import Path

from gcs_tools.record import SimStamp
from gcs_tools.tlog import TlogWriter, split_packets

MAX_VEHICLE_ADDRS = 512  # one GCS-link socket per vehicle: 255 sysids at most
MAX_RECORDED_AT_ONCE = 1024  # datagrams stamped together (one tick of 255 vehicles: ~255)


class TlogRecorder:
    """Writes the GCS link's datagrams to a tlog, each packet stamped with simulation time
    (SimStamp): the relay's recording, shared with the batch engine's in-process link."""

    def __init__(self, tlog_path: Path) -> None:
        self.writer = TlogWriter(tlog_path)
        self._stamp = SimStamp()  # sim time from the packets: identical logs in lockstep
        self.packets = 0

    def datagram(self, data: bytes) -> None:
        """One datagram (the batch engine's link: one at a time, pymavlink is cheaper)."""
        for packet in split_packets(data):
            self.writer.write(self._stamp(packet), packet)
            self.packets += 1

    def datagrams(self, datagrams: Sequence[bytes]) -> None:
        """Datagrams received in this order, stamped together (SimStamp.stamped): the
        relay's, one tick of every vehicle's GCS link at once."""
        for stamp, packet in self._stamp.stamped(datagrams):
            self.writer.write(stamp, packet)
            self.packets += 1

    def close(self) -> None:
        self.writer.close()


class GcsRelay:
    def __init__(self, tlog_path: Path, host: str = "127.0.0.1",
                 forward_to: tuple[str, int] | None = None,
                 mirror_to: Sequence[tuple[str, int]] = ()) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 24)
        self.sock.bind((host, 0))
        self.port = int(self.sock.getsockname()[1])
        self.forward_to = forward_to
        self._gcs_sock: socket.socket | None = None
        if forward_to is not None:
            self._gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._gcs_sock.bind((host, 0))
        self.mirror_to = list(mirror_to)
        self._mirror_sock: socket.socket | None = None
        if self.mirror_to:
            self._mirror_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.recorder = TlogRecorder(tlog_path)
        self._vehicle_addrs: dict[tuple[str, int], None] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="gcs-relay", daemon=True)

    @property
    def packets(self) -> int:
        return self.recorder.packets

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Drain what is queued, then close the tlog (nothing half-written)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        self.recorder.close()
        self.sock.close()
        if self._gcs_sock is not None:
            self._gcs_sock.close()
        if self._mirror_sock is not None:
            self._mirror_sock.close()

    def _loop(self) -> None:
        socks = [self.sock] + ([self._gcs_sock] if self._gcs_sock is not None else [])
        while True:
            ready, _, _ = select.select(socks, [], [], 0.05)
            if not ready:
                self.recorder.writer.poll()
                if self._stop.is_set():
                    return
                continue
            for s in ready:
                self._drain(s)

    def _drain(self, s: socket.socket) -> None:
        recorded: list[bytes] = []  # the vehicles' datagrams, recorded together at the end
        try:
            self._drain_into(s, recorded)
        finally:
            if recorded:
                self.recorder.datagrams(recorded)

    def _drain_into(self, s: socket.socket, recorded: list[bytes]) -> None:
        while len(recorded) < MAX_RECORDED_AT_ONCE:
            try:
                data, addr = s.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            finally:
                s.setblocking(False)
            if s is self.sock:
                if len(self._vehicle_addrs) < MAX_VEHICLE_ADDRS:  # bounded under a flood
                    self._vehicle_addrs[addr] = None
                recorded.append(data)
                if self._gcs_sock is not None and self.forward_to is not None:
                    # no ground station listening: recording goes on
                    with contextlib.suppress(OSError):
                        self._gcs_sock.sendto(data, self.forward_to)
                if self._mirror_sock is not None:
                    for addr in self.mirror_to:
                        with contextlib.suppress(OSError):  # a mirror gone: recording goes on
                            self._mirror_sock.sendto(data, addr)
            else:
                for vehicle in self._vehicle_addrs:
                    with contextlib.suppress(OSError):
                        self.sock.sendto(data, vehicle)
