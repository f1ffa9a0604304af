"""fdm: the simulator process — N fixed-wing aircraft as MAVLink 2 vehicles (never imports agent).

Physics side: airframe.py (Airframe), model.py (FleetState, step), pid.py, loops.py
(InnerLoops), analysis.py (`fsitl loops`), clock.py (Clock). I/O side: telemetry.py
(FleetTelemetry, message builders), vehicle.py (Vehicle: one endpoint per aircraft, sysid s,
compid 1, a GCS and an agent UDP link), params.py (ParamTable bound to live gains / limits),
radio.py (neighbour relay), sim.py (Sim: the control-period loop, realtime / speedup /
lockstep), cli.py (`fsitl fdm`, `python -m fdm`). Contracts: docs/architecture.md.
"""

import scenarios  # noqa: F401 - first: it sets numpy up before numpy loads

