"""`foxhunt fly`'s closed loop against `foxhunt run`, in calm air, wind and command latency.

Flies the test suite's small scenario (tests/_mavsim.py: dt 0.2 s, 12 s, two UAVs) with
`foxhunt fly` against simulated MAVLink vehicles on the loopback interface (tests/test_fly.py's
Flight), REPEATS times per condition, and prints the mean final error and sqrt(trace P) of
each next to `foxhunt run`'s on the same scenario (docs/reference/flight-data.md, the table of live guidance). About 15 s per flight.

    python benchmarks/study_fly.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import _mavsim as ms
from foxhunt.scenario import parse_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import simulate
from test_fly import Flight

DURATION = 12.0
WIND, LATENCY = (6.0, -4.0), 0.3
CONDITIONS = [
    ("calm air", {}, []),
    ("wind", {"wind": WIND}, []),
    ("command latency", {"latency": LATENCY}, []),
    ("wind and latency", {"wind": WIND, "latency": LATENCY}, []),
    ("wind and latency, --heading track", {"wind": WIND, "latency": LATENCY}, ["--heading", "track"]),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    sc = parse_scenario(ms.scenario_text(2, 0.2, DURATION))
    problem = problem_from_scenario(sc)
    tr = simulate(problem, sc.planner.method, sc.planner.criterion, [0]).trajectories
    print("| flight | final error [m] | final sqrt(trace P) [m] |\n|:---|---:|---:|")
    print(
        f"| `foxhunt run` | {float(np.hypot(*(tr.est[0][-1] - problem.world.truth))):.1f} | "
        f"{float(np.sqrt(np.trace(tr.cov[0][-1]))):.1f} |"
    )
    for name, kw, extra in CONDITIONS:
        errors, spreads = [], []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                kws = {"hold": True, **kw}
                f = Flight(Path(tmp), duration=DURATION, vehicle_kw={0: kws, 1: kws}, args=extra)
                code, _, err = f.wait()
                if code != 0:
                    raise SystemExit(f"{name}: fly failed: {err}")
                cov = f.decisions()[-1]["covariance"]
                errors.append(f.final_error())
                spreads.append(math.sqrt(cov[0][0] + cov[1][1]))
        print(f"| fly, {name} | {np.mean(errors):.1f} | {np.mean(spreads):.1f} |", flush=True)


if __name__ == "__main__":
    main()
