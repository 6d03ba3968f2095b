"""Shared by the flight-data tests: a simulated `foxhunt run` with an origin, and its TOAs.

The TOAs are regenerated from the documented random streams (docs/explanations/maths.md):
n = sigma_toa * default_rng(SeedSequence(seed, spawn_key=(m,))).standard_normal((K, N)),
TOA_i = r_i / c + n_i relative to the emission time (which cancels), with r_i the slant
range from the scenario's truth to the row's UAV position. Geodetic fixes come from
pyproj (independent of foxhunt's pymap3d conversions).
"""

from __future__ import annotations

import contextlib
import csv
import io as stdio
import math
import sys
from importlib import resources
from pathlib import Path

import numpy as np
from pyproj import Transformer

from foxhunt.apps import cli

C = 299_792_458.0
ORIGIN = (47.0, 8.0, 400.0)
ORIGIN_TOML = "\n[origin]\nlatitude = 47.0\nlongitude = 8.0\naltitude = 400.0\n"
# A third UAV, inserted before [constraints] by the three-UAV tests.
THREE_UAVS = """
[[uav]]
position = [-1500.0, 2500.0]
altitude = 900.0
heading = 10.0
speed = 35.0
max_turn_rate = 5.0
"""


def scenario_text(duration: float = 40.0, extra: str = "") -> str:
    text = resources.files("foxhunt").joinpath("scenarios/default.toml").read_text(encoding="utf-8")
    assert text.count("duration = 300.0") == 1
    return text.replace("duration = 300.0", f"duration = {duration}") + ORIGIN_TOML + extra


def invoke(argv: list[str], stdin: str | None = None) -> tuple[int | str | None, str, str]:
    """cli.main in-process: (exit code, stdout, stderr); stdin text if given."""
    out, err = stdio.StringIO(), stdio.StringIO()
    old = sys.stdin
    sys.stdin = stdio.StringIO(stdin or "")
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code: int | str | None
            try:
                code = cli.main(argv)
            except SystemExit as exc:  # argparse's usage errors
                code = exc.code
    finally:
        sys.stdin = old
    return code, out.getvalue(), err.getvalue()


def enu_transformer() -> Transformer:
    lat0, lon0, h0 = ORIGIN
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0} +lon_0={lon0} +h_0={h0}"
    )


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


class SimulatedFlight:
    """`foxhunt run` of a scenario with an origin, and what a flight would have recorded."""

    log: Path  # locate's log file, where a test writes one (flightlog.COLUMNS)

    def __init__(self, folder: Path, text: str, seed: int = 0, sigma: float = 1e-8, truth=(6000.0, 8000.0), z_e=0.0):
        self.scenario = folder / "flight.toml"
        self.scenario.write_text(text, encoding="utf-8")
        code, _, err = invoke(["run", str(self.scenario), "--out", str(folder / "run")])
        assert code == 0, err
        self.rows = read_rows(folder / "run" / "trajectory.csv")
        self.n = sum(1 for key in self.rows[0] if key.endswith("_heading"))
        self.k = len(self.rows) - 1
        f = lambda r, key: float(r[key])
        self.pos = np.array(
            [
                [[f(r, f"uav{i}_x"), f(r, f"uav{i}_y"), f(r, f"uav{i}_z")] for i in range(1, self.n + 1)]
                for r in self.rows
            ]
        )  # (K+1, N, 3)
        self.heading = np.array([[f(r, f"uav{i}_heading") for i in range(1, self.n + 1)] for r in self.rows])
        self.est = np.array([[f(r, "est_x"), f(r, "est_y")] for r in self.rows])
        self.cov = np.array([[[f(r, "cov_xx"), f(r, "cov_xy")], [f(r, "cov_xy"), f(r, "cov_yy")]] for r in self.rows])
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0,)))
        self.noise = sigma * rng.standard_normal((self.k, self.n))
        self.truth, self.z_e = truth, z_e

    def toa(self, k: int) -> list[float]:
        """TOAs [s] of step k >= 1 at row k's positions, relative to the emission time."""
        out = []
        for i in range(self.n):
            x, y, z = self.pos[k, i]
            r = math.sqrt((self.truth[0] - x) ** 2 + (self.truth[1] - y) ** 2 + (z - self.z_e) ** 2)
            out.append(float(r / C + self.noise[k - 1, i]))
        return out

    def log_rows(self) -> list[list]:
        """(time, uav, lat, lon, alt, toa) rows of steps 1..K, fixes from pyproj."""
        tr = enu_transformer()
        rows = []
        for k in range(1, self.k + 1):
            toa = self.toa(k)
            for i in range(self.n):
                x, y, z = self.pos[k, i]
                lon, lat, alt = tr.transform(x, y, z, direction="INVERSE")
                rows.append([float(self.rows[k]["t"]), i + 1, float(lat), float(lon), float(alt), toa[i]])
        return rows


def write_log(path: Path, rows: list[list], header: str = "time,uav,lat,lon,alt,toa") -> Path:
    lines = [header] + [",".join(c if isinstance(c, str) else repr(c) for c in r) for r in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
