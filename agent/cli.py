"""`fsitl agent` / `python -m agent`: arguments, scenario loading, then the agent loop."""

from __future__ import annotations

import argparse
import sys

from scenarios.links import AGENT_BASE_PORT, DEFAULT_HOST, agent_port


def configure(parser: argparse.ArgumentParser) -> None:
    from agent.methods import METHODS

    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario file or shipped name (default: paper_three_drones)")
    parser.add_argument("--id", type=int, required=True, dest="sysid",
                        help="the sysid of the drone this agent flies")
    parser.add_argument("--method", default="improved", choices=sorted(METHODS),
                        help="avoidance method (default: improved)")
    parser.add_argument("--output", default="velocity", choices=("velocity", "attitude"),
                        help="setpoint type: SET_POSITION_TARGET_LOCAL_NED velocities for the "
                             "vehicle's V/theta/psi loops, or SET_ATTITUDE_TARGET with the "
                             "speed and heading loops closed in the agent")
    parser.add_argument("--lockstep", action="store_true",
                        help="answer each tick marker of a lockstep fdm")
    parser.add_argument("--listen", default=DEFAULT_HOST, metavar="HOST",
                        help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None,
                        help=f"UDP port to listen on (default {AGENT_BASE_PORT} + id - 1)")
    parser.add_argument("--base-port", type=int, default=AGENT_BASE_PORT,
                        help="the first agent port; this agent listens on base + id - 1")
    parser.add_argument("--heartbeat-timeout", type=float, default=3.0, metavar="S",
                        help="exit when the vehicle's heartbeat is lost this long (wall s)")
    parser.add_argument("--wait-first", type=float, default=60.0, metavar="S",
                        help="give up if no vehicle is heard within this many wall seconds")


def run(args: argparse.Namespace) -> int:
    from agent.process import Agent, AgentConfig
    from scenarios import ScenarioError, load_scenario
    from scenarios.loader import DEFAULT_SCENARIO

    try:
        scenario = load_scenario(args.scenario or DEFAULT_SCENARIO)
    except ScenarioError as err:
        for line in err.errors:
            print(f"{args.scenario or DEFAULT_SCENARIO}: {line}", file=sys.stderr)
        return 2
    if args.sysid not in scenario.drone_ids:
        print(f"--id {args.sysid}: no such drone in scenario {scenario.name} "
              f"(ids: {', '.join(map(str, scenario.drone_ids))})", file=sys.stderr)
        return 2
    port = args.port if args.port is not None else agent_port(args.sysid, args.base_port)
    cfg = AgentConfig(scenario=scenario, sysid=args.sysid, method=args.method,
                      output=args.output, lockstep=args.lockstep, listen_host=args.listen,
                      port=port, heartbeat_timeout_s=args.heartbeat_timeout)
    try:
        agent = Agent(cfg)
    except OSError as err:
        print(f"agent {args.sysid}: cannot listen on {args.listen}:{port}: {err}",
              file=sys.stderr)
        return 2
    return agent.run(wait_first_s=args.wait_first)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent",
                                     description="one formation agent against its vehicle")
    configure(parser)
    return run(parser.parse_args(argv))
