"""Every tutorial's commands, run as the page writes them, at small sizes: the docs cannot drift
from the code.

A tutorial page (docs/tutorials/*.md) is read block by block: a fenced block with a title
(```toml title="my.toml"```) is a file to write, every ```bash``` block is run in order in one
folder, and a block that is not run says why in a `<!-- not run: ... -->` line before it. The
only changes are the sizes below (fewer runs, shorter missions, free ports), each of which must
be found in its page. The README's first study is run the same way. Each test then checks what
its page says the commands give.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from foxhunt import geodesy

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ROOT / "docs" / "tutorials"
BLOCK = re.compile(
    r"^(?P<note><!-- not run: [^\n]+ -->\n)?```(?P<lang>\w*)(?: title=\"(?P<title>[^\"]+)\")?\n(?P<body>.*?)^```$",
    re.MULTILINE | re.DOTALL,
)
SHORT = [("duration = 300.0", "duration = 20.0")]


def resized(text: str, sizes: list[tuple[str, str]]) -> str:
    for old, new in sizes:
        assert old in text, f"the tutorial no longer has {old!r}: update its sizes here"
        text = text.replace(old, new)
    return text


def blocks(text: str) -> tuple[dict[str, str], list[str]]:
    """(files: title -> text, the bash blocks to run, in order)."""
    files, commands = {}, []
    for m in BLOCK.finditer(text):
        if m["title"]:
            files[m["title"]] = m["body"]
        elif m["lang"] == "bash" and not m["note"]:
            commands.append(m["body"])
    return files, commands


def shims(folder: Path) -> dict[str, str]:
    """An environment whose `foxhunt`, `python` and `dask` are this interpreter's (installed or not)."""
    bin_ = folder / ".bin"
    bin_.mkdir()
    for name, run in (("foxhunt", "-m foxhunt"), ("python", ""), ("dask", "-m dask")):
        path = bin_ / name
        path.write_text(f'#!/bin/sh\nexec "{sys.executable}" {run} "$@"\n', encoding="utf-8")
        path.chmod(path.stat().st_mode | stat.S_IXUSR)
    paths = [str(ROOT / "src"), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    return dict(os.environ, PATH=f"{bin_}{os.pathsep}{os.environ['PATH']}", PYTHONPATH=os.pathsep.join(paths))


def run_page(text: str, folder: Path, timeout: float = 600) -> str:
    """Write the page's files into folder and run its bash blocks there; -> their stdout."""
    files, commands = blocks(text)
    assert commands, "a tutorial without a command to run"
    for name, body in files.items():
        (folder / name).write_text(body, encoding="utf-8")
    script = "set -euo pipefail\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n" + "\n".join(commands)
    proc = subprocess.run(
        ["bash", "-c", script],
        check=False,
        cwd=folder,
        env=shims(folder),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, f"exit code {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


def page(name: str, sizes: list[tuple[str, str]]) -> str:
    return resized((TUTORIALS / name).read_text(encoding="utf-8"), sizes)


def test_every_bash_block_of_a_tutorial_is_run_or_says_why_not():
    for path in sorted(TUTORIALS.glob("*.md")):
        text = path.read_text(encoding="utf-8")
        fences = re.findall(r"^```bash$", text, flags=re.MULTILINE)
        commands = blocks(text)[1]
        skipped = re.findall(r"^<!-- not run: (.+) -->\n```bash$", text, flags=re.MULTILINE)
        assert len(fences) == len(commands) + len(skipped), path.name
        assert all(len(reason) > 10 for reason in skipped), path.name


@pytest.mark.slow
def test_the_readmes_first_study(tmp_path):
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    study = readme[readme.index("## Your first study of your own scenario") :]
    study = study[: study.index("\n## ", 5)]
    default = ROOT / "src" / "foxhunt" / "scenarios" / "default.toml"
    text = resized(
        study,
        [
            (
                "cp src/foxhunt/scenarios/default.toml my.toml",
                f"sed 's/^duration = 300.0/duration = 20.0/' {default} > my.toml",
            ),
            ("--runs 200", "--runs 2"),
        ],
    )
    assert len(blocks(text)[1][0].strip().splitlines()) <= 10  # "in ten lines or fewer"
    run_page(text, tmp_path)
    summary = json.loads((tmp_path / "study" / "summary.json").read_text())
    assert [c["label"] for c in summary["configs"]] == ["gradient-D", "gradient-A", "straight", "toward"]
    assert (tmp_path / "study" / "rmse_vs_bound.png").stat().st_size > 0
    assert json.loads((tmp_path / "first" / "summary.json").read_text())["steps"] == 300


@pytest.mark.slow
def test_own_scenario(tmp_path):
    out = run_page(page("own-scenario.md", [*SHORT, ("--runs 200", "--runs 3")]), tmp_path)
    summary = json.loads((tmp_path / "study" / "summary.json").read_text())
    labels = [c["label"] for c in summary["configs"]]
    assert labels == ["gradient-D", "gradient-A", "straight", "toward"] and summary["runs"] == 3
    printed = [line.split()[0] for line in out.splitlines() if " m  bound " in line]
    assert printed == labels  # read_study.py's lines
    run17 = json.loads((tmp_path / "run17" / "summary.json").read_text())
    assert (run17["run_index"], run17["planner"], run17["steps"]) == (17, "straight", 20)
    assert json.loads((tmp_path / "one" / "summary.json").read_text())["scenario"]["name"] == "my study"


def located(folder: Path) -> dict:
    return json.loads((folder / "locate.json").read_text())


def near_truth(report: dict, truth=(6000.0, 8000.0)) -> bool:
    """Within four 95 % semi-major axes of the truth (in the scenario's frame)."""
    miss = math.dist((report["estimate"]["x"], report["estimate"]["y"]), truth)
    return miss < 4 * report["ellipse95"]["semi_major"]


LOCATE = [("duration = 300.0", "duration = 60.0")]


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    """The folder the locate tutorial ran in (the ingest tutorial goes on from it)."""
    folder = tmp_path_factory.mktemp("locate")
    run_page(page("locate.md", LOCATE), folder)
    return folder


@pytest.mark.slow
def test_locate(flight):
    tmp_path = flight
    with open(tmp_path / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 60 and list(rows[0]) == ["time", "uav", "lat", "lon", "alt", "toa"]
    scenario, blind = located(tmp_path / "located"), located(tmp_path / "blind")
    assert near_truth(scenario) and scenario["fit"]["p_value"] > 0.001
    # without the scenario: another frame (the first fix), the same place within the ellipses
    assert blind["origin"] != scenario["origin"]
    frame = geodesy.Origin(**scenario["origin"])
    xy = geodesy.latlon_to_xy([blind["estimate"]["lat"], blind["estimate"]["lon"]], 0.0, frame)
    apart = math.dist(xy, (scenario["estimate"]["x"], scenario["estimate"]["y"]))
    assert apart < 4 * max(blind["ellipse95"]["semi_major"], scenario["ellipse95"]["semi_major"])


@pytest.mark.slow
def test_ingest(flight, tmp_path):
    shutil.copytree(flight, tmp_path, dirs_exist_ok=True, ignore=shutil.ignore_patterns(".bin"))
    run_page(page("ingest.md", []), tmp_path)
    with open(tmp_path / "ingested" / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 59  # every step's emission but the last (no fix after it), both UAVs
    report = located(tmp_path / "from-logs")
    assert near_truth(report) and report["fit"]["p_value"] > 0.001
    direct = located(tmp_path / "located")
    assert (
        math.dist(
            (report["estimate"]["x"], report["estimate"]["y"]), (direct["estimate"]["x"], direct["estimate"]["y"])
        )
        < direct["ellipse95"]["semi_major"]
    )


@pytest.mark.slow
def test_sitl_fly_command_against_simulated_vehicles(tmp_path):
    """The page's `foxhunt fly` command (its ports made free ones), against the test suite's simulated
    MAVLink vehicles in place of ArduPilot SITL, for a 6 s mission."""
    import _mavsim as ms
    from foxhunt.scenario import parse_scenario

    ports = [ms.free_udp_port() for _ in range(3)]
    text = page(
        "sitl.md",
        [
            ("duration = 300.0", "duration = 6.0"),
            (
                "udpin:0.0.0.0:14551 udpin:0.0.0.0:14552 --toa udp:0.0.0.0:14600",
                "udpin:0.0.0.0:{} udpin:0.0.0.0:{} --toa udp:0.0.0.0:{}".format(*ports),
            ),
        ],
    )
    files, _ = blocks(text)
    sc = parse_scenario(files["geo.toml"])
    origin = sc.geodetic_origin()
    assert origin is not None
    vehicles = [
        ms.SimVehicle(port, i + 1, origin, u.position, u.heading, u.speed, u.max_turn_rate, u.altitude, hold=True)
        for i, (port, u) in enumerate(zip(ports, sc.uav))
    ]
    feeder = ms.ToaFeeder(ports[2], vehicles, sc.emitter.position, sc.emitter.altitude, sc.measurement.sigma_toa, sc.dt)
    for thread in (*vehicles, feeder):
        thread.start()
    try:
        run_page(text, tmp_path, timeout=120)
    finally:
        feeder.stop()
        for vehicle in vehicles:
            vehicle.stop()
    decisions = [json.loads(line) for line in (tmp_path / "flight1" / "decisions.jsonl").read_text().splitlines()]
    assert [d["k"] for d in decisions] == list(range(7))
    assert all(v.commands for v in vehicles)  # every UAV was sent its targets
    assert any(d["measured"] for d in decisions)


@pytest.mark.slow
def test_dask_sweep(tmp_path):
    """The page's local sweep, then its scheduler, worker and sweep commands on this machine."""
    with socket.socket() as s:  # a free TCP port for the scheduler
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    text = page(
        "dask-sweep.md",
        [
            ("runs = 1000", "runs = 2"),
            ("duration = 120.0", "duration = 5.0"),
            ("tcp://HOST:8786", f"tcp://127.0.0.1:{port}"),
            ("dask scheduler  ", f"dask scheduler --host 127.0.0.1 --port {port} --no-dashboard & "),
            ("--nworkers 8 --nthreads 1 ", "--nworkers 1 --nthreads 1 --no-dashboard & "),
        ],
    )
    run_page(text, tmp_path)
    local = (tmp_path / "local" / "sweep.csv").read_bytes()
    assert len(local.decode().splitlines()) == 1 + 8  # 2 x 2 x 2 cells
    assert (tmp_path / "study" / "sweep.csv").read_bytes() == local  # "the same bytes"
