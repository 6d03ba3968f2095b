"""The command line is built from the command registry and writes through the writer registry:
a command is one module in apps.commands.COMMANDS, an output format one registered writer."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import pkgutil
import types
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from foxhunt import geodesy
from foxhunt.apps import cli, commands
from foxhunt.outputs import writers


def short_scenario(tmp_path: Path) -> Path:
    text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    text = text.replace("duration = 300.0", "duration = 10.0")
    text += "\n[origin]\nlatitude = 47.0\nlongitude = 8.0\naltitude = 400.0\n"
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    return path


def invoke(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def test_every_command_module_is_registered_with_a_parser_and_a_run():
    """A module in apps/commands/ that is not in COMMANDS would be a command foxhunt never offers."""
    found = {m.name for m in pkgutil.iter_modules(commands.__path__)}
    assert found == {m.__name__.rsplit(".", 1)[1] for m in commands.COMMANDS}
    for module in commands.COMMANDS:
        assert callable(module.add_parser) and callable(module.run) and isinstance(module.NAME, str)
    (sub,) = [a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    assert list(sub.choices) == [m.NAME for m in commands.COMMANDS]  # foxhunt --help's order


def test_a_registered_command_module_is_parsed_and_run_by_main(monkeypatch):
    seen = []

    def add_parser(sub):
        p = sub.add_parser("toy", help="a toy command")
        p.add_argument("--n", type=int, default=1)
        return p

    def run(args):
        seen.append(args.n)
        return 7

    toy = types.SimpleNamespace(NAME="toy", add_parser=add_parser, run=run)
    monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS, toy])
    assert invoke(["toy", "--n", "3"])[0] == 7 and seen == [3]


def test_a_registered_writer_is_written_and_a_name_twice_or_unknown_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(writers, "WRITERS", dict(writers.WRITERS))

    @writers.register_writer("toy.txt")
    def write_toy(folder: Path, report) -> list[Path]:
        path = folder / "toy.txt"
        path.write_text(f"{report['x']}\n", encoding="utf-8")
        return [path]

    assert writers.write(tmp_path, {"x": 5}, ["toy.txt"]) == {"toy.txt": [tmp_path / "toy.txt"]}
    assert (tmp_path / "toy.txt").read_text(encoding="utf-8") == "5\n"
    with pytest.raises(ValueError, match="toy.txt"):
        writers.register_writer("toy.txt")(write_toy)
    with pytest.raises(KeyError, match="nope"):  # before anything is written
        writers.write(tmp_path / "none", {"x": 1}, ["toy.txt", "nope"])
    assert not (tmp_path / "none").exists()


def test_run_and_locate_write_every_file_through_the_registry(tmp_path, monkeypatch):
    """Each file of `run --kml --qgc-plan` and of `locate` comes from its registered writer: a writer
    replaced in WRITERS is the one the command calls."""
    monkeypatch.setattr(writers, "WRITERS", dict(writers.WRITERS))
    called: list[str] = []
    for name, fn in list(writers.WRITERS.items()):

        def spy(folder, report, _fn=fn, _name=name):
            called.append(_name)
            return _fn(folder, report)

        writers.WRITERS[name] = spy
    scen = short_scenario(tmp_path)
    code, _, err = invoke(["run", str(scen), "--out", str(tmp_path / "run"), "--kml", "--qgc-plan", "--no-progress"])
    assert code == 0, err
    assert called == ["trajectory.csv", "uavN.plan", "trajectory.kml", "trajectory.png", "error.png", "summary.json"]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    assert summary["qgc_plans"] == ["uav1.plan", "uav2.plan"]
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == sorted(
        ["trajectory.csv", "uav1.plan", "uav2.plan", "trajectory.kml", "trajectory.png", "error.png", "summary.json"]
    )
    called.clear()
    writers.WRITERS["locate.png"] = lambda folder, report: []  # a writer left out of the registry writes nothing
    log = tmp_path / "log.csv"
    log.write_text(_log_text(tmp_path / "run" / "trajectory.csv"), encoding="utf-8")
    code, _, err = invoke(
        ["locate", str(log), "--scenario", str(scen), "--out", str(tmp_path / "loc"), "--no-progress"]
    )
    assert code == 0, err
    assert called == ["locate.geojson", "locate.kml", "locate.json"]
    assert sorted(p.name for p in (tmp_path / "loc").iterdir()) == ["locate.geojson", "locate.json", "locate.kml"]


def _log_text(trajectory_csv: Path) -> str:
    """A flight log of the run's fixes with exact TOAs from a truth at (6000, 8000) m, height 0."""
    import csv

    with open(trajectory_csv, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    origin = geodesy.Origin(47.0, 8.0, 400.0)
    lines = ["time,uav,lat,lon,alt,toa"]
    for r in rows[1:]:
        for i in (1, 2):
            x, y, z = (float(r[f"uav{i}_{c}"]) for c in "xyz")
            lat, lon, alt = (float(v) for v in geodesy.to_geodetic(x, y, z, origin))
            toa = float(np.sqrt((6000.0 - x) ** 2 + (8000.0 - y) ** 2 + z**2) / 299_792_458.0)
            lines.append(f"{r['t']},{i},{lat!r},{lon!r},{alt!r},{toa!r}")
    return "\n".join(lines) + "\n"


def test_the_estimate_and_its_ring_are_converted_once_for_the_run_kml_and_locate(tmp_path, monkeypatch):
    """trajectory.kml and locate's outputs take the estimate and its 95 % ring from geodesy.estimate_latlon."""
    calls = []
    real = geodesy.estimate_latlon

    def spy(mean, cov, z, origin):
        calls.append(np.array(mean))
        return real(mean, cov, z, origin)

    monkeypatch.setattr(geodesy, "estimate_latlon", spy)
    scen = short_scenario(tmp_path)
    assert invoke(["run", str(scen), "--out", str(tmp_path / "run"), "--kml", "--no-progress"])[0] == 0
    assert len(calls) == 1
    log = tmp_path / "log.csv"
    log.write_text(_log_text(tmp_path / "run" / "trajectory.csv"), encoding="utf-8")
    code, _, err = invoke(
        ["locate", str(log), "--scenario", str(scen), "--out", str(tmp_path / "loc"), "--no-progress"]
    )
    assert code == 0, err
    assert len(calls) == 2
    got = json.loads((tmp_path / "loc" / "locate.json").read_text(encoding="utf-8"))["estimate"]
    np.testing.assert_allclose(calls[1], [got["x"], got["y"]], rtol=0, atol=1e-9)
