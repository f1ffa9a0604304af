"""The tree stays lint- and type-clean: ``ruff check`` and ``mypy`` (strict, pyproject.toml).

Both tools run as subprocesses of this interpreter (the test extras install them), from the
repository root, with the configuration in pyproject.toml. ``NOT_YET_CLEAN`` lists files
whose owners are still fixing findings; each is left out of one tool only. Widen by deleting
entries: when the set is empty this is exactly ``ruff check .`` and ``mypy``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]

# path (relative to the repository root) -> the tool that still reports it
NOT_YET_CLEAN: dict[str, str] = {
    "agent/attitude.py": "ruff",  # E501 at line 43
    "gcs_tools/compare.py": "ruff",  # E501 in the module docstring
    "gcs_tools/relay.py": "ruff",  # SIM105 at line 95
}


def _excluded(tool: str) -> list[str]:
    return sorted(p for p, t in NOT_YET_CLEAN.items() if t == tool)


def _run(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=240, check=False)


def test_not_yet_clean_entries_name_real_files() -> None:
    # A stale entry (file renamed or removed) would silently exclude nothing useful.
    assert all((REPO_ROOT / p).is_file() for p in NOT_YET_CLEAN)
    assert set(NOT_YET_CLEAN.values()) <= {"ruff", "mypy"}


def test_ruff_check_is_clean() -> None:
    args = ["ruff", "check", "--no-cache", "."]
    if excluded := _excluded("ruff"):
        args += ["--extend-exclude", ",".join(excluded)]
    res = _run(args)
    assert res.returncode == 0, res.stdout + res.stderr


def test_mypy_strict_is_clean() -> None:
    args = ["mypy"]  # no paths: the packages listed in [tool.mypy]
    for path in _excluded("mypy"):
        args += ["--exclude", f"^{path.replace('.', '[.]')}$"]
    res = _run(args)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success" in res.stdout
