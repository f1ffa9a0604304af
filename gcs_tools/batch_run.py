"""`fsitl run --engine batch`: the flight in this process (batch/engine.py), same run directory.

The batch engine reads the scenario file the MAVLink processes would read (DIR/scenario.yaml,
written by gcs_tools.run.prepare_run_dir), and its GCS datagrams go through the relay's own
recording (gcs_tools.relay.TlogRecorder), so flight.tlog, the report and the plots come from
exactly the same code as for a MAVLink run. A fleet beyond MAVLink's 255 sysids cannot be
a tlog: its GLOBAL_POSITION_INT stream goes to DIR/flight.npz instead (gcs_tools.flight_arrays),
which the report, plots and compare read like a tlog. Such a fleet, when agent/vector.py
covers its guidance and method, flies as a one-run stack (batch/stack.py): its agents
vectorized over the fleet, the same GLOBAL_POSITION_INT stream recorded.

Interface: ``fly_batch(cfg, scenario_path) -> RunResult``; ``fly_one_run_stack(stack,
out_dir) -> Path``: a built one-run RunStack flown, flight.npz (returned) and the agents'
summaries written (what `fsitl bench --batch` times with the report).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from agent.summary import summary_record
from batch.engine import BatchConfig, BatchFlight
from batch.stack import RunStack, unsupported
from gcs_tools import agent_summary
from gcs_tools.flight_arrays import PositionRecord
from gcs_tools.relay import TlogRecorder
from scenarios import Scenario, load_scenario
from scenarios.autopilots import AUTO_OUTPUT, PROFILES
from scenarios.autopilots import DEFAULT_PROFILE as DEFAULT_AUTOPILOT
from scenarios.schema import mavlink_limit_error

if TYPE_CHECKING:
    from gcs_tools.run import RunConfig, RunResult


def fly_batch(cfg: RunConfig, scenario_path: Path) -> RunResult:
    from dataclasses import replace

    from gcs_tools.run import RunResult, usable_cores

    if cfg.output == AUTO_OUTPUT:  # no vehicle to ask: what its profile flies first
        cfg = replace(cfg, output=PROFILES[cfg.autopilot].default_output)

    scenario = load_scenario(str(scenario_path))
    as_tlog = mavlink_limit_error(scenario.drone_ids) is None
    if not as_tlog and cfg.autopilot == DEFAULT_AUTOPILOT and unsupported(
            scenario, cfg.method, cfg.output) is None:
        return _fly_stack(cfg, scenario)
    result = RunResult(out_dir=cfg.out_dir,
                       tlog=cfg.out_dir / ("flight.tlog" if as_tlog else "flight.npz"))
    started = time.monotonic()
    recorder = TlogRecorder(result.tlog) if as_tlog else None
    positions = None if as_tlog else PositionRecord()
    try:
        flight = BatchFlight(BatchConfig(scenario, cfg.method, cfg.output, cfg.duration_s,
                                         cfg.autopilot, threads=usable_cores()),
                             recorder.datagram if recorder is not None else None, positions)
        flight.run()
        agent_summary.record(cfg.out_dir, [
            summary_record(c.sysid, cfg.method, c.times, c.method.stats())
            for c in flight.controllers])  # as the MAVLink agents' exit summaries
    except KeyboardInterrupt:
        result.interrupted = True
    except FloatingPointError as err:
        result.failed.append("batch")
        result.reasons["batch"] = f"simulation failed: {err}"
    finally:
        if recorder is not None:
            recorder.close()
        if positions is not None:
            positions.save(result.tlog, scenario.drone_ids)
    result.wall_s = time.monotonic() - started
    return result


def _fly_stack(cfg: RunConfig, scenario: Scenario) -> RunResult:
    """A fleet beyond 255 sysids that agent/vector.py covers: one run stack (batch/stack.py),
    vectorized over the fleet; it records what flight.npz holds (GLOBAL_POSITION_INT)."""
    from gcs_tools.run import RunResult, usable_cores

    result = RunResult(out_dir=cfg.out_dir, tlog=cfg.out_dir / "flight.npz")
    started = time.monotonic()
    try:
        stack = RunStack([scenario], cfg.method, cfg.duration_s or scenario.duration_s,
                         threads=usable_cores())
        fly_one_run_stack(stack, cfg.out_dir)
    except KeyboardInterrupt:
        result.interrupted = True
    except FloatingPointError as err:
        result.failed.append("batch")
        result.reasons["batch"] = f"simulation failed: {err}"
    result.wall_s = time.monotonic() - started
    return result


def fly_one_run_stack(stack: RunStack, out_dir: Path) -> Path:
    """Fly a one-run stack and write what its run directory holds of the flight:
    flight.npz (returned) and the agents' summaries (gcs_tools.agent_summary)."""
    scenario = stack.scenarios[0]
    flown = stack.run()
    record = PositionRecord()
    record.time_ms = [round(t * 1000) for t in flown.t_s]
    record.rows = list(flown.gpi[:, 0])
    path = out_dir / "flight.npz"
    record.save(path, scenario.drone_ids)
    times = stack.agent_times()
    agent_summary.record(out_dir, [summary_record(s, stack.method, times, {})
                                   for s in scenario.drone_ids])
    return path
