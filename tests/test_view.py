"""The map: `foxhunt view DIR` and `foxhunt fly --map P`, in headless Chromium.

The records (outputs.map_records) are checked against the files they come from; the server
against its whitelist (anything else 404); the page in a real browser (tests/_browser.py) by what
it drew: the drawn points are mapped back to metres through #map's data-cx, data-cy, data-scale
and compared with the records (the UAVs where trajectory.csv has them, the ellipse's points at
Mahalanobis distance^2 5.991, the hyperbolas' points on r_1 - r_j = z_j). The live test flies
`fly --map` against the simulated vehicles of tests/_mavsim.py and reads one page, never
reloaded, as the steps come, then its "flight ended" banner.
"""

from __future__ import annotations

import csv
import fnmatch
import http.client
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
from decimal import Decimal
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from _browser import Browser
from _flight import ORIGIN_TOML, SimulatedFlight, invoke, scenario_text, write_log
from foxhunt.apps import map_server
from foxhunt.outputs import map_records

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PAGE_FILES = ("index.html", "map.js", "map.css")
CHI2_95 = 5.991


def run_scenario(duration: float = 60.0) -> str:
    """The default scenario, shorter, with its commented no-fly circle and area switched on, so
    that every layer of the map has something to draw."""
    text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    for old, new in (
        ("duration = 300.0", f"duration = {duration}"),
        ("# no_fly = ", "no_fly = "),
        ("# area = ", "area = "),
    ):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return text


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("run")
    (tmp / "s.toml").write_text(run_scenario(), encoding="utf-8")
    code, _, err = invoke(["run", str(tmp / "s.toml"), "--out", str(tmp / "out"), "--no-progress"])
    assert code == 0, err
    return tmp / "out"


@pytest.fixture(scope="module")
def browser():
    with Browser() as b:
        yield b


@pytest.fixture(scope="module")
def run_server(run_dir):
    s = map_server.MapServer(run_dir).start()
    yield s
    s.close()


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# -- what the page drew, back in metres ------------------------------------------------------
DRAWN = """(() => {
  const m = document.getElementById('map').dataset;
  const q = (s) => [...document.querySelectorAll(s)];
  const pts = (e) => (e.getAttribute('points') || '').trim().split(/\\s+/).filter(Boolean).map((p) => p.split(',').map(Number));
  const path = (e) => (e.getAttribute('d').match(/-?[0-9.]+ -?[0-9.]+/g) || []).map((p) => p.split(' ').map(Number));
  return {
    view: {cx: +m.cx, cy: +m.cy, s: +m.scale, w: +m.width, h: +m.height},
    step: document.body.dataset.step, steps: +document.body.dataset.steps, ended: document.body.dataset.ended || '',
    banner: document.getElementById('banner').textContent, loaded: performance.timeOrigin,
    info: document.getElementById('estimate-info').textContent,
    tracks: q('#tracks polyline.track').map((e) => ({uav: +e.dataset.uav, count: +e.dataset.count})),
    uavs: q('#uavs circle.uav').map((e) => ({uav: +e.dataset.uav, x: +e.dataset.x, y: +e.dataset.y, sx: +e.getAttribute('cx'), sy: +e.getAttribute('cy')})),
    targets: q('#targets rect.target').map((e) => ({uav: +e.dataset.uav, x: +e.dataset.x, y: +e.dataset.y})),
    ellipse: q('#ellipse95').map(pts)[0] || null,
    axes: q('#ellipse95').map((e) => [+e.dataset.semiMajor, +e.dataset.semiMinor])[0] || null,
    estimate: q('#estimate').map((e) => [+e.dataset.x, +e.dataset.y])[0] || null,
    truth: q('#truth').map((e) => [+e.dataset.x, +e.dataset.y])[0] || null,
    hyperbolas: q('#hyperbolas path.hyperbola').map((e) => ({uav: +e.dataset.uav, ref: +e.dataset.ref, z: +e.dataset.z, points: path(e)})),
    hyperbolas_k: document.getElementById('hyperbolas').dataset.k,
    nofly: q('#nofly circle.nofly').map((e) => ({x: +e.dataset.x, y: +e.dataset.y, r: +e.dataset.r, sr: +e.getAttribute('r')})),
    area: q('#area rect.area').length,
    standoff: q('#standoff').map((e) => +e.getAttribute('r'))[0] || null,
    grid: +(document.getElementById('grid').dataset.count || 0),
    scalebar: {metres: +document.getElementById('scalebar').dataset.metres, pixels: +document.getElementById('scalebar').dataset.pixels},
    north: q('#north path').length,
    events: q('#events li.event').map((e) => e.textContent),
    configs: q('#config option').map((e) => e.value),
  };
})()"""


def to_world(view: dict, p) -> np.ndarray:
    """Screen points (..., 2) [px] -> metres east/north, by the page's own projection."""
    p = np.asarray(p, dtype=float)
    x = view["cx"] + (p[..., 0] - view["w"] / 2) / view["s"]
    y = view["cy"] - (p[..., 1] - view["h"] / 2) / view["s"]
    return np.stack([x, y], axis=-1)


def show(b: Browser, url: str) -> dict:
    b.open(url)
    b.wait_for("document.body && document.body.dataset.ready === '1'")
    return b.evaluate(DRAWN)


def check_ellipse(d: dict, est, cov) -> None:
    """The drawn 95 % ellipse: its semi-axes sqrt(5.991 eigenvalue) of cov, and where it is big
    enough on the screen to tell, every drawn point at Mahalanobis distance^2 5.991 of est."""
    lam = np.linalg.eigvalsh(np.asarray(cov))
    assert d["axes"] == pytest.approx(np.sqrt(CHI2_95 * lam[::-1]), rel=1e-9)
    pts = to_world(d["view"], d["ellipse"]) - np.asarray(est)
    d2 = np.einsum("ni,ij,nj->n", pts, np.linalg.inv(np.asarray(cov)), pts)
    minor_px = math.sqrt(lam[0]) * d["view"]["s"]
    if minor_px > 20:  # the points are rounded to 0.1 px: d^2 moves by about 2 * 0.1 / minor_px of itself
        assert np.all(np.abs(d2 / CHI2_95 - 1) < 0.25 / minor_px + 1e-3), d2


def check_hyperbola(view: dict, points, ref, pos, z, emitter_up: float) -> None:
    """Every drawn point p on |p - ref| - |p - uav| = z (3-D), within what a 4 px marching-squares
    cell and 0.1 px rounding allow (|grad| <= 2 m per m)."""
    p = to_world(view, points)
    assert len(p) > 20, "no hyperbola drawn"
    r1 = np.sqrt((p[:, 0] - ref[0]) ** 2 + (p[:, 1] - ref[1]) ** 2 + (emitter_up - ref[2]) ** 2)
    rj = np.sqrt((p[:, 0] - pos[0]) ** 2 + (p[:, 1] - pos[1]) ** 2 + (emitter_up - pos[2]) ** 2)
    cell = 4 / view["s"]
    assert np.max(np.abs(r1 - rj - z)) < 0.5 * cell, np.max(np.abs(r1 - rj - z))


# -- records ---------------------------------------------------------------------------------
def test_run_records_are_trajectory_csv_in_metres(run_dir):
    rec = map_records.read_folder(run_dir)
    table = rows(run_dir / "trajectory.csv")
    assert rec["kind"] == "run" and len(rec["steps"]) == len(table) == 61
    assert rec["no_fly"] == [{"center": [3000.0, 4000.0], "radius": 800.0}]
    assert rec["area"] == [[-5000.0, -5000.0], [20000.0, 20000.0]]
    for step, row in zip(rec["steps"], table):
        assert step["uavs"][1] == [float(row["uav2_x"]), float(row["uav2_y"])]
        assert step["est"] == [float(row["est_x"]), float(row["est_y"])]
        assert step["cov"][0][1] == float(row["cov_xy"])
        if row["z2"]:
            assert step["tdoa"]["others"][0]["z"] == float(row["z2"])
            assert step["tdoa"]["ref"] == [float(row["uav1_x"]), float(row["uav1_y"]), float(row["uav1_z"])]
        else:
            assert step["tdoa"] is None  # row 0: the start, nothing measured


def test_montecarlo_run_0_is_the_run_of_run_index_0(browser, tmp_path):
    (tmp_path / "s.toml").write_text(run_scenario(30.0), encoding="utf-8")
    code, _, err = invoke(
        ["montecarlo", str(tmp_path / "s.toml"), "--runs", "3", "--planner", "gradient", "straight"]
        + ["--out", str(tmp_path / "mc"), "--no-progress"]
    )
    assert code == 0, err
    code, _, err = invoke(
        ["run", str(tmp_path / "s.toml"), "--planner", "straight", "--out", str(tmp_path / "r"), "--no-progress"]
    )
    assert code == 0, err
    rec = map_records.read_folder(tmp_path / "mc", "straight")
    assert rec["kind"] == "montecarlo" and rec["configs"] == ["gradient-D", "straight"]
    assert rec["config"] == "straight"
    table = rows(tmp_path / "r" / "trajectory.csv")
    assert [s["est"] for s in rec["steps"]] == [[float(r["est_x"]), float(r["est_y"])] for r in table]
    assert map_records.read_folder(tmp_path / "mc")["config"] == "gradient-D"  # the first by default
    # the page: a menu of the configurations, ?config= chooses, the menu switches without a reload
    s = map_server.MapServer(tmp_path / "mc").start()
    try:
        d = show(browser, f"{s.url}?config=straight")
        assert d["configs"] == ["gradient-D", "straight"] and d["estimate"] == rec["steps"][-1]["est"]
        browser.evaluate(
            "(() => { const s = document.getElementById('config'); s.value = 'gradient-D';"
            " s.dispatchEvent(new Event('change')); })()"
        )
        gradient = map_records.read_folder(tmp_path / "mc", "gradient-D")["steps"][-1]["est"]
        browser.wait_for(f"document.getElementById('estimate').dataset.x === '{gradient[0]!r}'")
        assert browser.evaluate(DRAWN)["configs"] == ["gradient-D", "straight"]  # not made twice
    finally:
        s.close()


@pytest.fixture(scope="module")
def locate_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("locate")
    sim = SimulatedFlight(tmp, scenario_text(30.0))
    write_log(tmp / "flight.csv", sim.log_rows())
    code, _, err = invoke(
        ["locate", str(tmp / "flight.csv"), "--scenario", str(sim.scenario), "--out", str(tmp / "loc"), "--no-progress"]
    )
    assert code == 0, err
    return tmp / "loc"


def test_locate_records_are_one_step_per_emission_and_the_final_estimate(locate_dir):
    rec = map_records.read_folder(locate_dir)
    info = json.loads((locate_dir / "locate.json").read_text(encoding="utf-8"))
    assert rec["kind"] == "locate" and len(rec["steps"]) == info["emissions"] == 30
    assert rec["final"]["est"] == [info["estimate"]["x"], info["estimate"]["y"]]
    # The TDOA of each emission: r_1 - r_2 at the fixes is z, within the TOA noise (10 ns = 3 m)
    # and the fixes' conversion there and back (lat/lon to metres).
    truth = np.array([6000.0, 8000.0, 0.0])
    for s in rec["steps"]:
        ref, o = np.array(s["tdoa"]["ref"]), s["tdoa"]["others"][0]
        assert abs(np.linalg.norm(truth - ref) - np.linalg.norm(truth - np.array(o["pos"])) - o["z"]) < 30.0


def test_a_folder_no_command_wrote_is_one_line_exit_2(tmp_path):
    (tmp_path / "notes.txt").write_text("hello\n", encoding="utf-8")
    for folder in (tmp_path, tmp_path / "missing"):
        code, out, err = invoke(["view", str(folder), "--port", "0"])
        assert code == 2 and out == ""
        assert err.count("\n") == 1 and "Traceback" not in err and str(folder) in err, err


def test_a_port_in_use_is_one_line_exit_2(run_dir):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, _, err = invoke(["view", str(run_dir), "--port", str(port)])
    assert code == 2 and f"port {port}" in err and "in use" in err and err.count("\n") == 1, err


def test_help_says_what_is_served_and_where():
    code, out, _ = invoke(["view", "--help"])
    assert code == 0
    for words in ("127.0.0.1", "--port", "--tiles", "404", "offline", "montecarlo"):
        assert words in out


def test_the_page_ships_in_the_package():
    """Where the tests run on an installed foxhunt (.ci/run: pip install .), its files came from
    the wheel; and pyproject's package-data globs name each of them."""
    folder = resources.files("foxhunt.apps").joinpath("map_page")
    for name in PAGE_FILES:
        assert folder.joinpath(name).read_bytes() == (SRC / "foxhunt/apps/map_page" / name).read_bytes()
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["package-data"]
    for name in PAGE_FILES:
        assert any(fnmatch.fnmatch(f"apps/map_page/{name}", g) for g in globs["foxhunt"]), name
    # nothing fetched from the net: no URL in the page but the SVG namespace
    text = "".join(folder.joinpath(n).read_text(encoding="utf-8") for n in PAGE_FILES)
    assert set(re.findall(r"https?://[^\s\"')]+", text)) == {"http://www.w3.org/2000/svg"}


# -- the server ------------------------------------------------------------------------------
def raw_get(url: str, path: str, method: str = "GET") -> tuple[int, bytes]:
    host, port = url.split("//")[1].rstrip("/").rsplit(":", 1)
    c = http.client.HTTPConnection(host, int(port), timeout=30)
    try:
        c.putrequest(method, path, skip_host=False, skip_accept_encoding=True)
        c.endheaders()
        r = c.getresponse()
        return r.status, r.read()
    finally:
        c.close()


def test_the_server_binds_localhost_and_serves_only_the_page_and_records(run_server, run_dir):
    assert run_server.url.startswith("http://127.0.0.1:")
    for path in ("/", "/index.html", "/map.js", "/map.css", "/records.json", "/status.json", "/?step=3"):
        assert raw_get(run_server.url, path)[0] == 200, path
    records = json.loads(raw_get(run_server.url, "/records.json")[1])
    assert len(records["steps"]) == 61 and records["live"] is False
    secret = run_dir.parent / "secret.txt"
    secret.write_text("not for the page\n", encoding="utf-8")
    for path in (
        "/trajectory.csv",
        "/summary.json",
        "/../secret.txt",
        "/%2e%2e/secret.txt",
        "/%2E%2E%2Fsecret.txt",
        "/..%2fsecret.txt",
        "//etc/passwd",
        "/etc/passwd",
        str(secret),
        "http://127.0.0.1/etc/passwd",
        "/map.js/../records.json",
        "/records.json?file=../secret.txt",
        "/status.json?x=1",
        "/favicon.ico",
    ):
        code, body = raw_get(run_server.url, path)
        assert code == 404 and b"not for the page" not in body, path
    for method in ("POST", "PUT", "DELETE"):
        assert raw_get(run_server.url, "/records.json", method)[0] == 404


def test_view_stops_cleanly_on_sigterm(run_dir):
    proc = subprocess.Popen(
        [sys.executable, "-m", "foxhunt", "view", str(run_dir), "--port", "0"],
        env=dict(os.environ, PYTHONPATH=str(SRC)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        url = re.search(r"http://127\.0\.0\.1:\d+/", line)
        assert url, line
        assert raw_get(url.group(0), "/status.json")[0] == 200
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "Traceback" not in err and out == "", err


# -- the page, in the browser ----------------------------------------------------------------
def test_the_page_of_a_run_draws_the_records(browser, run_server, run_dir):
    rec = map_records.read_folder(run_dir)
    k = 40
    d = show(browser, f"{run_server.url}?step={k}")
    step = rec["steps"][k]
    assert d["step"] == str(k) and d["steps"] == 61
    assert sorted(t["uav"] for t in d["tracks"]) == [1, 2] and all(t["count"] == k + 1 for t in d["tracks"])
    for u in d["uavs"]:
        assert [u["x"], u["y"]] == step["uavs"][u["uav"] - 1]
        assert np.allclose(to_world(d["view"], [u["sx"], u["sy"]]), step["uavs"][u["uav"] - 1], atol=1 / d["view"]["s"])
    assert d["estimate"] == step["est"] and d["truth"] == [6000.0, 8000.0]
    check_ellipse(d, step["est"], step["cov"])
    assert d["hyperbolas_k"] == str(k) and len(d["hyperbolas"]) == 1
    h, o = d["hyperbolas"][0], step["tdoa"]["others"][0]
    assert (h["ref"], h["uav"], h["z"]) == (1, 2, o["z"])
    check_hyperbola(d["view"], h["points"], step["tdoa"]["ref"], o["pos"], o["z"], 0.0)
    assert d["nofly"] == [{"x": 3000.0, "y": 4000.0, "r": 800.0, "sr": pytest.approx(800.0 * d["view"]["s"])}]
    assert d["area"] == 1 and d["north"] == 1 and d["grid"] >= 4
    assert d["standoff"] == pytest.approx(1000.0 * d["view"]["s"])
    assert d["scalebar"]["pixels"] == pytest.approx(d["scalebar"]["metres"] * d["view"]["s"])
    # another step: the slider's position is what is drawn
    d5 = show(browser, f"{run_server.url}?step=5")
    assert d5["step"] == "5" and all(t["count"] == 6 for t in d5["tracks"])
    assert d5["hyperbolas"][0]["z"] == rec["steps"][5]["tdoa"]["others"][0]["z"]
    # step 1: the ellipse is hundreds of pixels wide, every point of it is checked
    # step 1, zoomed in with the mouse wheel on the estimate until the ellipse is hundreds of
    # pixels wide: every point of it is checked, and the point under the pointer stays put
    d1 = show(browser, f"{run_server.url}?step=1")
    est = np.asarray(rec["steps"][1]["est"])
    v = d1["view"]
    left, top = browser.evaluate(
        "[document.getElementById('map').getBoundingClientRect()].map((r) => [r.left, r.top])[0]"
    )
    # the wheel events carry whole-pixel positions in the window: the pointer is on one
    client = (
        round(left + v["w"] / 2 + (est[0] - v["cx"]) * v["s"]),
        round(top + v["h"] / 2 - (est[1] - v["cy"]) * v["s"]),
    )
    at = (client[0] - left, client[1] - top)
    for _ in range(2):
        wheel = {"type": "mouseWheel", "x": client[0], "y": client[1], "deltaX": 0, "deltaY": -1000}
        browser.send("Input.dispatchMouseEvent", wheel)
    browser.wait_for(f"+document.getElementById('map').dataset.scale > {v['s'] * 10}")
    d1 = browser.evaluate(DRAWN)
    assert np.allclose(to_world(d1["view"], at), to_world(v, at), atol=1 / d1["view"]["s"])
    assert math.sqrt(np.linalg.eigvalsh(rec["steps"][1]["cov"])[0]) * d1["view"]["s"] > 20
    check_ellipse(d1, est, rec["steps"][1]["cov"])


def test_the_page_of_a_locate_folder_shows_the_estimate_and_the_last_emission(browser, locate_dir):
    rec = map_records.read_folder(locate_dir)
    with_server = map_server.MapServer(locate_dir).start()
    try:
        d = show(browser, with_server.url)
    finally:
        with_server.close()
    last = rec["steps"][-1]
    assert d["steps"] == 30 and d["estimate"] == rec["final"]["est"]
    info = json.loads((locate_dir / "locate.json").read_text(encoding="utf-8"))["estimate"]
    assert f"{info['lat']:.7f} N, {info['lon']:.7f} E" in d["info"]
    check_ellipse(d, rec["final"]["est"], rec["final"]["cov"])
    o = last["tdoa"]["others"][0]
    check_hyperbola(d["view"], d["hyperbolas"][0]["points"], last["tdoa"]["ref"], o["pos"], o["z"], 0.0)


def test_tiles_replace_the_grid_when_asked(browser, run_dir):
    """--tiles: <image> tiles from the template, no grid; nothing is fetched (a dead port)."""
    s = map_server.MapServer(run_dir, tiles="http://127.0.0.1:9/{z}/{x}/{y}.png").start()
    try:
        d = show(browser, s.url)
        hrefs = browser.evaluate("[...document.querySelectorAll('#tiles image')].map((e) => e.getAttribute('href'))")
    finally:
        s.close()
    # the run's scenario has no [origin]: no tiles can be placed, and the grid stays
    assert hrefs == [] and d["grid"] > 0


def test_tiles_are_placed_around_the_origin(browser, tmp_path):
    (tmp_path / "s.toml").write_text(run_scenario(10.0) + ORIGIN_TOML, encoding="utf-8")
    code, _, err = invoke(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 0, err
    s = map_server.MapServer(tmp_path / "out", tiles="http://127.0.0.1:9/{z}/{x}/{y}.png").start()
    try:
        d = show(browser, s.url)
        hrefs = browser.evaluate("[...document.querySelectorAll('#tiles image')].map((e) => e.getAttribute('href'))")
    finally:
        s.close()
    assert d["grid"] == 0 and 0 < len(hrefs) <= 100
    match = re.fullmatch(r"http://127\.0\.0\.1:9/(\d+)/\d+/\d+\.png", hrefs[0])
    assert match is not None, hrefs[0]
    n = 2 ** int(match.group(1))
    # the origin (47 N, 8 E) is inside the tiles drawn: its Web Mercator tile is among them
    lat = math.radians(47.0)
    col, row = int((8.0 + 180) / 360 * n), int((1 - math.asinh(math.tan(lat)) / math.pi) / 2 * n)
    assert f"http://127.0.0.1:9/{match.group(1)}/{col}/{row}.png" in hrefs


# -- fly --map, live -------------------------------------------------------------------------
def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def check_growing(flight: Path, folder: Path, whole: dict) -> None:
    """A flight read as it grows (map_records.FlightRecords, what the server keeps) gives the
    records of the whole: its files written in two parts, each cut inside a line."""
    folder.mkdir()
    (folder / "scenario.json").write_bytes((flight / "scenario.json").read_bytes())
    data = {name: (flight / name).read_bytes() for name in ("decisions.jsonl", "log.csv")}
    cut = {"decisions.jsonl": len(data["decisions.jsonl"]) // 2}
    # log.csv as fly leaves it when it has written that much of decisions.jsonl: the rows of every
    # emission used so far (fly writes them before the step's line), and part of the next
    first = data["decisions.jsonl"][: cut["decisions.jsonl"]].splitlines()[:-1]
    used = [Decimal(r["emission"]["gps_time"]) for r in map(json.loads, first) if r.get("emission")]
    lines = data["log.csv"].splitlines(keepends=True)
    upto = 1 + sum(1 for line in lines[1:] if Decimal(line.split(b",")[0].decode()) <= max(used))
    cut["log.csv"] = sum(map(len, lines[:upto])) + len(lines[upto]) // 2
    for name, b in data.items():
        (folder / name).write_bytes(b[: cut[name]])
    follower = map_records.FlightRecords(folder)
    half = follower.read()
    assert 0 < len(half["steps"]) < len(whole["steps"])
    assert half["steps"] == whole["steps"][: len(half["steps"])]
    for name, b in data.items():
        with open(folder / name, "ab") as out:
            out.write(b[cut[name] :])
    assert follower.read()["steps"] == whole["steps"]


def wait_for_port(port: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        assert proc.poll() is None and time.monotonic() < deadline, "fly never served its map"
        time.sleep(0.05)


@pytest.mark.slow
def test_fly_map_follows_the_flight_live_and_says_when_it_ended(browser, tmp_path):
    pytest.importorskip("pymavlink")
    import test_fly

    port = free_tcp_port()
    f = test_fly.Flight(tmp_path, dt=0.2, duration=8.0, args=("--map", str(port)))
    try:
        url = f"http://127.0.0.1:{port}/"
        wait_for_port(port, f.proc)  # the map is served before the vehicles answer
        first = show(browser, url)
        browser.wait_for("+(document.body.dataset.steps || 0) >= 3")
        a = browser.evaluate(DRAWN)
        browser.wait_for(f"+(document.body.dataset.steps || 0) >= {a['steps'] + 3}")
        b = browser.evaluate(DRAWN)
        assert b["loaded"] == first["loaded"]  # the same page: it advanced without a reload
        assert int(b["step"]) > int(a["step"]) and "live" in b["banner"]
        assert b["uavs"] and b["estimate"] is not None and b["ellipse"] is not None
        code, _, err = f.wait()
        assert code == 0, err
        ended = browser.wait_for("document.body.dataset.ended === '1' && document.getElementById('banner').textContent")
        assert "flight ended" in ended
    finally:
        f.stop()
    decisions = f.decisions()
    # fly waited for the open page to have the last records before it exited (up to 5 s)
    assert browser.evaluate("+document.body.dataset.steps") == len(decisions)
    # The page of the replayed flight (foxhunt view of fly's folder) draws every step's records.
    rec = map_records.read_folder(f.out)
    assert len(rec["steps"]) == len(decisions)
    s = map_server.MapServer(f.out).start()
    try:
        d = show(browser, s.url)
    finally:
        s.close()
    assert d["steps"] == len(decisions) and d["step"] == str(decisions[-1]["k"])
    last_sent = {}
    for dec in decisions:
        for sent in dec.get("sent", []):
            last_sent[sent["id"]] = [sent["x"], sent["y"]]
    assert {t["uav"]: [t["x"], t["y"]] for t in d["targets"]} == last_sent and last_sent
    est = decisions[-1]["estimate"]
    assert d["estimate"] == [est["x"], est["y"]]
    assert f"{est['lat']:.7f} N, {est['lon']:.7f} E" in d["info"]  # as fly's status line prints it
    check_ellipse(d, [est["x"], est["y"]], decisions[-1]["covariance"])
    measured = [s for s in rec["steps"] if s["tdoa"]]
    assert measured and d["hyperbolas_k"] == str(measured[-1]["k"])
    check_growing(f.out, tmp_path / "growing", rec)
    t = measured[-1]["tdoa"]
    check_hyperbola(d["view"], d["hyperbolas"][0]["points"], t["ref"], t["others"][0]["pos"], t["others"][0]["z"], 0.0)


@pytest.mark.slow
def test_fly_map_stops_on_sigterm_and_the_page_says_it_was_interrupted(browser, tmp_path):
    pytest.importorskip("pymavlink")
    import test_fly

    port = free_tcp_port()
    f = test_fly.Flight(tmp_path, dt=0.2, duration=test_fly.LONG, args=("--map", str(port)))
    try:
        wait_for_port(port, f.proc)
        show(browser, f"http://127.0.0.1:{port}/")
        code, _, err = f.until("3 measured steps", test_fly.measured(3))
    finally:
        f.stop()
    test_fly.interrupted(code, err)
    ended = browser.wait_for("document.body.dataset.ended === '1' && document.getElementById('banner').textContent")
    assert "flight ended" in ended and "interrupted" in ended, ended


def test_a_fly_folder_needs_its_scenario_and_bad_lines_are_skipped(tmp_path):
    import _mavsim as ms

    text = ms.scenario_text()
    (tmp_path / "s.toml").write_text(text, encoding="utf-8")
    lines = [
        "not json",
        json.dumps({"k": "x", "uavs": [{"id": "one"}]}),  # no step's record: ids are numbers
        json.dumps({"k": 0, "t": 0.0, "estimate": {"x": 10.0, "y": 20.0}, "covariance": [[4.0, 0.0], [0.0, 9.0]]}),
    ]
    (tmp_path / "decisions.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    code, _, err = invoke(["view", str(tmp_path), "--port", "0"])
    assert code == 2 and "scenario.json" in err and "--scenario" in err and err.count("\n") == 1, err
    rec = map_records.read_folder(tmp_path, scenario=str(tmp_path / "s.toml"))
    assert rec["skipped_lines"] == 2 and [s["est"] for s in rec["steps"]] == [[10.0, 20.0]]
