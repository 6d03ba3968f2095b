"""`foxhunt locate` on a long flight log: wall time and peak memory.

Writes a synthetic flight log of --rows rows (--uavs UAVs on circles around an emitter, one
emission every 0.1 s heard by all of them, TOAs = slant range / c plus Gaussian noise of
sigma_toa), then runs `foxhunt locate LOG --sigma-toa S --uavs N` in a fresh Python process
(so its peak RSS is locate's own, from resource.getrusage(RUSAGE_CHILDREN)) and prints its
wall time, CPU time (what wall time is on an idle machine), peak RSS and where it put the emitter; with --stages, also the time and peak RSS of
reading the log alone (flightlog.read_log), in another process.

    python benchmarks/locate_memory.py [--rows 1000000] [--uavs 2] [--keep DIR] [--stages]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from foxhunt import geodesy
from foxhunt.models.tdoa import SPEED_OF_LIGHT

ORIGIN = geodesy.Origin(47.0, 8.0, 400.0)
EMITTER = (1200.0, -800.0)  # m east, north of ORIGIN, at ORIGIN's height
SIGMA_TOA = 1e-8  # s


def write_long_log(path: Path, rows: int, uavs: int = 2, seed: int = 0) -> Path:
    """A flight log of `rows` rows (rows // uavs emissions, 10 Hz) at `path` (module doc)."""
    k = rows // uavs
    t = 0.1 * np.arange(k)
    phase = 2 * np.pi * np.arange(uavs) / uavs
    ang = 0.01 * t[:, None] + phase  # (K, N): 600 m circles, one turn in ~10 min
    x, y = 600.0 * np.cos(ang) + 150.0 * np.arange(uavs), 600.0 * np.sin(ang)
    z = np.full_like(x, 500.0) + 20.0 * np.arange(uavs)
    lat, lon, alt = geodesy.to_geodetic(x, y, z, ORIGIN)
    r = np.sqrt((x - EMITTER[0]) ** 2 + (y - EMITTER[1]) ** 2 + z**2)
    toa = r / SPEED_OF_LIGHT + SIGMA_TOA * np.random.default_rng(seed).standard_normal(r.shape)
    table = np.stack(
        [np.repeat(t, uavs), np.tile(np.arange(1, uavs + 1), k), lat.ravel(), lon.ravel(), alt.ravel(), toa.ravel()],
        axis=-1,
    )
    with open(path, "w", encoding="utf-8") as f:
        f.write("time,uav,lat,lon,alt,toa\n")
        np.savetxt(f, table, fmt=["%.1f", "%d", "%.9f", "%.9f", "%.3f", "%.15e"], delimiter=",")
    return path


def _child(code: list[str]) -> tuple[float, float, float, str]:
    """Run a Python child; -> (wall time [s], its CPU time (user + system) [s], the peak RSS [MiB] of
    the largest child so far, its stdout)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src") + os.pathsep + env.get("PYTHONPATH", "")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, *code], check=False, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"locate_memory: {' '.join(code)} failed ({proc.returncode}): {proc.stderr.strip()}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return wall, cpu, after.ru_maxrss / 1024.0, proc.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--uavs", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="write the log and locate's output here (default: a temporary folder)")
    ap.add_argument("--stages", action="store_true", help="also time reading the log alone")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        log = folder / "long.csv"
        start = time.perf_counter()
        write_long_log(log, args.rows, args.uavs)
        print(
            f"log: {args.rows} rows, {args.rows // args.uavs} emissions, {log.stat().st_size / 2**20:.0f} MiB, "
            f"written in {time.perf_counter() - start:.1f} s"
        )
        if args.stages:  # before locate: RUSAGE_CHILDREN's peak is the largest child's so far
            read = (
                "import sys; from foxhunt.flight import flightlog; "
                "print(len(flightlog.read_log(sys.argv[1], int(sys.argv[2])).emissions))"
            )
            wall, cpu, rss, _ = _child(["-c", read, str(log), str(args.uavs)])
            print(f"read_log alone: {wall:.1f} s wall, {cpu:.1f} s CPU, peak RSS {rss:.0f} MiB")
        wall, cpu, rss, out = _child(
            [
                "-m",
                "foxhunt",
                "locate",
                str(log),
                "--sigma-toa",
                str(SIGMA_TOA),
                "--uavs",
                str(args.uavs),
                "--emitter-altitude",
                str(ORIGIN.altitude),
                "--out",
                str(folder / "locate"),
            ]
        )
        print(f"locate: {wall:.1f} s wall, {cpu:.1f} s CPU, peak RSS {rss:.0f} MiB (largest child so far)")
        print(out.strip().splitlines()[0])


if __name__ == "__main__":
    main()
