"""Constants both ends of a MAVLink link agree on: ports, clock, modes, parameter names.

fdm and agent never import each other; what they must agree on lives here, with the one
HOST:PORT parser every command uses (``parse_host_port``; argparse types ``address_arg``,
``listen_arg``, ``port_arg``).
"""

from __future__ import annotations

import argparse
import math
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
MODE_MISSION: Final = 4  # the vehicle flies its stored mission itself (PX4's AUTO / MISSION)
MODE_RTL: Final = 5  # return to launch: home at the altitude flown, then circle it (AUTO / RTL)
MODE_NAMES: Final = {MODE_HOLD: "HOLD", MODE_GUIDED: "GUIDED", MODE_FAILSAFE: "FAILSAFE",
                     MODE_MISSION: "MISSION", MODE_RTL: "RTL"}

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


def parse_port(text: str, *, allow_any: bool = False) -> int:
    """A UDP port from text; 0 (bind any free port) only with ``allow_any``.

    Raises ValueError naming what is wrong.
    """
    try:
        port = int(text)
    except ValueError:
        raise ValueError(f"port must be an integer, got {text!r}") from None
    low = 0 if allow_any else 1
    if not low <= port <= 65535:
        raise ValueError(f"port {port} out of range {low}..65535")
    return port


def parse_host_port(text: str, *, allow_any: bool = False) -> tuple[str, int]:
    """``"HOST:PORT"`` (IPv6 as ``"[::1]:14550"``) -> (host, port); ValueError naming why not.

    ``allow_any`` admits port 0, for addresses to bind (the OS picks a free port).
    """
    host, sep, port_text = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or (":" in host and not text.startswith("[")):
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    try:
        return host, parse_port(port_text, allow_any=allow_any)
    except ValueError as err:
        raise ValueError(f"{err} in {text!r}") from None


# argparse ``type=`` callables: ArgumentTypeError keeps the message in argparse's exit-2 error
# (a plain ValueError would be reported as "invalid ... value" without the reason).
def address_arg(text: str) -> tuple[str, int]:
    """argparse type: an address to send to (port 1..65535)."""
    try:
        return parse_host_port(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def listen_arg(text: str) -> tuple[str, int]:
    """argparse type: an address to bind (port 0 = any free port)."""
    try:
        return parse_host_port(text, allow_any=True)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def port_arg(text: str) -> int:
    """argparse type: a port 1..65535."""
    try:
        return parse_port(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


# Numeric argparse types every command shares (the same rule gives the same message).
def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def positive_arg(text: str) -> float:
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def non_negative_arg(text: str) -> float:
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def probability_arg(text: str) -> float:
    """A radio loss probability: [0, 1), as the scenario schema has it (1 would drop all)."""
    value = _number(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {text}")
    return value


def positive_int_arg(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_radio_arguments(parser: argparse.ArgumentParser) -> None:
    """The radio overrides: also taken by `fsitl compare`, whose --seed and --duration differ."""
    parser.add_argument("--loss", type=probability_arg, default=None, metavar="P",
                        help="radio loss probability in [0, 1) (default: the scenario's)")
    parser.add_argument("--latency-ms", type=non_negative_arg, default=None, metavar="L",
                        help="radio latency in ms (default: the scenario's)")


def add_override_arguments(parser: argparse.ArgumentParser) -> None:
    """The scenario overrides every flying command takes: duration, the radio, the gains."""
    parser.add_argument("--duration", type=positive_arg, default=None, metavar="S",
                        help="simulated seconds (default: the scenario's duration_s)")
    add_radio_arguments(parser)
    parser.add_argument("--seed", type=int, default=None, metavar="N",
                        help="radio seed (default: the scenario's)")
    parser.add_argument("--gains", choices=("table2", "tuned"), default=None,
                        help="inner-loop gains: the article's Table 2 or the tuned set "
                             "(default: the scenario's vehicle.gains)")


def add_link_fault_arguments(parser: argparse.ArgumentParser) -> None:
    """Faults of every agent -> vehicle link (fdm/linkfaults.py), seeded by --seed."""
    faults = (  # (flag, parse, metavar, what it does)
        ("loss", probability_arg, "P", "probability a control period's traffic is lost, "
         "in [0, 1)"),
        ("latency-ms", non_negative_arg, "MS", "latency in ms, in whole control periods"),
        ("duplicate", probability_arg, "P", "probability a period's traffic arrives twice"),
        ("reorder-ms", non_negative_arg, "MS", "extra uniform delay [0, MS) per period's "
         "traffic, so it may overtake"),
    )
    for flag, parse, metavar, what in faults:
        parser.add_argument(f"--link-{flag}", type=parse, default=0.0, metavar=metavar,
                            help=f"agent -> vehicle link: {what} (default 0)")
