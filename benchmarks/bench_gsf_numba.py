"""Closed-loop throughput of the default estimator (gsf) compiled: run-steps per second of
`sim.simulate` at M runs on the default scenario (gradient/D, K = 300, no trajectories kept),
side by side in one process on the same runs:

    gsf numpy      the reference path (backend "numpy")
    gsf numba      foxhunt.sim.fastgsf (backend "numba")
    ekf numba      foxhunt.sim.fastloop, the EKF's compiled loop, for reference

The three are timed in turn, `--repeats` rounds (the machine may be shared: each round measures
all three under about the same load), and the medians printed with the load average before and
after. The numba kernels are compiled (or loaded from numba's cache) before timing, and the
metric sums of both gsf paths are compared (largest relative difference printed).

    python benchmarks/bench_gsf_numba.py [--runs 10000] [--repeats 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import simulate

PLANNER, CRITERION = "gradient", "D"
SUMS = ("sq_error", "bound_tr", "nees", "sqrt_trace_p")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2, help="numba threads (the machine's cores by default: 2)")
    args = ap.parse_args()
    import numba

    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    gsf = problem_from_scenario(load_scenario("default"))
    ekf = problem_from_scenario(load_scenario("default").with_overrides(estimator={"method": "ekf"}))
    assert gsf.estimation.method == "gsf"
    runs = np.arange(args.runs)
    cases = {
        "gsf numpy": (gsf, "numpy"),
        "gsf numba": (gsf, "numba"),
        "ekf numba": (ekf, "numba"),
    }
    for pr, backend in cases.values():  # compile (or load the cache), both kernel variants
        if backend == "numba":
            simulate(pr, PLANNER, CRITERION, runs[:2], keep_trajectories=False, backend=backend)
            simulate(pr, PLANNER, CRITERION, runs[:300], keep_trajectories=False, backend=backend)
    print(f"M = {args.runs}, K = {gsf.steps}, {numba.get_num_threads()} numba threads; load before: {os.getloadavg()}")
    rates: dict[str, list[float]] = {name: [] for name in cases}
    sums = {}
    for _ in range(args.repeats):
        for name, (pr, backend) in cases.items():
            t0 = time.perf_counter()
            res = simulate(pr, PLANNER, CRITERION, runs, keep_trajectories=False, backend=backend)
            rates[name].append(args.runs * pr.steps / (time.perf_counter() - t0))
            sums[name] = res.sums
    print(f"load after: {os.getloadavg()}")
    for name, r in rates.items():
        print(
            f"{name:10s} {statistics.median(r) / 1e6:6.2f} M run-steps/s  (rounds: {' '.join(f'{x / 1e6:.2f}' for x in r)})"
        )
    a, b = sums["gsf numba"], sums["gsf numpy"]
    rel = max(float(np.max(np.abs(getattr(a, s) - getattr(b, s)) / np.abs(getattr(b, s)))) for s in SUMS)
    print(f"gsf numba vs numpy metric sums: largest relative difference {rel:.1e}")


if __name__ == "__main__":
    main()
