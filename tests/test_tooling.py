"""The tree stays lint- and type-clean: ``ruff check .`` and ``mypy`` (strict, pyproject.toml).

Both tools run as subprocesses of this interpreter (the test extras install them), from the
repository root, with the configuration in pyproject.toml.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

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


@pytest.mark.parametrize("package", ["scenarios", "fdm", "agent", "gcs_tools", "batch"])
def test_each_package_keeps_numpy_off_its_avx512_loops(package: str) -> None:
    """numpy's AVX-512 exp / log / sin differ from numba's libm in the last bit, and the
    engines' byte-identical flights rest on them agreeing (scenarios/__init__.py): any
    fsitl package imported before numpy turns those loops off."""
    code = (f"import {package}, os; from numpy._core._multiarray_umath import "
            "__cpu_features__ as f; print(os.environ['NPY_DISABLE_CPU_FEATURES'], "
            "f.get('AVX512_ICL'), f.get('X86_V4'))")
    env = {k: v for k, v in os.environ.items() if k != "NPY_DISABLE_CPU_FEATURES"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout.split()
    assert "X86_V4" in out[:-2] and "AVX512_ICL" in out[:-2]
    assert out[-2:] == ["False", "False"]
