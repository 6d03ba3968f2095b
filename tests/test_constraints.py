"""constraints.txt pins every dependency pyproject.toml names, within its range."""

from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


def pins(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            out[canonicalize_name(name)] = version
    return out


def requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    names = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        names += extra
    return [Requirement(r) for r in names]


def unpinned(pinned: dict[str, str]) -> list[str]:
    bad = []
    for req in requirements():
        version = pinned.get(canonicalize_name(req.name))
        if version is None or not req.specifier.contains(version, prereleases=True):
            bad.append(f"{req} (pinned: {version})")
    return bad


def test_every_dependency_is_pinned_within_its_range():
    assert unpinned(pins((ROOT / "constraints.txt").read_text(encoding="utf-8"))) == []


def test_a_missing_or_out_of_range_pin_is_found():
    pinned = pins((ROOT / "constraints.txt").read_text(encoding="utf-8"))
    del pinned["scipy"]
    pinned["numpy"] = "1.20.0"
    assert sorted(b.split()[0] for b in unpinned(pinned)) == ["numpy>=1.26", "scipy>=1.11"]
