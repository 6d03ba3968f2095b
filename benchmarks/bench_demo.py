"""`foxhunt demo` end to end, as a user runs it: wall time of the whole command (start-up, the
study, every file), with --jobs 1 and the default (every core) alternating, median of --repeats.

    python benchmarks/bench_demo.py [--repeats 3]

Each run is a fresh `python -m foxhunt demo --no-progress` into a temporary folder; the load
average is printed with each (the machine's other work inflates the wall time).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def once(jobs: str | None) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, "-m", "foxhunt", "demo", "--no-progress", "--out", str(Path(tmp) / "out")]
        argv += ["--jobs", jobs] if jobs else []
        env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
        t0 = time.perf_counter()
        subprocess.run(argv, check=True, capture_output=True, env=env)
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    times: dict[str, list[float]] = {"--jobs 1": [], "default": []}
    for i in range(a.repeats):
        for name, jobs in (("--jobs 1", "1"), ("default", None)):
            t = once(jobs)
            times[name].append(t)
            print(f"repeat {i + 1} {name:9s}: {t:5.1f} s (load average {os.getloadavg()[0]:.2f})", flush=True)
    cores = len(os.sched_getaffinity(0))
    for name, ts in times.items():
        print(f"foxhunt demo {name:9s}: median {statistics.median(ts):5.1f} s over {len(ts)} ({cores} cores)")


if __name__ == "__main__":
    main()
