"""The tree stays lint- and type-clean: ``ruff check .`` and ``mypy`` (strict, pyproject.toml).

Both tools run as subprocesses of this interpreter (the test extras install them), from the
repository root, with the configuration in pyproject.toml.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=240, check=False)


def test_ruff_check_is_clean() -> None:
    res = _run(["ruff", "check", "--no-cache", "."])
    assert res.returncode == 0, res.stdout + res.stderr


def test_mypy_strict_is_clean() -> None:
    res = _run(["mypy"])  # no paths: the packages listed in [tool.mypy]
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success" in res.stdout
