"""`fsitl run --engine batch`: the flight in this process (batch/engine.py), same run directory.

The batch engine reads the scenario file the MAVLink processes would read (DIR/scenario.yaml,
written by gcs_tools.run.prepare_run_dir), and its GCS datagrams go through the relay's own
recording (gcs_tools.relay.TlogRecorder), so flight.tlog, the report and the plots come from
exactly the same code as for a MAVLink run. A fleet beyond MAVLink's 255 sysids cannot be
a tlog: its GLOBAL_POSITION_INT stream goes to DIR/flight.npz instead (gcs_tools.flight_arrays),
which the report, plots and compare read like a tlog.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from agent.summary import summary_record
from batch.engine import BatchConfig, BatchFlight
from gcs_tools import agent_summary
from gcs_tools.flight_arrays import PositionRecord
from gcs_tools.relay import TlogRecorder
from scenarios import load_scenario
from scenarios.schema import mavlink_limit_error

if TYPE_CHECKING:
    from gcs_tools.run import RunConfig, RunResult


def fly_batch(cfg: RunConfig, scenario_path: Path) -> RunResult:
    from gcs_tools.run import RunResult

    scenario = load_scenario(str(scenario_path))
    as_tlog = mavlink_limit_error(scenario.drone_ids) is None
    result = RunResult(out_dir=cfg.out_dir,
                       tlog=cfg.out_dir / ("flight.tlog" if as_tlog else "flight.npz"))
    started = time.monotonic()
    recorder = TlogRecorder(result.tlog) if as_tlog else None
    positions = None if as_tlog else PositionRecord()
    try:
        flight = BatchFlight(BatchConfig(scenario, cfg.method, cfg.output, cfg.duration_s,
                                         cfg.autopilot),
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
