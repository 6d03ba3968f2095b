"""The package, its tests and the docs' build hook type-check: mypy over src/foxhunt, tests and
docs/hooks with the settings in pyproject.toml."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_mypy_finds_no_errors(tmp_path):
    from mypy import api

    stdout, stderr, status = api.run(
        [
            "--config-file",
            str(ROOT / "pyproject.toml"),
            "--cache-dir",
            str(tmp_path / "cache"),
            str(ROOT / "src" / "foxhunt"),
            str(ROOT / "tests"),
            str(ROOT / "docs" / "hooks"),
        ]
    )
    assert status == 0, stdout + stderr
