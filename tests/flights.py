"""MAVLink lockstep flights flown once per test session, for every test that needs the same one.

One concern: a closed-loop flight (`fsitl run`'s ``fly``: fdm and agent processes over
loopback UDP, lockstep) costs seconds of wall time per simulated second on 2 cores, and
several test files fly the very same flight. ``SharedFlights.get``
flies each (scenario, duration, method, output) once and hands every caller the result.
Lockstep makes that sound: the same flight twice gives the same tlog, byte for byte
(tests/closedloop/test_paper_scenario.py), and a shorter flight's tlog is the longer one's
first bytes, which ``tlog_prefix_of`` lets a test compare with. The agents fly in host
processes (``hosted_agents_per_process``: one for three drones, two above), which is
byte-identical to one process per agent (tests/agent/test_agent_host.py) and costs about 30 %
less CPU (two interpreters fewer for three drones, and fewer wake-ups per tick).

Interface (fixture ``shared_flights`` in tests/conftest.py):
    SharedFlights(root).get(name, duration_s, method="improved", output="velocity")
        -> RunResult (asserted ok)
    SHIPPED_FLIGHT_S[name]  # the duration tests/closedloop/test_shipped_scenarios.py flies

Under pytest-xdist every worker has a SharedFlights on the same root: the first worker to
need a flight flies it while holding a lock on it, the others wait on that lock and read its
result, so no flight is flown twice in a session.
"""

from __future__ import annotations

import fcntl
import math
import pickle
from pathlib import Path

from gcs_tools.run import RunConfig, RunResult, fly
from scenarios import load_scenario
from scenarios.variants import effective_scenario

# The closed-loop flight of each shipped scenario that test_shipped_scenarios flies (the
# reasons for each duration are there); test_equivalence compares the batch engine with them.
SHIPPED_FLIGHT_S: dict[str, float] = {
    "paper_three_drones": 120.0,  # test_paper_scenario's flight: its formation converges
    "paper_obstacle": 45.0,
    "intruder": 42.0,
    "dense_ten": 25.0,
    "swarm_50": 10.0,
    "paper_turns": 300.0,
    "climb_turn": 150.0,
}


def hosted_agents_per_process(n_drones: int) -> int:
    """All agents in one host up to three drones, else two hosts."""
    return n_drones if n_drones <= 3 else math.ceil(n_drones / 2)


class SharedFlights:
    def __init__(self, root: Path) -> None:
        self.root = root
        self._flown: dict[tuple[str, float, str, str], RunResult] = {}

    def get(self, name: str, duration_s: float, method: str = "improved",
            output: str = "velocity") -> RunResult:
        key = (name, duration_s, method, output)
        if key not in self._flown:
            self._flown[key] = self._fly_once(*key)
        return self._flown[key]

    def _fly_once(self, name: str, duration_s: float, method: str, output: str) -> RunResult:
        out_dir = self.root / f"{name}-{duration_s:g}s-{method}-{output}"
        done = out_dir.with_suffix(".result")
        with (self.root / f"{out_dir.name}.lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another worker flying it: wait for its result
            if done.exists():
                result: RunResult = pickle.loads(done.read_bytes())
                return result
            scenario = effective_scenario(load_scenario(name), duration_s=duration_s)
            per_process = hosted_agents_per_process(len(scenario.drone_ids))
            result = fly(RunConfig(scenario=scenario, out_dir=out_dir, method=method,
                                   output=output, agents_per_process=per_process))
            assert result.ok, f"{name}: processes failed: {result.failed} {result.reasons}"
            done.write_bytes(pickle.dumps(result))
            return result


def tlog_prefix_of(longer: Path, shorter: Path, out: Path) -> Path:
    """``longer``'s first len(shorter) bytes, written to ``out``: what the shorter flight's
    tlog is if both are the same lockstep flight."""
    data = longer.read_bytes()
    n = shorter.stat().st_size
    assert len(data) >= n, f"{longer} ({len(data)} B) is shorter than {shorter} ({n} B)"
    out.write_bytes(data[:n])
    return out
