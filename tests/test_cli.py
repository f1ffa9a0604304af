"""The command line as a whole: help lists every subcommand, bad input exits 2 with a message
naming what is wrong and never a traceback (real subprocesses, as a user runs them)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

from gcs_tools.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
# The commands run from tmp dirs too: the checkout must be importable without an install.
ENV = os.environ | {"PYTHONPATH": os.pathsep.join(
    p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}

# A scenario that parses as YAML but breaks the schema in two named places.
MALFORMED = """name: broken
duration_s: 10
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
drones:
  - {id: 1, role: leader, start: {x_m: 0, y_m: 0, alt_m: 100}}
  - {id: 2, role: follower, start: {x_m: 0, y_m: 4, alt_m: high}}
route: [{x_m: 0, y_m: 0, alt_m: 100}, {x_m: 100, y_m: 0, alt_m: 100}]
wingspan_m: 2
"""


@dataclass(frozen=True)
class Done:
    argv: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str


def run_all(argvs: Sequence[Sequence[str]], cwd: Path, timeout_s: float = 90.0) -> list[Done]:
    """Run the commands concurrently (each is mostly interpreter start-up) and collect them."""
    procs = [(tuple(a), subprocess.Popen([PY, "-m", "gcs_tools", *a], cwd=cwd, text=True,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                         stdin=subprocess.DEVNULL, env=ENV)) for a in argvs]
    done: list[Done] = []
    try:
        for argv, p in procs:
            out, err = p.communicate(timeout=timeout_s)
            done.append(Done(argv, p.returncode, out, err))
    finally:
        for _argv, p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return done


def test_help_lists_every_subcommand() -> None:
    proc = subprocess.run([PY, "-m", "gcs_tools", "--help"], capture_output=True, text=True,
                          cwd=REPO, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    listed = {line.split()[0] for line in proc.stdout.splitlines()
              if line.startswith("    ") and line.split()}
    assert set(COMMANDS) <= listed, f"missing from --help: {set(COMMANDS) - listed}"
    for name, (_module, help_text) in COMMANDS.items():
        assert help_text in proc.stdout, name


def in_process(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``fsitl ARGV`` in this interpreter (cheap: imports are shared); an uncaught exception
    fails the test, so "no traceback" holds here too."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's exit for --help and usage errors
        rc = int(exc.code) if isinstance(exc.code, int) else 2
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_subcommand_help(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Each subcommand configures its parser without error and describes itself."""
    rc, out, _err = in_process([name, "--help"], capsys)
    assert rc == 0
    assert out.startswith(f"usage: fsitl {name}")
    assert COMMANDS[name][1] in out


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_subcommand_unknown_flag_exits_2_with_its_usage(
        name: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _out, err = in_process([name, "--no-such-flag"], capsys)
    assert rc == 2
    # either the unknown flag is named, or a required argument that is missing is
    assert "--no-such-flag" in err or "required" in err, err
    assert f"usage: fsitl {name}" in err, err


@pytest.mark.parametrize(("module", "expected"), [("fdm", "--lockstep"), ("agent", "--id")])
def test_python_m_packages(module: str, expected: str) -> None:
    proc = subprocess.run([PY, "-m", module, "--help"], capture_output=True, text=True,
                          cwd=REPO, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage:") and expected in proc.stdout


def test_console_script_if_installed() -> None:
    exe = shutil.which("fsitl")
    if exe is None:
        pytest.skip("the fsitl console script is not installed on PATH (pip install -e .)")
    proc = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60,
                          check=False)
    assert proc.returncode == 0 and all(name in proc.stdout for name in COMMANDS)


def test_no_command_exits_2() -> None:
    (d,) = run_all([[]], REPO)
    assert d.returncode == 2 and "COMMAND" in d.stderr and "Traceback" not in d.stderr


def test_unknown_command_exits_2() -> None:
    (d,) = run_all([["fly-me"]], REPO)
    assert d.returncode == 2 and "invalid choice: 'fly-me'" in d.stderr


# One bad value per subcommand and the words the message must contain.
BAD_VALUES: dict[str, tuple[list[str], list[str]]] = {
    "validate": (["no_such_scenario_xyz"], ["no_such_scenario_xyz", "no such file"]),
    "loops": (["--gains", "sloppy"], ["--gains", "sloppy"]),
    "fdm": (["--speedup", "0"], ["--speedup"]),
    "agent": (["--id", "seven"], ["--id", "seven"]),
    "run": (["--loss", "1.5"], ["--loss", "1.5"]),
    "record": (["{tmp}/no/such/dir/x.tlog"], ["does not exist"]),
    "monitor": (["--listen", "nowhere"], ["--listen", "nowhere"]),
    "report": (["{tmp}/missing.tlog"], ["missing.tlog", "no such file"]),
    "plot": (["{tmp}/missing.tlog", "--out", "{tmp}/figs"], ["missing.tlog", "no such file"]),
    "compare": (["--runs", "0"], ["--runs", "0"]),
    "mqtt-bridge": (["--broker", "nowhere"], ["--broker", "nowhere"]),
    "bench": (["--sizes", "three"], ["--sizes", "three"]),
    "airframe-check": (["--ardupilot", "{tmp}/no_arduplane"], ["--ardupilot", "no_arduplane"]),
}


def test_bad_values_table_covers_every_command() -> None:
    assert set(BAD_VALUES) == set(COMMANDS)


def test_every_subcommand_bad_value_exits_2(tmp_path: Path) -> None:
    argvs = [[name, *(a.format(tmp=tmp_path) for a in args)]
             for name, (args, _words) in BAD_VALUES.items()]
    for d in run_all(argvs, tmp_path):
        words = BAD_VALUES[d.argv[0]][1]
        assert d.returncode == 2, (d.argv, d.returncode, d.stderr)
        assert "Traceback" not in d.stderr, (d.argv, d.stderr)
        for w in words:
            assert w in d.stderr, (d.argv, w, d.stderr)


def test_unknown_flag_is_blamed_on_the_subcommand(tmp_path: Path) -> None:
    (d,) = run_all([["bench", "--sizes", "3", "--no-such-flag"]], tmp_path)
    assert d.returncode == 2
    assert "usage: fsitl bench" in d.stderr
    assert "unrecognized arguments: --no-such-flag" in d.stderr


def test_every_scenario_command_rejects_a_malformed_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.yaml"
    bad.write_text(MALFORMED)
    tlog = tmp_path / "empty.tlog"
    tlog.write_bytes(b"")
    argvs = [
        ["validate", str(bad)],
        ["fdm", str(bad)],
        ["agent", str(bad), "--id", "1"],
        ["run", str(bad), "--out", str(tmp_path / "run")],
        ["compare", str(bad), "--out", str(tmp_path / "cmp")],
        ["report", str(tlog), "--scenario", str(bad)],
        ["plot", str(tlog), "--scenario", str(bad), "--out", str(tmp_path / "figs")],
    ]
    for d in run_all(argvs, tmp_path):
        assert d.returncode == 2, (d.argv, d.returncode, d.stderr)
        assert "Traceback" not in d.stderr, (d.argv, d.stderr)
        # both errors, each naming the field path
        assert "drones.1.start.alt_m" in d.stderr, (d.argv, d.stderr)
        assert "wingspan_m" in d.stderr, (d.argv, d.stderr)
    assert not (tmp_path / "run").exists() and not (tmp_path / "cmp").exists()


def test_yaml_syntax_error_names_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "syntax.yaml"
    bad.write_text("name: [unclosed\nduration_s: 3\n")
    for d in run_all([["run", str(bad)], ["compare", str(bad)]], tmp_path):
        assert d.returncode == 2 and "Traceback" not in d.stderr
        assert "syntax.yaml" in d.stderr and "line" in d.stderr, d.stderr
