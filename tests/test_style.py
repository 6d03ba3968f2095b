"""The code keeps its style: `ruff check` and `ruff format --check` over src/, tests/, benchmarks/ and docs/hooks/
with the settings in pyproject.toml (ruff's version pinned in the test extra: its rules and its
formatting change between releases)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TREES = ["src", "tests", "benchmarks", "docs/hooks"]


def ruff(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args, *TREES],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


@pytest.mark.parametrize("args", [("check", "--output-format", "concise"), ("format", "--check")])
def test_ruff_finds_nothing(args):
    proc = ruff(*args)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ruff_sees_a_finding(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import os\nx = {'a':1}\n", encoding="utf-8")
    check = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--config", str(ROOT / "pyproject.toml"), str(bad)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    fmt = subprocess.run(
        [sys.executable, "-m", "ruff", "format", "--check", str(bad)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert check.returncode == 1 and "F401" in check.stdout
    assert fmt.returncode == 1
