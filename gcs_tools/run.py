"""`fsitl run`: fly a scenario closed loop — the fdm, the agent processes, the recorder.

Wires the processes together over loopback UDP (free ports chosen at run time, so runs can
go in parallel), records the GCS link to ``DIR/flight.tlog``, stops everything at the
scenario's end or on Ctrl-C with no process left behind, then writes the report and plots
and prints a short summary (the tlog is parsed once for both). Agents run one per process up
to 10 drones, else K per host process (``--agents-per-process``; default about two host
processes per core). Interface for other tools: ``RunConfig`` and ``fly(cfg)``, and
``finish(cfg, result, make_outputs)``: the summary, report and plots of a flown run (0, or 1
on a log that cannot be summarised).
"""

from __future__ import annotations

import argparse
import ctypes
import datetime as dt
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from agent.methods import METHODS
from gcs_tools.ports import bound_udp_ports, free_udp_block, free_udp_port
from gcs_tools.relay import GcsRelay
from scenarios import Scenario, ScenarioError, load_scenario
from scenarios.autopilots import (
    AUTO_OUTPUT,
    GUIDED_SLEW_LOCKSTEP,
    PROFILES,
    add_autopilot_argument,
    add_output_argument,
)
from scenarios.autopilots import DEFAULT_PROFILE as DEFAULT_AUTOPILOT
from scenarios.links import (
    add_link_fault_arguments,
    add_override_arguments,
    address_arg,
    positive_arg,
    positive_int_arg,
)
from scenarios.loader import DEFAULT_SCENARIO
from scenarios.mqtt_auth import RADIO_KEY_ENV, radio_key_from_args
from scenarios.mqtt_session import (
    PASSWORD_ENV,
    USERNAME_ENV,
    BrokerAddress,
    MqttAuth,
    auth_from_args,
    broker_arg,
)
from scenarios.signing import KEY_BYTES, KEY_ENV, add_signing_arguments, key_from_args
from scenarios.variants import effective_scenario, scenario_for_rule, write_scenario

if TYPE_CHECKING:
    from gcs_tools.metrics import FleetTrack, MetricContext, Report
    from gcs_tools.tlog import FlightLog

METHOD_CHOICES = tuple(METHODS)  # the agent's method table is the one list of names
# Up to this many drones every agent gets its own process (the DESIGN default).
ONE_PER_PROCESS_MAX = 10
HOSTS_PER_CORE = 2
LISTEN_TIMEOUT_S = 60.0
ARDUPILOT_SPEEDUP = 4.0  # --vehicles ardupilot without --speedup: what 2 cores keep in step


@dataclass
class RunConfig:
    scenario: Scenario
    out_dir: Path
    method: str = "improved"
    output: str = AUTO_OUTPUT  # auto: what the vehicles accept (scenarios.autopilots)
    clock: str = "lockstep"  # lockstep | realtime | speedup
    speedup: float = 1.0
    duration_s: float | None = None
    gcs: tuple[str, int] | None = None  # forward the GCS link to a live ground station
    agents_per_process: int | None = None  # None: default_agents_per_process(N)
    # handed to the fdm and agents in $FSITL_SIGNING_KEY: a process's environment is
    # readable only by its owner (and root), its command line by anyone (ps)
    signing_key: bytes | None = None
    fdm_args: list[str] = field(default_factory=list)  # e.g. the --link-* faults
    radio: str = "fdm"  # fdm | mqtt (agents hear each other through `broker`)
    broker: BrokerAddress | None = None  # --radio mqtt's broker (None: 127.0.0.1:1883)
    mqtt_prefix: str = "fsitl"
    mqtt_feed: BrokerAddress | None = None  # run `fsitl mqtt-bridge` to this broker
    # TLS and credentials of both brokers; the secrets reach the children in their
    # environment (scenarios/mqtt_session.py), like the keys
    mqtt_auth: MqttAuth = field(default_factory=MqttAuth)
    # --radio mqtt's state key, handed in $FSITL_RADIO_KEY; None there: a fresh random one
    # for the run (fly), so fsitl's own runs are signed by default
    radio_key: bytes | None = None
    radio_key_origin: str = "none"
    engine: str = "mavlink"  # mavlink | batch (in process, lockstep, batch/engine.py)
    lockstep_timeout_s: float | None = None  # None: the fdm's default
    autopilot: str = DEFAULT_AUTOPILOT  # the fdm's --autopilot (px4 | generic)


@dataclass
class RunResult:
    out_dir: Path
    tlog: Path
    returncodes: dict[str, int] = field(default_factory=dict)
    failed: list[str] = field(default_factory=list)
    reasons: dict[str, str] = field(default_factory=dict)  # why a failed process failed
    interrupted: bool = False
    wall_s: float = 0.0
    hosts: dict[str, list[int]] = field(default_factory=dict)  # agent process -> its sysids

    @property
    def ok(self) -> bool:
        return not self.failed and not self.interrupted


def _raise_interrupt(_sig: int, _frame: object) -> None:
    raise KeyboardInterrupt


class _AbortError(Exception):
    """A process failed before the flight could start."""


def _die_with_parent() -> None:
    """Children get SIGTERM if `fsitl run` itself dies, so none is left behind."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    os.setpgrp()  # our own group: a terminal's Ctrl-C reaches `run`, which stops them in order


def scenario_for_method(scenario: Scenario, method: str) -> Scenario:
    """The scenario whose topology is what the named method hears (``scenarios.variants``)."""
    from agent.methods import get_method

    return scenario_for_rule(scenario, get_method(method))


def _spawn(cmd: list[str], log_path: Path, env: dict[str, str] | None = None,
           cwd: Path | None = None) -> subprocess.Popen[bytes]:
    log = open(log_path, "wb")  # noqa: SIM115 - closed by the child's exit
    try:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent,
                                env=env, cwd=cwd)
    finally:
        log.close()


def _stop_all(procs: dict[str, subprocess.Popen[bytes]], grace_s: float = 5.0) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            p.send_signal(signal.SIGCONT)  # a stopped (hung) child handles SIGTERM now
    deadline = time.monotonic() + grace_s
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _wait_listening(ports: dict[int, str], procs: dict[str, subprocess.Popen[bytes]],
                    timeout_s: float = LISTEN_TIMEOUT_S) -> set[str]:
    """Names of the processes whose ports are not bound yet once all are bound (empty), one
    has exited, or ``timeout_s`` has passed."""
    pending = dict(ports)
    deadline = time.monotonic() + timeout_s
    while pending and time.monotonic() < deadline:
        for port in bound_udp_ports(pending):
            del pending[port]
        if any(p.poll() is not None for p in procs.values()):
            break
        if pending:
            time.sleep(0.05)
    return set(pending.values())


def default_agents_per_process(n_drones: int, cores: int | None = None) -> int:
    """1 up to ONE_PER_PROCESS_MAX drones, else enough for about two host processes per core
    (ceil(N / 4) on 2 cores): a lockstep tick waits for every agent, so more processes than
    cores only add switching and the start-up imports of each."""
    if n_drones <= ONE_PER_PROCESS_MAX:
        return 1
    if cores is None:
        cores = usable_cores()
    return max(1, math.ceil(n_drones / (HOSTS_PER_CORE * cores)))


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the OS says)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def agent_hosts(ids: list[int], per_process: int) -> dict[str, list[int]]:
    """Process name -> the sysids it flies: ``agent<s>`` alone, ``agents<first>-<last>``."""
    hosts: dict[str, list[int]] = {}
    for k in range(0, len(ids), per_process):
        chunk = ids[k:k + per_process]
        name = f"agent{chunk[0]}" if len(chunk) == 1 else f"agents{chunk[0]}-{chunk[-1]}"
        hosts[name] = chunk
    return hosts


def prepare_run_dir(cfg: RunConfig) -> Path:
    """DIR/logs, DIR/scenario.yaml (the scenario the method flies) and DIR/run.json, for
    either engine; returns the scenario file the flight reads."""
    out = cfg.out_dir
    (out / "logs").mkdir(parents=True, exist_ok=True)
    scenario_path = out / "scenario.yaml"
    write_scenario(scenario_for_method(cfg.scenario, cfg.method), scenario_path)
    record = {"method": cfg.method, "output": cfg.output, "clock": cfg.clock,
              "speedup": cfg.speedup, "seed": cfg.scenario.seed,
              "gains": cfg.scenario.vehicle.gains, "guidance": cfg.scenario.guidance,
              "engine": cfg.engine, "autopilot": cfg.autopilot}
    if cfg.radio == "mqtt":  # where the key came from, never the key
        record["radio"] = {"kind": "mqtt", "broker": str(cfg.broker or BrokerAddress()),
                           "tls": cfg.mqtt_auth.tls or (cfg.broker is not None
                                                        and cfg.broker.tls),
                           "key": cfg.radio_key_origin}
    (out / "run.json").write_text(json.dumps(record, indent=2) + "\n")
    return scenario_path


def fly(cfg: RunConfig) -> RunResult:
    if cfg.radio == "mqtt" and cfg.radio_key is None:
        # secure by default: every party is ours, so a key no one else knows signs the run
        cfg.radio_key, cfg.radio_key_origin = os.urandom(KEY_BYTES), "fresh for this run"
    if cfg.engine == "batch":
        from gcs_tools.batch_run import fly_batch

        return fly_batch(cfg, prepare_run_dir(cfg))
    out = cfg.out_dir
    scenario_path = prepare_run_dir(cfg)
    result = RunResult(out_dir=out, tlog=out / "flight.tlog")
    ids = cfg.scenario.drone_ids
    per_process = cfg.agents_per_process or default_agents_per_process(len(ids))
    result.hosts = agent_hosts(list(ids), per_process)
    base = free_udp_block(max(ids))
    # Bound now (the fdm's first packets queue in its buffer), its thread started only after
    # the last spawn: fork + preexec_fn is not safe while other threads run.
    feed_port = free_udp_port() if cfg.mqtt_feed is not None else None
    relay = GcsRelay(result.tlog, forward_to=cfg.gcs,
                     mirror_to=[("127.0.0.1", feed_port)] if feed_port is not None else [])
    py = sys.executable
    clock_args = {"lockstep": ["--lockstep"], "realtime": [],
                  "speedup": ["--speedup", f"{cfg.speedup:g}"]}[cfg.clock]
    env = dict(os.environ)
    for name in (KEY_ENV, RADIO_KEY_ENV, USERNAME_ENV, PASSWORD_ENV):
        env.pop(name, None)
    env |= cfg.mqtt_auth.child_env()
    bridge_env = dict(env)  # the bridge signs nothing: no key of ours in its environment
    if cfg.signing_key is not None:
        env[KEY_ENV] = cfg.signing_key.hex()
    procs: dict[str, subprocess.Popen[bytes]] = {}
    radio_args: list[str] = []
    if cfg.radio == "mqtt":
        radio_args = ["--radio", "mqtt", "--broker", str(cfg.broker or BrokerAddress()),
                      "--mqtt-prefix", cfg.mqtt_prefix, *cfg.mqtt_auth.child_args()]
        if cfg.radio_key is not None:
            env[RADIO_KEY_ENV] = cfg.radio_key.hex()
    started = time.monotonic()
    try:
        # Agents first: in lockstep the fdm's first tick marker must find them listening.
        for name, sysids in result.hosts.items():
            which = (["--id", str(sysids[0])] if len(sysids) == 1
                     else ["--ids", ",".join(map(str, sysids))])
            procs[name] = _spawn(
                [py, "-m", "agent", str(scenario_path), *which, "--method", cfg.method,
                 "--output", cfg.output, "--base-port", str(base),
                 *(["--lockstep"] if cfg.clock == "lockstep" else []), *radio_args],
                out / "logs" / f"{name}.log", env)
        ports = {base + s - 1: name for name, sysids in result.hosts.items() for s in sysids}
        if cfg.mqtt_feed is not None and feed_port is not None:
            procs["mqtt-bridge"] = _spawn(
                [py, "-m", "gcs_tools", "mqtt-bridge", "--scenario", str(scenario_path),
                 "--listen", f"127.0.0.1:{feed_port}", "--broker", str(cfg.mqtt_feed),
                 "--prefix", cfg.mqtt_prefix, *cfg.mqtt_auth.child_args()],
                out / "logs" / "mqtt-bridge.log", bridge_env)
            ports[feed_port] = "mqtt-bridge"
        not_listening = _wait_listening(ports, procs)
        if not_listening:
            exited = [name for name, p in procs.items() if p.poll() is not None]
            for name in procs:
                if name in exited:
                    result.failed.append(name)
                elif name in not_listening and not exited:
                    result.failed.append(name)
                    result.reasons[name] = (f"not listening on its port(s) within "
                                            f"{LISTEN_TIMEOUT_S:g} s")
            # else: still starting when another one failed (e.g. none reached the MQTT
            # broker, and the first to give up ended the wait): not blamed
            raise _AbortError
        fdm_cmd = [py, "-m", "fdm", str(scenario_path), *clock_args,
                   "--gcs", f"127.0.0.1:{relay.port}", "--agent-base-port", str(base),
                   *(["--no-radio"] if cfg.radio == "mqtt" else []),
                   "--autopilot", cfg.autopilot]
        if cfg.duration_s is not None:
            fdm_cmd += ["--duration", f"{cfg.duration_s:g}"]
        fdm_cmd += cfg.fdm_args
        if cfg.lockstep_timeout_s is not None:
            fdm_cmd += ["--lockstep-timeout", repr(cfg.lockstep_timeout_s)]
        procs["fdm"] = _spawn(fdm_cmd, out / "logs" / "fdm.log", env)
        relay.start()
        fdm = procs["fdm"]
        while fdm.poll() is None:
            for name, p in procs.items():
                if name != "fdm" and p.poll() is not None:
                    result.failed.append(name)
            if result.failed:
                break
            time.sleep(0.1)
    except KeyboardInterrupt:
        result.interrupted = True
    except _AbortError:
        pass
    finally:
        # how the agents still there are, before they are stopped: a hung one is "T" (stopped)
        states = {name: _proc_state(p.pid) for name, p in procs.items() if p.poll() is None}
        _stop_all(procs)
        relay.stop()
    result.wall_s = time.monotonic() - started
    from gcs_tools import agent_summary

    agent_summary.record(out)  # their CPU per tick and method counters, into run.json
    for name, p in procs.items():
        result.returncodes[name] = p.returncode
    fdm_rc = result.returncodes.get("fdm")
    if fdm_rc not in (0, None) and "fdm" not in result.failed and not result.interrupted:
        result.failed.append("fdm")
    _blame_silent(result, out / "logs" / "fdm.log", states)
    # Agents we stopped with SIGTERM exit 0; any other code is a failure of theirs.
    for name, rc in result.returncodes.items():
        if name != "fdm" and rc not in (0, -signal.SIGTERM) and name not in result.failed:
            result.failed.append(name)
            # its exit code said (a kill after the grace, a watchdog's 1): a failure that
            # left no line of its own in its log is still named
            result.reasons.setdefault(name, describe_exit(rc))
    return result


_SILENT = re.compile(r"lockstep: no setpoint for t=([0-9.]+) s from sysid ([0-9, ]+) after")
_STATES = {"T": "stopped", "t": "stopped by a tracer", "D": "in uninterruptible sleep",
           "Z": "exited"}


def _proc_state(pid: int) -> str | None:
    """The kernel's one-letter state of a process (R, S, T, ...), None when unknown."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def _blame_silent(result: RunResult, fdm_log: Path, states: dict[str, str | None]) -> None:
    """A lockstep fdm that timed out named the silent sysids: the agents flying them failed
    (a hung agent never exits, so nothing else would name it), not the fdm."""
    if result.returncodes.get("fdm") != 1:
        return
    try:
        match = _SILENT.search(fdm_log.read_text(errors="replace"))
    except OSError:
        return
    if match is None:
        return
    silent = {int(s) for s in match.group(2).split(",")}
    blamed = False
    for name, sysids in result.hosts.items():
        if silent & set(sysids) and name not in result.failed:
            state = _STATES.get(states.get(name) or "", "running")
            result.failed.append(name)
            result.reasons[name] = (f"silent: no setpoint for t={match.group(1)} s within the "
                                    f"lockstep timeout; the process was {state}")
            blamed = True
    if blamed and "fdm" in result.failed:
        result.failed.remove("fdm")


def describe_exit(returncode: int | None) -> str:
    """``exit N`` or ``killed by SIGNAME`` (Popen's negative return codes)."""
    if returncode is None:
        return "still running"
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit {returncode}"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario file or shipped name (default: paper_three_drones)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output directory (default runs/<scenario>-<UTC time>)")
    parser.add_argument("--method", default="improved", choices=METHOD_CHOICES)
    add_output_argument(parser)
    parser.add_argument("--vehicles", choices=("fsitl", "ardupilot"), default="fsitl",
                        help="fsitl's fdm (default) or real ArduPlane SITL instances, one a "
                             "drone, taken off and handed over to the agents (--speedup K, "
                             f"default {ARDUPILOT_SPEEDUP:g}, or --realtime)")
    parser.add_argument("--ardupilot", default=None, metavar="PATH",
                        help="the arduplane SITL binary of --vehicles ardupilot (default: "
                             "arduplane on PATH)")
    parser.add_argument("--ardupilot-defaults", type=Path, default=None, metavar="PARM",
                        help="ArduPlane parameter file the instances start from (e.g. "
                             "ArduPilot's Tools/autotest/models/plane.parm)")
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true",
                       help="deterministic, as fast as the agents answer (default)")
    clock.add_argument("--realtime", action="store_true", help="real time, to watch in a GCS")
    clock.add_argument("--speedup", type=positive_arg, default=None, metavar="K",
                       help="K times real time")
    add_override_arguments(parser)
    parser.add_argument("--guidance", choices=("slots", "consensus"), default=None,
                        help="followers' guidance: slots in the leader's frame, or the "
                             "article's consensus (default: the scenario's guidance)")
    parser.add_argument("--gcs", type=address_arg, default=None, metavar="HOST:PORT",
                        help="forward the GCS link to a ground station (default with "
                             "--realtime/--speedup: 127.0.0.1:14550)")
    parser.add_argument("--no-report", action="store_true", help="skip report and plots")
    parser.add_argument("--engine", choices=("mavlink", "batch"), default="mavlink",
                        help="mavlink: fdm and agent processes over UDP (default); batch: "
                             "the same lockstep flight in this process, no sockets")
    add_autopilot_argument(parser)
    parser.add_argument("--agents-per-process", type=positive_int_arg, default=None, metavar="K",
                        help="agents carried by one process (default: 1 up to "
                             f"{ONE_PER_PROCESS_MAX} drones, else about {HOSTS_PER_CORE} "
                             "processes per core)")
    parser.add_argument("--lockstep-timeout", type=positive_arg, default=None, metavar="S",
                        help="wall seconds the fdm waits for a silent agent before the run "
                             "fails naming it (default: the fdm's, 30)")
    add_link_fault_arguments(parser)
    add_signing_arguments(parser)
    from agent.cli import add_radio_arguments

    add_radio_arguments(parser)  # --radio mqtt: the agents' radio; the fdm's is then off
    parser.add_argument("--mqtt", type=broker_arg, default=None, metavar="HOST:PORT",
                        help="also publish the state feed (fsitl mqtt-bridge) to this broker "
                             "(HOST:PORT, mqtt:// or mqtts://; TLS and credentials as for "
                             "--broker)")


def _link_fault_args(args: argparse.Namespace) -> list[str]:
    """The fdm's --link-* flags for those given (seeded by the scenario's --seed)."""
    out: list[str] = []
    for flag, value in (("--link-loss", args.link_loss), ("--link-latency-ms",
                        args.link_latency_ms), ("--link-duplicate", args.link_duplicate),
                        ("--link-reorder-ms", args.link_reorder_ms)):
        if value:
            out += [flag, repr(float(value))]
    return out


def default_out_dir(scenario: Scenario) -> Path:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{scenario.name}-{stamp}"


def summary_from_report(flight: FlightLog, ctx: MetricContext, report: Report,
                        scenario: Scenario, track: FleetTrack | None = None) -> list[str]:
    """Minimum separation, final pair distances, collisions: what a run prints at its end
    (``track``: the report's ``fleet_track``, when it has one)."""
    from gcs_tools.metrics import fleet_track, pair_distances

    if not flight.vehicles:
        return ["no vehicle positions (GLOBAL_POSITION_INT) in the log"]
    if track is None:
        track = fleet_track(flight, scenario.leader_id)
    min_sep = "n/a" if report.min_separation_m is None else f"{report.min_separation_m:.3f} m"
    lines = [
        f"simulated {report.duration_s:.1f} s, {len(track.sysids)} vehicles",
        f"minimum separation {min_sep} "
        f"(r_min {scenario.apf.r_min_m:g} m, {report.time_below_rmin_s:.2f} s below it)",
        f"collisions (closer than 2 x {ctx.collision_radius_m:g} m): {report.collisions}",
        "convergence (all formation pairs within +-10 %): "
        + (f"{report.convergence_time_s:.1f} s" if report.convergence_time_s is not None
           else "never"),
    ]
    pairs = ctx.pairs if len(ctx.pairs) <= 10 else ctx.pairs[:10]
    if len(track.time_s):
        idx = {s: k for k, s in enumerate(track.sysids)}
        known = [p for p in pairs if p[0] in idx and p[1] in idx]
        d = pair_distances(track.positions_m[-1:], [idx[p[0]] for p in known],
                           [idx[p[1]] for p in known])[0]
        finals = ", ".join(f"{p[0]}-{p[1]} {dist:.2f} m" for p, dist in zip(known, d, strict=True))
        more = f" (first 10 of {len(ctx.pairs)})" if len(ctx.pairs) > 10 else ""
        lines.append(f"final pair distances{more}: {finals}")
    return lines


def finish(cfg: RunConfig, result: RunResult, make_outputs: bool) -> int:
    """Parse the tlog once, print the summary and write report and plots: 0, or 1 on a log
    that cannot be summarised (still a clear message, never a traceback)."""
    from gcs_tools.metrics import compute_report, context_for, flight_arrays
    from gcs_tools.tlog import FlightLog

    scenario = cfg.scenario
    try:
        flight = FlightLog.load(result.tlog, scenario.home)
        ctx = context_for(scenario, flight)
        arrays = flight_arrays(flight, ctx)  # once, for the report, the summary and the plots
        report = compute_report(flight, ctx, cfg.method, scenario.seed, arrays=arrays)
        lines = summary_from_report(flight, ctx, report, scenario, arrays.track)
    except Exception as err:  # a broken log must still end with a clear message
        print(f"could not summarise {result.tlog}: {err}", file=sys.stderr)
        return 1
    for line in lines:
        print(line)
    if not flight.vehicles:
        return 1
    if make_outputs:
        from gcs_tools.plot import skipped_plots
        from gcs_tools.report import write_outputs

        write_outputs(flight, ctx, report, cfg.out_dir, arrays)
        print(f"report: {cfg.out_dir / 'report.md'}, plots in {cfg.out_dir}")
        for line in skipped_plots(flight):
            print(line)
    return 0


def run(args: argparse.Namespace) -> int:
    name = args.scenario or DEFAULT_SCENARIO
    try:
        scenario = effective_scenario(load_scenario(name), seed=args.seed, loss=args.loss,
                                      latency_ms=args.latency_ms, duration_s=args.duration,
                                      gains=args.gains, guidance=args.guidance)
    except ScenarioError as err:
        for line in err.errors:
            print(f"{name}: {line}", file=sys.stderr)
        return 2
    try:
        signing_key = key_from_args(args)
        radio_key, radio_key_origin = radio_key_from_args(args)
        mqtt_auth = auth_from_args(args)
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    clock = "realtime" if args.realtime else "speedup" if args.speedup else "lockstep"
    from scenarios.schema import mavlink_limit_error

    too_many = mavlink_limit_error(scenario.drone_ids)
    if args.engine == "mavlink" and too_many is not None:
        print(f"{name}: {too_many}", file=sys.stderr)
        return 2
    if args.engine == "batch":
        from batch.engine import batch_refusal

        refusal = batch_refusal(args.autopilot)
        if refusal is not None:
            print(refusal, file=sys.stderr)
            return 2
    if args.engine == "batch" and clock != "lockstep":
        print("--engine batch flies lockstep only (no wall clock to follow): drop "
              "--realtime / --speedup", file=sys.stderr)
        return 2
    output = args.output
    profile = PROFILES["ardupilot" if args.vehicles == "ardupilot" else args.autopilot]
    if output != AUTO_OUTPUT and not profile.accepts(output):
        print(profile.refusal(output), file=sys.stderr)  # as its agents would say it, at once
        return 2
    if output == "guided-slew" and clock == "lockstep" and args.vehicles == "fsitl":
        print(GUIDED_SLEW_LOCKSTEP, file=sys.stderr)
        return 2
    binary = None
    if args.vehicles == "ardupilot":
        from gcs_tools.ardupilot import find_binary

        if args.radio != "fdm" or args.mqtt is not None:
            print("--vehicles ardupilot: the fleet's relay carries the neighbour states "
                  "(--radio mqtt / --mqtt with ArduPlane instances are not wired)",
                  file=sys.stderr)
            return 2
        # what fsitl's fdm and its agent hosts do, which an ArduPlane fleet does not: said,
        # not silently dropped
        unwired = [flag for flag, given in (
            (f"--signing-key / --signing-key-file / ${KEY_ENV}", signing_key is not None),
            ("--link-*", bool(_link_fault_args(args))), ("--gcs", args.gcs is not None),
            ("--agents-per-process", args.agents_per_process is not None),
            ("--lockstep-timeout", args.lockstep_timeout is not None)) if given]
        if unwired:
            print(f"--vehicles ardupilot: {', '.join(unwired)} apply to fsitl's own vehicles "
                  "only", file=sys.stderr)
            return 2
        if args.lockstep or args.engine == "batch":
            print("--vehicles ardupilot: ArduPlane SITL keeps its own clock (no lockstep "
                  "with outside programs): use --speedup K or --realtime", file=sys.stderr)
            return 2
        try:
            binary = find_binary(args.ardupilot)
        except ValueError as err:
            print(err, file=sys.stderr)
            return 2
        if args.ardupilot_defaults is not None and not args.ardupilot_defaults.is_file():
            print(f"--ardupilot-defaults {args.ardupilot_defaults}: no such file",
                  file=sys.stderr)
            return 2
        if clock == "lockstep":
            clock, args.speedup = "speedup", ARDUPILOT_SPEEDUP
    elif args.ardupilot is not None or args.ardupilot_defaults is not None:
        print("--ardupilot / --ardupilot-defaults apply to --vehicles ardupilot only",
              file=sys.stderr)
        return 2
    gcs = args.gcs
    if gcs is None and clock != "lockstep" and binary is None:
        gcs = ("127.0.0.1", 14550)
    cfg = RunConfig(scenario=scenario, out_dir=args.out or default_out_dir(scenario),
                    method=args.method, output=output, clock=clock,
                    speedup=args.speedup or 1.0, gcs=gcs,
                    agents_per_process=args.agents_per_process, signing_key=signing_key,
                    fdm_args=_link_fault_args(args), radio=args.radio,
                    broker=args.broker, mqtt_prefix=args.mqtt_prefix, mqtt_feed=args.mqtt,
                    engine=args.engine, lockstep_timeout_s=args.lockstep_timeout,
                    autopilot=args.autopilot, mqtt_auth=mqtt_auth, radio_key=radio_key,
                    radio_key_origin=radio_key_origin)
    from agent.cli import radio_arguments_error

    radio_error = radio_arguments_error(args)
    if radio_error is not None:
        print(radio_error, file=sys.stderr)
        return 2
    if cfg.out_dir.exists() and not cfg.out_dir.is_dir():
        print(f"--out {cfg.out_dir}: exists and is not a directory", file=sys.stderr)
        return 2
    try:
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"--out {cfg.out_dir}: cannot create it: {err.strerror}", file=sys.stderr)
        return 2
    # SIGTERM stops a run like Ctrl-C (children stopped, tlog closed, summary printed); and
    # SIGINT is installed explicitly, since a shell's background job starts with it ignored.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    n = len(scenario.drone_ids)
    per_process = cfg.agents_per_process or default_agents_per_process(n)
    where = (f"{math.ceil(n / per_process)} process(es)" if cfg.engine == "mavlink"
             else "this process (batch engine)")
    print(f"fsitl run: {scenario.name}, method {cfg.method}, {clock}, "
          f"{scenario.duration_s:g} s simulated, {n} agents in {where} -> {cfg.out_dir}",
          flush=True)
    if binary is not None:
        from gcs_tools.ardupilot import fly_ardupilot

        result = fly_ardupilot(cfg, binary, args.ardupilot_defaults)
    else:
        result = fly(cfg)
    print(f"flown in {result.wall_s:.1f} s wall; tlog {result.tlog} "
          f"({result.tlog.stat().st_size if result.tlog.exists() else 0} bytes)")
    for name_ in result.failed:
        log = cfg.out_dir / "logs" / f"{name_}.log"
        tail = log.read_text(errors="replace").splitlines()[-5:] if log.exists() else []
        why = result.reasons.get(name_, describe_exit(result.returncodes.get(name_)))
        # name the sysids: in lockstep a dead agent is a silent vehicle the whole fleet waits on
        sysids = result.hosts.get(name_)
        who = f"{name_} (sysid {', '.join(map(str, sysids))})" if sysids else name_
        print(f"{who} failed ({why}); last lines of {log}:", file=sys.stderr)
        for line in tail:
            print(f"  {line}", file=sys.stderr)
    rc = finish(cfg, result, make_outputs=not args.no_report and result.tlog.exists())
    if result.interrupted:
        return 130
    return 1 if result.failed else rc
