"""The agent's MAVLink I/O: one UDP socket, the vehicle's messages in, commands and setpoints out.

Speaks only standard MAVLink 2 (common dialect), so the same agent can sit behind PX4 SITL,
ArduPlane or the fsitl fdm. The agent identifies itself as the vehicle's onboard computer:
sysid = the vehicle's sysid, compid MAV_COMP_ID_ONBOARD_COMPUTER.

Interface: ``AgentLink(sysid, listen_host, port, signing_key=None)``; ``drain() -> list[message]``
(no wait; ``fileno()`` lets a host wait on many links); ``send_*`` helpers and ``send_message(msg)``
queue frames that ``flush()`` sends as one datagram (MAVLink frames may share a UDP datagram:
the vehicle parses them in order, and one send per control tick instead of one per message
is most of the link's cost); ``vehicle_addr`` is learnt from the first packet of the vehicle.
With a signing key every frame sent is MAVLink 2 signed (link id SIGNING_LINK_ID), its
timestamp kept on the wall clock (scenarios/signing.py); what arrives is not checked (the
vehicle's telemetry may stay unsigned, as ArduPilot's does).
"""

from __future__ import annotations

import contextlib
import math
import socket

from pymavlink.dialects.v20 import common as mavlink

from scenarios.links import AGENT_COMPID, VEHICLE_COMPID
from scenarios.signing import refresh_timestamp, sign_outgoing

SIGNING_LINK_ID = 1  # the agent's one link to its vehicle

# SET_POSITION_TARGET_LOCAL_NED: track velocity only (position, acceleration, yaw ignored).
VELOCITY_TYPE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
# SET_ATTITUDE_TARGET: attitude and thrust only, body rates ignored.
ATTITUDE_TYPE_MASK = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)


def euler_to_quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """ZYX (yaw, pitch, roll) Euler angles to a MAVLink [w, x, y, z] quaternion."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


class AgentLink:
    def __init__(self, sysid: int, listen_host: str, port: int,
                 signing_key: bytes | None = None) -> None:
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind((listen_host, port))
        self.sock.setblocking(False)
        self.vehicle_addr: tuple[str, int] | None = None
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self._tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=AGENT_COMPID)
        self._signing = signing_key is not None
        if signing_key is not None:
            sign_outgoing(self._tx, signing_key, SIGNING_LINK_ID)
        self._queued: list[bytes] = []

    def close(self) -> None:
        self.sock.close()

    def fileno(self) -> int:
        """The socket's descriptor, so a host can select() over many links at once."""
        return self.sock.fileno()

    def drain(self, max_datagrams: int = 4096) -> list[mavlink.MAVLink_message]:
        """Every message already queued on the socket, without waiting.

        ``max_datagrams`` bounds one call so a flooded link cannot starve the other links
        of a host; what is left stays queued for the next call.
        """
        out: list[mavlink.MAVLink_message] = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # ICMP unreachable bounced from an earlier send: not fatal
            try:
                msgs = self._rx.parse_buffer(data) or []  # every frame of the datagram
            except mavlink.MAVError:
                continue  # garbage: the vehicle's next datagram is what counts
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    continue
                if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == VEHICLE_COMPID:
                    self.vehicle_addr = addr
                out.append(msg)
        return out

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        if self.vehicle_addr is None:
            return
        if self._signing:
            refresh_timestamp(self._tx)
        self._queued.append(msg.pack(self._tx))

    def flush(self) -> None:
        """Send the queued frames, in order, as one datagram to the vehicle."""
        if not self._queued or self.vehicle_addr is None:
            self._queued.clear()
            return
        buf = b"".join(self._queued)
        self._queued.clear()
        # the vehicle is gone: the heartbeat watchdog ends the agent
        with contextlib.suppress(OSError):
            self.sock.sendto(buf, self.vehicle_addr)

    def send_message(self, msg: mavlink.MAVLink_message) -> None:
        """Any prepared message (e.g. agent.mission_client's requests) to the vehicle."""
        self._send(msg)

    def send_heartbeat(self) -> None:
        self._send(
            self._tx.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE,
            )
        )

    def send_command(self, command: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self._send(
            self._tx.command_long_encode(self.sysid, VEHICLE_COMPID, command, 0, *p)
        )

    def request_param(self, name: str) -> None:
        self._send(self._tx.param_request_read_encode(self.sysid, VEHICLE_COMPID,
                                                       name.encode(), -1))

    def send_velocity(self, time_boot_ms: int, v_ned_mps: tuple[float, float, float]) -> None:
        self._send(
            self._tx.set_position_target_local_ned_encode(
                time_boot_ms, self.sysid, VEHICLE_COMPID, mavlink.MAV_FRAME_LOCAL_NED,
                VELOCITY_TYPE_MASK, 0.0, 0.0, 0.0, *v_ned_mps, 0.0, 0.0, 0.0, 0.0, 0.0,
            )
        )

    def send_attitude(self, time_boot_ms: int, roll_rad: float, pitch_rad: float,
                      yaw_rad: float, thrust: float) -> None:
        q = euler_to_quaternion(roll_rad, pitch_rad, yaw_rad)
        self._send(
            self._tx.set_attitude_target_encode(
                time_boot_ms, self.sysid, VEHICLE_COMPID, ATTITUDE_TYPE_MASK, q,
                0.0, 0.0, 0.0, thrust,
            )
        )
