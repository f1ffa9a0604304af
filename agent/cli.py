"""`fsitl agent` / `python -m agent`: arguments, scenario loading, then the agent loop.

``--id S`` flies one drone; ``--ids SPEC`` (``1-50``, ``1,3,5``, ``1-3,7``) flies several from
this one process, each on its own port base + s - 1 (see ``agent.process.run_agents``).
"""

from __future__ import annotations

import argparse
import os
import sys

from scenarios.links import AGENT_BASE_PORT, DEFAULT_HOST, agent_port
from scenarios.mqtt_auth import add_radio_client_arguments, radio_key_from_args
from scenarios.mqtt_session import auth_from_args
from scenarios.signing import add_signing_arguments, key_from_args

MAX_SYSID = 255
RADIO_CONNECT_TIMEOUT_S = 10.0


def parse_ids(spec: str) -> list[int]:
    """``1-50`` / ``1,3,5`` / ``1-3,7`` -> sorted sysids; ArgumentTypeError names the fault."""
    ids: list[int] = []
    for part in spec.split(","):
        text = part.strip()
        lo_text, dash, hi_text = text.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"bad id list {spec!r}: {text!r} is not an id or a range like 1-50") from None
        if lo > hi:
            raise argparse.ArgumentTypeError(f"bad id list {spec!r}: empty range {text!r}")
        if lo < 1 or hi > MAX_SYSID:
            raise argparse.ArgumentTypeError(
                f"bad id list {spec!r}: ids must be 1..{MAX_SYSID}, got {text!r}")
        ids.extend(range(lo, hi + 1))
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise argparse.ArgumentTypeError(
            f"bad id list {spec!r}: repeated id(s) {', '.join(map(str, duplicates))}")
    return sorted(ids)


def _sysid(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an id: {text!r}") from None
    if not 1 <= value <= MAX_SYSID:
        raise argparse.ArgumentTypeError(f"ids are 1..{MAX_SYSID}, got {value}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    from agent.methods import METHODS
    from scenarios.autopilots import add_output_argument

    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario file or shipped name (default: paper_three_drones)")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--id", type=_sysid, dest="sysid",
                       help="the sysid of the drone this agent flies")
    which.add_argument("--ids", type=parse_ids, default=None, metavar="SPEC",
                       help="fly several drones from one process, e.g. 1-50 or 1,3,5 "
                            "(each listens on base + id - 1)")
    parser.add_argument("--method", default="improved", choices=sorted(METHODS),
                        help="avoidance method (default: improved)")
    add_output_argument(parser)
    parser.add_argument("--lockstep", action="store_true",
                        help="answer each tick marker of a lockstep fdm")
    parser.add_argument("--listen", default=DEFAULT_HOST, metavar="HOST",
                        help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None,
                        help=f"UDP port to listen on, with --id only (default {AGENT_BASE_PORT} "
                             "+ id - 1)")
    parser.add_argument("--base-port", type=int, default=AGENT_BASE_PORT,
                        help="the first agent port; agent s listens on base + s - 1")
    parser.add_argument("--heartbeat-timeout", type=float, default=2.5, metavar="S",
                        help="exit 1 when nothing is heard from the vehicle this long "
                             "(wall s, default 2.5)")
    parser.add_argument("--wait-first", type=float, default=60.0, metavar="S",
                        help="give up if no vehicle is heard within this many wall seconds")
    add_signing_arguments(parser)
    add_radio_arguments(parser)


def add_radio_arguments(parser: argparse.ArgumentParser) -> None:
    """--radio / --broker / --mqtt-prefix, the radio key and the broker's TLS and
    credentials: also `fsitl run`'s, passed on to its agents."""
    parser.add_argument("--radio", choices=("fdm", "mqtt"), default="fdm",
                        help="where neighbour states come from: the fdm's simulated radio "
                             "(default) or MQTT through --broker (agents on any machine)")
    add_radio_client_arguments(parser, "--broker", "MQTT broker of --radio mqtt (default "
                               "127.0.0.1:1883)", "--radio mqtt")


def radio_arguments_error(args: argparse.Namespace) -> str | None:
    """A one-line complaint about the radio flags, or None."""
    if args.radio != "mqtt" and args.broker is not None:
        return "--broker applies to --radio mqtt only"
    if args.radio != "mqtt" and (args.radio_key or args.radio_key_from_file):
        return "--radio-key / --radio-key-file apply to --radio mqtt only"
    if not args.mqtt_prefix or any(c in args.mqtt_prefix for c in "#+") or \
            args.mqtt_prefix.endswith("/"):
        return f"--mqtt-prefix {args.mqtt_prefix!r}: not a topic prefix (no #, + or final /)"
    return None


def run(args: argparse.Namespace) -> int:
    from agent.process import AgentBindError, AgentConfig, build_agents, run_agents
    from scenarios import ScenarioError, load_scenario
    from scenarios.loader import DEFAULT_SCENARIO

    try:
        signing_key = key_from_args(args)  # the flags, else $FSITL_SIGNING_KEY
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    if args.output == "guided-slew" and args.lockstep:
        from scenarios.autopilots import GUIDED_SLEW_LOCKSTEP

        print(GUIDED_SLEW_LOCKSTEP, file=sys.stderr)
        return 2
    ids: list[int] = args.ids if args.ids is not None else [args.sysid]
    flag = "--ids" if args.ids is not None else "--id"
    if args.ids is not None and args.port is not None:
        print("--port applies to --id only; with --ids each agent listens on "
              "--base-port + id - 1", file=sys.stderr)
        return 2
    radio_error = radio_arguments_error(args)
    if radio_error is not None:
        print(radio_error, file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario or DEFAULT_SCENARIO)
    except ScenarioError as err:
        for line in err.errors:
            print(f"{args.scenario or DEFAULT_SCENARIO}: {line}", file=sys.stderr)
        return 2
    from scenarios.schema import mavlink_limit_error

    too_many = mavlink_limit_error(scenario.drone_ids)
    if too_many is not None:
        print(f"{args.scenario or DEFAULT_SCENARIO}: {too_many}", file=sys.stderr)
        return 2
    unknown = [s for s in ids if s not in scenario.drone_ids]
    if unknown:
        print(f"{flag} {', '.join(map(str, unknown))}: no such drone in scenario "
              f"{scenario.name} (ids: {', '.join(map(str, scenario.drone_ids))})",
              file=sys.stderr)
        return 2
    cfgs = [
        AgentConfig(scenario=scenario, sysid=s, method=args.method, output=args.output,
                    lockstep=args.lockstep, listen_host=args.listen,
                    port=args.port if args.port is not None else agent_port(s, args.base_port),
                    heartbeat_timeout_s=args.heartbeat_timeout, signing_key=signing_key)
        for s in ids
    ]
    radio = None
    if args.radio == "mqtt":
        from agent.mqtt_radio import MqttRadio, RadioError, attach
        from agent.topology import topology_for
        from scenarios.mqtt_session import BrokerAddress, MqttSettings

        try:
            radio_key, _ = radio_key_from_args(args)  # flags, $FSITL_RADIO_KEY, signing key
            auth = auth_from_args(args)
        except ValueError as err:
            print(err, file=sys.stderr)
            return 2

        # Connected and subscribed before our ports are bound: `fsitl run` starts the fdm
        # once they are, so no neighbour's first state goes out before we listen for it.
        rows = topology_for(scenario, args.method)
        hears = {int(j) for s in ids for j in rows.row(s).ids}
        radio = MqttRadio(MqttSettings(args.broker or BrokerAddress(), auth),
                          args.mqtt_prefix, hears, name=f"agent-host-{ids[0]}-{os.getpid()}",
                          key=radio_key)
        try:
            radio.start(timeout_s=RADIO_CONNECT_TIMEOUT_S)
        except RadioError as err:
            print(f"agent {','.join(map(str, ids))}: {err}", file=sys.stderr)
            return 1
    try:
        agents = build_agents(cfgs)
    except AgentBindError as err:
        print(err, file=sys.stderr)
        if radio is not None:
            radio.close()
        return 2
    if radio is None:
        return run_agents(agents, wait_first_s=args.wait_first)
    attach(agents, radio)
    try:
        return run_agents(agents, wait_first_s=args.wait_first, radio=radio)
    finally:
        radio.close()
        print(radio.summary_line(), file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent",
                                     description="formation agents against their vehicles")
    configure(parser)
    return run(parser.parse_args(argv))
