"""The documentation site: `mkdocs build --strict` passes (no broken link or anchor, no page left out
of the navigation, no unresolved API reference), the generated reference pages hold what the code
says, and every module of the package has its API page."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
API = ROOT / "docs" / "reference" / "api"


def modules() -> set[str]:
    src = ROOT / "src"
    names = set()
    for path in (src / "foxhunt").rglob("*.py"):
        parts = path.relative_to(src).with_suffix("").parts
        if parts[-1] == "__main__":
            continue
        names.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_every_module_has_an_api_page_and_every_api_page_a_module():
    documented = set()
    for page in API.glob("*.md"):
        documented |= set(re.findall(r"^::: ([\w.]+)$", page.read_text(encoding="utf-8"), flags=re.MULTILINE))
    assert documented == modules()


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    site = tmp_path / "site"
    env = dict(
        os.environ,
        NO_MKDOCS_2_WARNING="1",
        PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]),
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--quiet",
            "-f",
            str(ROOT / "mkdocs.yml"),
            "-d",
            str(site),
        ],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    scenario = (site / "reference" / "scenario" / "index.html").read_text(encoding="utf-8")
    assert "<code>max_components</code>" in scenario and "<code>[reference]</code>" in scenario
    assert "generated:" not in scenario  # every placeholder was expanded
    cli = (site / "reference" / "cli" / "index.html").read_text(encoding="utf-8")
    assert "usage: foxhunt fly" in cli and "--leap-seconds" in cli
    api = (site / "reference" / "api" / "estimators" / "index.html").read_text(encoding="utf-8")
    assert "foxhunt.estimators.mixture" in api
