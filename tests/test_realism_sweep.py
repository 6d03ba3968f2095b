"""The measurement-error study with `foxhunt sweep`: every error source's keys sweep, and a sweep's cells are
the Monte Carlo of benchmarks/study_realism.py's scenarios to the bit (short missions, few runs)."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import distributed  # the test extra installs dask[distributed]
import pytest

from foxhunt.apps import sweep as sweeps

ROOT = Path(__file__).resolve().parent.parent
RUNS, DURATION = 5, 30.0


def study():
    spec = importlib.util.spec_from_file_location("study_realism", ROOT / "benchmarks" / "study_realism.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def client():
    with sweeps.local_cluster(1, processes=False) as c, distributed.Client(c) as cl:
        yield cl


NS = (3.0, 10.0)  # clock offsets [ns]: the study's unit (the sweep's values are the study's ns * 1e-9, to the bit)
# (the sweep's [set] and [grid], the study's scenario of a cell)
CASES = {
    "range": (
        '"measurement.reference_range" = 8000.0',
        '"measurement.path_loss_exponent" = [2.0, 4.0]\n"estimator.model_range_noise" = [true, false]',
        lambda s, v: s.scenario(
            exponent=v["measurement.path_loss_exponent"], modelled=v["estimator.model_range_noise"]
        ),
    ),
    "position": (
        "",
        '"uav.position_std" = [5.0, 20.0]\n"estimator.model_position_errors" = [true, false]',
        lambda s, v: s.scenario(position_std=v["uav.position_std"], modelled=v["estimator.model_position_errors"]),
    ),
    "bias": (
        '"uav.position_bias_tau" = 60.0',
        '"uav.position_bias_std" = [2.0, 10.0]\n"estimator.model_position_errors" = [true, false]',
        lambda s, v: s.scenario(bias_std=v["uav.position_bias_std"], modelled=v["estimator.model_position_errors"]),
    ),
    "clock": (
        '"reference.position" = [1000.0, -2000.0]',
        (
            f'"measurement.clock_offset_std" = [{", ".join(repr(ns * 1e-9) for ns in NS)}]\n'
            '"estimator.model_clock_offsets" = [true, false]'
        ),
        lambda s, v: s.clock_scenario(
            {ns * 1e-9: ns for ns in NS}[v["measurement.clock_offset_std"]], v["estimator.model_clock_offsets"]
        ),
    ),
    "height": (
        '"uav[1].altitude" = 300.0\n"uav[2].altitude" = 2500.0\n"prior.altitude" = 0.0',
        '"emitter.altitude" = [0.0, 500.0]\n"prior.altitude_std" = [0.0, 300.0]',
        lambda s, v: s.height_scenario(v["emitter.altitude"], v["prior.altitude_std"] > 0, (300.0, 2500.0)),
    ),
}


def _value(text: str):
    """A sweep.csv value: a bool or a number."""
    return {"True": True, "False": False, "true": True, "false": False}[text] if text.isalpha() else float(text)


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_sweep_over_each_error_source_is_the_studys_monte_carlo(case, client, tmp_path):
    fixed, grid, make = CASES[case]
    text = f'scenario = "default"\nruns = {RUNS}\n[set]\nduration = {DURATION}\n{fixed}\n[grid]\n{grid}\n'
    path = tmp_path / "sweep.toml"
    path.write_text(text, encoding="utf-8")
    sw = sweeps.load_sweep(path)
    sweeps.run_sweep(sw, tmp_path / "out", client, progress=False)
    with open(tmp_path / "out" / "sweep.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    s = study()
    keys = [k for k in rows[0] if "." in k]
    finals = set()
    for row in rows:
        values = {k: _value(row[k]) for k in keys}
        rmse, bound, _, _ = s.final(make(s, values).with_overrides(duration=DURATION), RUNS)
        assert float(row["final_rmse"]) == rmse and float(row["final_bound"]) == bound, (case, values)
        finals.add((rmse, bound))
    assert len(finals) == 4  # every key changes the result


def test_the_studys_sweep_file_is_its_first_table():
    """benchmarks/realism_sweep.toml: docs/realism.md's range-dependent-noise grid (the study's exponents,
    its reference range, modelled and not, its run count)."""
    s = study()
    sw = sweeps.load_sweep(ROOT / "benchmarks" / "realism_sweep.toml")
    cells = {(c.values["measurement.path_loss_exponent"], c.values["estimator.model_range_noise"]) for c in sw.cells}
    assert cells == {(n, m) for n in s.EXPONENTS for m in (True, False)}
    assert {c.runs for c in sw.cells} == {800}
    assert {c.scenario.measurement.reference_range for c in sw.cells} == {s.REFERENCE_RANGE}
