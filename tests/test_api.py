"""The public API resolves, and the command line starts without the heavy imports."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import foxhunt

PACKAGES = [
    "foxhunt",
    "foxhunt.models",
    "foxhunt.estimators",
    "foxhunt.planning",
    "foxhunt.sim",
    "foxhunt.outputs",
    "foxhunt.flight",
    "foxhunt.apps",
]


@pytest.mark.parametrize("package", PACKAGES)
def test_every_name_in_all_resolves(package):
    mod = importlib.import_module(package)
    for name in mod.__all__:
        obj = getattr(mod, name) if hasattr(mod, name) else importlib.import_module(f"{package}.{name}")
        assert obj is not None, f"{package}.{name}"


def test_top_level_names_are_the_subpackages_objects():
    from foxhunt.flight.plan_engine import PlanEngine
    from foxhunt.sim.loop import simulate

    assert foxhunt.simulate is simulate and foxhunt.PlanEngine is PlanEngine
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        foxhunt.no_such_name  # noqa: B018


def test_cli_starts_without_matplotlib_or_scipy_stats():
    """`foxhunt --help` and the import of the command line load neither (they cost ~1 s)."""
    code = "import sys, foxhunt.apps.cli; print(sorted(m for m in ('matplotlib', 'scipy.stats') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"
