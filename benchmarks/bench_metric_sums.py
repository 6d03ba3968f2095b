"""What the exact metric sums cost: MetricSums.add (exact, chunk-independent) against plain
float sums of the same per-run values, per step, for several batch sizes.

    python benchmarks/bench_metric_sums.py

Prints the median over repetitions (the machine is shared: compare the two columns of
one line, measured side by side).
"""

from __future__ import annotations

import time

import numpy as np

from foxhunt.linalg import trace
from foxhunt.sim import metrics

STEPS, REPEATS = 100, 7


def main() -> None:
    rng = np.random.default_rng(0)
    print(f"{'runs':>6} {'exact [us/step]':>16} {'plain [us/step]':>16} {'extra [ns/run-step]':>20}")
    for m in (100, 1000, 10_000):
        est, truth = 1e3 * rng.standard_normal((m, 2)), np.zeros((m, 2))
        a = rng.standard_normal((m, 2, 2))
        cov = a @ np.swapaxes(a, -1, -2) + np.eye(2)
        info = np.linalg.inv(cov)
        exact, plain = [], []
        for _ in range(REPEATS):
            sums = metrics.MetricSums.zeros(STEPS, m)
            t0 = time.perf_counter()
            for k in range(STEPS + 1):
                sums.add(k, est, cov, truth, info)
            t1 = time.perf_counter()
            acc = np.zeros((4, STEPS + 1))
            for k in range(STEPS + 1):
                acc[0, k] += metrics.squared_error(est, truth).sum()
                acc[1, k] += metrics.bound_trace(info).sum()
                acc[2, k] += metrics.nees(est, cov, truth).sum()
                acc[3, k] += np.sqrt(trace(cov)).sum()
            t2 = time.perf_counter()
            exact.append((t1 - t0) / (STEPS + 1))
            plain.append((t2 - t1) / (STEPS + 1))
        e, p = np.median(exact), np.median(plain)
        print(f"{m:>6} {1e6 * e:>16.1f} {1e6 * p:>16.1f} {1e9 * (e - p) / m:>20.1f}")


if __name__ == "__main__":
    main()
