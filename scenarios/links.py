"""Constants both ends of a MAVLink link agree on: ports, clock, modes, parameter names.

fdm and agent never import each other; what they must agree on lives here.
"""

from __future__ import annotations

from typing import Final

DEFAULT_HOST: Final = "127.0.0.1"
GCS_PORT: Final = 14550  # every vehicle sends here, as PX4 SITL does
AGENT_BASE_PORT: Final = 14540  # the agent of sysid s listens on AGENT_BASE_PORT + s - 1

VEHICLE_COMPID: Final = 1  # MAV_COMP_ID_AUTOPILOT1; MAVSDK ignores compid 0
AGENT_COMPID: Final = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
GCS_SYSID: Final = 255

CONTROL_PERIOD_S: Final = 0.05  # agents send setpoints at 20 Hz of simulation time
PHYSICS_DT_S: Final = 0.01
SIM_EPOCH_US: Final = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z, origin of sim time

# HEARTBEAT.custom_mode
MODE_HOLD: Final = 1
MODE_GUIDED: Final = 2
MODE_FAILSAFE: Final = 3
MODE_NAMES: Final = {MODE_HOLD: "HOLD", MODE_GUIDED: "GUIDED", MODE_FAILSAFE: "FAILSAFE"}

# Parameters the vehicle serves (<= 16 characters, MAVLink's limit).
PARAM_NAMES: Final = (
    "SPD_KP", "SPD_KI", "SPD_KD",
    "PTCH_KP", "PTCH_KI", "PTCH_KD",
    "YAW_KP", "YAW_KI", "YAW_KD",
    "ROLL_KP", "ROLL_KD",
    "ASPD_MIN", "ASPD_MAX", "ASPD_CRUISE",
    "LIM_ROLL_DEG", "LIM_PTCH_DEG", "THR_MAX",
    "FS_TIMEOUT_S", "COLL_RADIUS_M",
)


def agent_port(sysid: int, base: int = AGENT_BASE_PORT) -> int:
    return base + sysid - 1


def sim_time_us(t_s: float) -> int:
    """Unix microseconds of a simulation time: the fixed epoch plus t."""
    return SIM_EPOCH_US + round(t_s * 1e6)
