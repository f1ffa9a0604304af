"""`fsitl fdm` / `python -m fdm`: arguments, scenario loading, signals, then the sim loop.

Interface: ``configure(parser)``, ``run(args) -> int`` (gcs_tools.cli command protocol);
``main(argv)`` for ``python -m fdm``, which needs nothing of gcs_tools (fdm sits below it).
Exit codes: 0 at the end of the run or on SIGINT / SIGTERM; 1 on a lockstep timeout or a
runtime failure; 2 on bad input (scenario errors one per line, bad flag values).
"""

from __future__ import annotations

import argparse
import resource
import signal
import sys
import time
from types import FrameType

from scenarios.autopilots import add_autopilot_argument
from scenarios.links import (
    AGENT_BASE_PORT,
    DEFAULT_HOST,
    GCS_PORT,
    add_link_fault_arguments,
    add_override_arguments,
    address_arg,
    port_arg,
    positive_arg,
)
from scenarios.signing import add_signing_arguments, key_from_args


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario file or shipped name (default: paper_three_drones)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speedup", type=positive_arg, default=None, metavar="K",
                      help="run K times faster than real time")
    pace.add_argument("--lockstep", action="store_true",
                      help="advance a control period only when every agent has answered it")
    parser.add_argument("--gcs", type=address_arg, default=(DEFAULT_HOST, GCS_PORT),
                        metavar="HOST:PORT", help=f"GCS link address (default "
                        f"{DEFAULT_HOST}:{GCS_PORT})")
    parser.add_argument("--agent-host", default=DEFAULT_HOST, metavar="HOST",
                        help="host of the agents (default 127.0.0.1)")
    parser.add_argument("--agent-base-port", type=port_arg, default=AGENT_BASE_PORT, metavar="P",
                        help=f"agent of sysid s listens on P + s - 1 (default {AGENT_BASE_PORT})")
    parser.add_argument("--bind", default=DEFAULT_HOST, metavar="HOST",
                        help="local address of the vehicles' sockets (default 127.0.0.1)")
    add_override_arguments(parser)
    parser.add_argument("--lockstep-timeout", type=positive_arg, default=30.0, metavar="S",
                        help="wall seconds to wait for the agents in lockstep (default 30)")
    add_link_fault_arguments(parser)
    add_signing_arguments(parser)
    parser.add_argument("--no-radio", action="store_true",
                        help="relay no neighbour states to the agents (they use --radio mqtt)")
    add_autopilot_argument(parser)


def _fail(message: str) -> int:
    print(f"fsitl fdm: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from scenarios.loader import load_or_report

    try:
        # flags, else $FSITL_SIGNING_KEY (how `fsitl run` hands it down, off the command line)
        signing_key = key_from_args(args)
    except ValueError as err:
        return _fail(str(err))
    scenario = load_or_report(args.scenario)
    if scenario is None:
        return 2
    from scenarios.schema import mavlink_limit_error

    too_many = mavlink_limit_error(scenario.drone_ids)
    if too_many is not None:
        return _fail(too_many)
    top_port = args.agent_base_port + max(scenario.drone_ids) - 1
    if top_port > 65535:
        return _fail(f"--agent-base-port {args.agent_base_port}: sysid "
                     f"{max(scenario.drone_ids)} would need port {top_port} > 65535")

    from fdm.linkfaults import LinkFaults
    from fdm.sim import LockstepTimeoutError, Sim, SimConfig

    mode = "lockstep" if args.lockstep else ("speedup" if args.speedup else "realtime")
    config = SimConfig(
        scenario=scenario, clock_mode=mode, speedup=args.speedup or 1.0, gcs=args.gcs,
        agent_host=args.agent_host, agent_base_port=args.agent_base_port,
        bind_host=args.bind, duration_s=args.duration, loss=args.loss,
        latency_ms=args.latency_ms, seed=args.seed, gains=args.gains,
        lockstep_timeout_s=args.lockstep_timeout, signing_key=signing_key,
        link_faults=LinkFaults(args.link_loss, args.link_latency_ms, args.link_duplicate,
                               args.link_reorder_ms), radio=not args.no_radio,
        autopilot=args.autopilot,
    )  # fmt: skip
    try:
        sim = Sim(config)
    except OSError as err:
        return _fail(f"cannot open the vehicles' sockets on {args.bind}: {err}")
    except ValueError as err:
        return _fail(str(err))

    stopping = False

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        nonlocal stopping
        stopping = True

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        cpu0 = time.process_time()
        result = sim.run(stop=lambda: stopping)
        cpu_s = time.process_time() - cpu0
        # the loop's own pace (after start-up): what `fsitl bench --closed-loop` reports
        peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(f"fsitl fdm: {result.sim_time_s:.2f} s simulated in {result.wall_s:.2f} s wall "
              f"({result.ticks} ticks, {result.sim_time_s / max(result.wall_s, 1e-9):.2f}x "
              f"real time, {cpu_s:.2f} s CPU, peak RSS {peak_kib} KiB)",
              file=sys.stderr, flush=True)
    except LockstepTimeoutError as err:
        print(f"fsitl fdm: {err}", file=sys.stderr)
        return 1
    except FloatingPointError as err:
        print(f"fsitl fdm: simulation failed: {err}", file=sys.stderr)
        return 1
    finally:
        sim.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fdm",
                                     description="the fleet simulator's MAVLink vehicles")
    configure(parser)
    try:
        return run(parser.parse_args(argv))
    except KeyboardInterrupt:
        return 130
