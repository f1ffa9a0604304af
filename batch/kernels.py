"""Every numba kernel a flight may load, compiled (or loaded from numba's cache) at once.

Interface: ``compile_all()``. A cold compile of the kernels takes seconds (tens on a loaded
machine), longer than a test waits for a first heartbeat or a lockstep answer, so `.ci/run`
and the test session fill the cache with this before any fdm or agent process starts; each
process then only loads them. Here, above fdm and agent, because it names both.
"""

from __future__ import annotations


def compile_all() -> None:
    import numpy as np

    from agent.controller import compile_kernels as compile_agent_kernels
    from agent.vector import hear_edges
    from fdm import radio as fdm_radio
    from fdm import telemetry as tm
    from fdm.core import FleetCore
    from fdm.loops import compile_kernels, compile_sliced_kernel
    from scenarios import load_scenario, wire
    from scenarios.pid import VectorPid

    compile_kernels()  # the fdm's physics, and its threaded form for large batch fleets
    compile_sliced_kernel()
    compile_agent_kernels()
    one = np.zeros(1)
    tm.position_fields(one, one, one, one, np.zeros((1, 3)), one)  # the radio's relay's
    # the engine core's own kernels (snapshot, commands, failsafe, setpoints, schedules)
    FleetCore(load_scenario("paper_three_drones")).step()
    VectorPid(1, 1.0, 0.1, 0.1).update(1.0, 0.0, 0.01)  # an attitude-output agent's kernel
    wire.load_kernels()  # every link's framing
    fdm_radio.load_kernels()  # the relay's deliveries, by destination
    row, ids = np.zeros((1, 3)), np.zeros(1, dtype=np.int64)  # a run stack's radio deliveries
    hear_edges(np.ones(1, dtype=np.bool_), one, 1, ids, row, row, np.zeros(1), np.zeros(1),
               np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))
