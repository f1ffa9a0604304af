"""`fsitl run --engine batch`: the flight in this process (batch/engine.py), same run directory.

The batch engine reads the scenario file the MAVLink processes would read (DIR/scenario.yaml,
written by gcs_tools.run.prepare_run_dir), and its GCS datagrams go through the relay's own
recording (gcs_tools.relay.TlogRecorder), so flight.tlog, the report and the plots come from
exactly the same code as for a MAVLink run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from batch.engine import BatchConfig, BatchFlight
from gcs_tools.relay import TlogRecorder
from scenarios import load_scenario

if TYPE_CHECKING:
    from gcs_tools.run import RunConfig, RunResult


def fly_batch(cfg: RunConfig, scenario_path: Path) -> RunResult:
    from gcs_tools.run import RunResult

    result = RunResult(out_dir=cfg.out_dir, tlog=cfg.out_dir / "flight.tlog")
    started = time.monotonic()
    recorder = TlogRecorder(result.tlog)
    try:
        flight = BatchFlight(BatchConfig(load_scenario(str(scenario_path)), cfg.method,
                                         cfg.output, cfg.duration_s, cfg.autopilot),
                             recorder.datagram)
        flight.run()
    except KeyboardInterrupt:
        result.interrupted = True
    except FloatingPointError as err:
        result.failed.append("batch")
        result.reasons["batch"] = f"simulation failed: {err}"
    finally:
        recorder.close()
    result.wall_s = time.monotonic() - started
    return result
