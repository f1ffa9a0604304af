"""Agent process pieces without a vehicle: the --ids spec, batched frame conversion, CLI errors."""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from agent.cli import parse_ids
from agent.process import _global_position_to_ned, global_positions_to_ned
from gcs_tools.run import agent_hosts, default_agents_per_process
from scenarios import load_scenario

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(("spec", "ids"), [
    ("2", [2]),
    ("1-3", [1, 2, 3]),
    ("5,1,3", [1, 3, 5]),
    ("1-3, 7", [1, 2, 3, 7]),
    ("255", [255]),
])
def test_parse_ids_accepts_ranges_and_lists(spec: str, ids: list[int]) -> None:
    assert parse_ids(spec) == ids


@pytest.mark.parametrize(("spec", "says"), [
    ("3-1", "empty range"),
    ("1,x", "'x' is not an id"),
    ("", "is not an id"),
    ("1-", "is not an id"),
    ("0-2", "ids must be 1..255"),
    ("250-256", "ids must be 1..255"),
    ("1-3,2", "repeated id(s) 2"),
])
def test_parse_ids_rejects_bad_specs(spec: str, says: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError) as err:
        parse_ids(spec)
    assert says in str(err.value)


def _gpi(sysid: int, lat_e7: int, lon_e7: int, alt_mm: int, v_cms: tuple[int, int, int]
         ) -> mavlink.MAVLink_message:
    tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    packet = tx.global_position_int_encode(1000, lat_e7, lon_e7, alt_mm, alt_mm, *v_cms, 0)
    return mavlink.MAVLink(None).decode(bytearray(packet.pack(tx)))


def test_batched_conversion_is_bit_identical_to_one_message_at_a_time() -> None:
    """Lockstep determinism whatever the batch: a host's result must not depend on which
    other messages shared its conversion call."""
    scenario = load_scenario("swarm_50")
    rng = np.random.default_rng(7)
    msgs = [
        _gpi(int(rng.integers(1, 50)), 300_000_000 + int(rng.integers(-50_000, 50_000)),
             1_200_000_000 + int(rng.integers(-50_000, 50_000)),
             300_000 + int(rng.integers(-5_000, 5_000)),
             (int(rng.integers(-2000, 2000)), int(rng.integers(-2000, 2000)),
              int(rng.integers(-300, 300))))
        for _ in range(37)
    ]
    pos, vel = global_positions_to_ned(msgs, scenario.home)
    assert pos.shape == vel.shape == (37, 3)
    for k, msg in enumerate(msgs):
        p1, v1 = _global_position_to_ned(scenario, msg)
        assert np.array_equal(p1, pos[k]) and np.array_equal(v1, vel[k])
    for start, stop in ((0, 1), (3, 10), (20, 37)):  # any sub-batch gives the same bits
        p_sub, _ = global_positions_to_ned(msgs[start:stop], scenario.home)
        assert np.array_equal(p_sub, pos[start:stop])
    # and the values are right: the home itself is the NED origin, 10 cm/s is 0.1 m/s
    p_home, v_home = _global_position_to_ned(scenario, _gpi(1, 300_000_000, 1_200_000_000, 0,
                                                               (10, -20, 30)))
    assert np.allclose(p_home, 0.0, atol=1e-6)
    assert np.allclose(v_home, [0.1, -0.2, 0.3])


def test_empty_batch_converts_to_empty_arrays() -> None:
    pos, vel = global_positions_to_ned([], load_scenario("paper_three_drones").home)
    assert pos.shape == (0, 3) and vel.shape == (0, 3)


def test_default_agents_per_process() -> None:
    assert default_agents_per_process(3, cores=2) == 1
    assert default_agents_per_process(10, cores=2) == 1
    assert default_agents_per_process(11, cores=2) == 3
    assert default_agents_per_process(50, cores=2) == 13  # ceil(50 / 4): 4 host processes
    assert default_agents_per_process(50, cores=64) == 1


def test_agent_hosts_names_and_chunks() -> None:
    assert agent_hosts([1, 2, 3], 1) == {"agent1": [1], "agent2": [2], "agent3": [3]}
    assert agent_hosts([1, 2, 3, 5, 8], 2) == {"agents1-2": [1, 2], "agents3-5": [3, 5],
                                              "agent8": [8]}


def _agent(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agent", *args], capture_output=True,
                          text=True, cwd=REPO_ROOT, timeout=60)


@pytest.mark.parametrize(("args", "says"), [
    (["--ids", "3-1"], "--ids: bad id list '3-1': empty range"),
    (["--ids", "a-b"], "is not an id or a range"),
    (["--id", "2", "--ids", "1-3"], "not allowed with argument"),
    ([], "one of the arguments --id --ids is required"),
    (["--ids", "1-4"], "--ids 4: no such drone in scenario paper_three_drones (ids: 1, 2, 3)"),
    (["--id", "9"], "--id 9: no such drone in scenario paper_three_drones (ids: 1, 2, 3)"),
    (["--ids", "1-3", "--port", "20000"], "--port applies to --id only"),
])
def test_bad_agent_arguments_exit_2_with_a_message(args: list[str], says: str) -> None:
    proc = _agent(*args)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr
    assert "Traceback" not in proc.stderr


def test_taken_port_exits_2_naming_the_agent() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = int(taken.getsockname()[1])
        # agent 2 of a host based at port - 1 wants exactly the taken port
        proc = _agent("--ids", "1-3", "--base-port", str(port - 1), "--wait-first", "1")
    assert proc.returncode == 2, proc.stderr
    assert f"agent 2: cannot listen on 127.0.0.1:{port}" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_run_rejects_bad_agents_per_process() -> None:
    proc = subprocess.run([sys.executable, "-m", "gcs_tools", "run", "--agents-per-process",
                           "0"], capture_output=True, text=True, cwd=REPO_ROOT, timeout=60)
    assert proc.returncode == 2
    assert "--agents-per-process: must be >= 1" in proc.stderr
