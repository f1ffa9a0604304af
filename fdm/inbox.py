"""What the fleet's ready links received, handled together: the receive side of fdm/outbox.py.

One concern: fdm/vehicle.py's Vehicle.poll for every link the selector reports at once, with
the common case taken column-wise. All those links' waiting datagrams are read (Vehicle.read,
poll's bounds), split into frames and the SET_POSITION_TARGET_LOCAL_NED frames decoded at once
(scenarios/mavwire.py). Such a frame is a plain setpoint when it is unsigned MAVLink 2 with a
good CRC, addressed to the receiving vehicle, with a velocity flown as sent (local NED frame,
velocity not ignored: fdm/vehicle.py velocity_as_sent), on a vehicle without signing or link
faults (Vehicle.plain_setpoints); its lockstep answer and the sender's time order are the
vehicle's (Vehicle.velocity_arrived) and its velocity joins one FleetCore.set_velocities call
(bit for bit one set_velocity per row). Every other frame is decoded by the link's pymavlink
parser and goes through Vehicle.receive exactly as poll would take it (signed frames, bad
CRCs, garbage, partial frames, commands, body-frame setpoints...); each datagram's counting,
peer and mission bookkeeping is Vehicle.arrived's.

A read of fewer than COLUMN_WISE_FROM_BYTES bytes (a few vehicles) goes datagram by datagram
through Vehicle.datagram, which is cheaper there.

Order: datagrams are handled in the order poll would (link by link, as read); a vehicle's
pending velocities are flown before any other message of that vehicle is handled, and a
vehicle's second plain setpoint of one read flies after its first, so every vehicle sees its
input in the order it came. Vehicles do not read each other's setpoint state.

Interface:
    Inbox(vehicles)   .receive(ready: [(vehicle, link)]) -> datagrams handled
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from fdm.vehicle import Address, Link, Vehicle, velocity_as_sent
from scenarios import mavwire

IntArray = npt.NDArray[np.int64]
_SETPOINT = mavwire.Decoder(mavlink2.MAVLink_set_position_target_local_ned_message)
# below this many bytes in a read (a few vehicles' setpoints), each vehicle's own parse
# costs less than the column-wise decode's ~30 array operations
COLUMN_WISE_FROM_BYTES = 1024


class Inbox:
    def __init__(self, vehicles: Sequence[Vehicle]) -> None:
        self.vehicles = vehicles
        self.core = vehicles[0].core if vehicles else None
        self._index: list[int] = []  # the read's velocities waiting for one set_velocities
        self._velocity: list[tuple[float, float, float]] = []
        self._waiting: set[int] = set()

    def receive(self, ready: Sequence[tuple[Vehicle, Link]]) -> int:
        """Read and handle what every ready link has waiting."""
        got: list[tuple[Vehicle, Link, Address]] = []
        datagrams: list[bytes] = []
        for v, link in ready:
            for data, addr in v.read(link):
                got.append((v, link, addr))
                datagrams.append(data)
        if not datagrams:
            return 0
        if sum(map(len, datagrams)) < COLUMN_WISE_FROM_BYTES:  # poll's path is cheaper
            for (v, link, addr), data in zip(got, datagrams, strict=True):
                v.datagram(link, data, addr)
            return len(got)
        split = mavwire.split(datagrams)
        plain = self._plain(split, got)
        first = np.searchsorted(split.datagram, np.arange(len(got) + 1)).tolist()
        bad_pieces = split.bad.tolist()
        for d, (v, link, addr) in enumerate(got):
            items: list[object] = []  # decoded messages, and plain setpoints as their rows
            bad = bad_pieces[d]
            for k in range(first[d], first[d + 1]):
                if k in plain:
                    items.append(plain[k])
                    continue
                msg = link.parser.decode(split.frame_bytes(k))
                if msg is None:
                    bad += 1
                else:
                    items.append(msg)
            link.parser.dropped += bad
            if not v.arrived(link, addr, bad, len(items)):
                continue
            for item in items:
                if isinstance(item, _Plain):
                    if v.index in self._waiting:
                        self.flush()  # its earlier setpoint of this read flies first
                    if v.velocity_arrived(link, item.t_ms, item.sender):
                        self._index.append(v.index)
                        self._velocity.append(item.v_ned_mps)
                        self._waiting.add(v.index)
                else:
                    if v.index in self._waiting:
                        self.flush()
                    v.receive(item, link, addr)
        self.flush()
        return len(got)

    def _plain(self, split: mavwire.Split, got: Sequence[tuple[Vehicle, Link, Address]]
               ) -> dict[int, _Plain]:
        """The plain setpoints among the split's frames, by frame index."""
        take, payload, sysid, compid = _SETPOINT.decode(split)
        if take.size == 0:
            return {}
        owner = split.datagram[take]
        receiver = np.array([got[d][0].sysid if got[d][0].plain_setpoints else -1
                             for d in owner.tolist()], dtype=np.int64)
        ok = ((payload["target_system"] == receiver)
              & velocity_as_sent(payload["coordinate_frame"], payload["type_mask"]))
        rows = np.flatnonzero(ok)
        v = np.stack([payload[name][rows].astype(np.float64) for name in ("vx", "vy", "vz")],
                     axis=1).tolist()
        return {k: _Plain(t, (s, c), (a, b, z)) for k, t, s, c, (a, b, z) in zip(
            take[rows].tolist(), payload["time_boot_ms"][rows].tolist(), sysid[rows].tolist(),
            compid[rows].tolist(), v, strict=True)}

    def flush(self) -> None:
        """Fly the read's waiting velocities, one set_velocities call."""
        if not self._index or self.core is None:
            return
        self.core.set_velocities(np.array(self._velocity), np.array(self._index))
        self._index.clear()
        self._velocity.clear()
        self._waiting.clear()


class _Plain:
    """One plain setpoint: its time, sender (sysid, compid) and velocity (NED, m/s)."""

    __slots__ = ("sender", "t_ms", "v_ned_mps")

    def __init__(self, t_ms: int, sender: tuple[int, int],
                 v_ned_mps: tuple[float, float, float]) -> None:
        self.t_ms = t_ms
        self.sender = sender
        self.v_ned_mps = v_ned_mps
