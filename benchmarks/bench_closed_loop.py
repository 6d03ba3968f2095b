"""Closed-loop throughput: run-steps per second of foxhunt's batched loop.

One run-step = plan + move + measure + EKF update + metrics for one run.
Prints the median of several repeats for gradient/D on the default scenario.

    python benchmarks/bench_closed_loop.py [--repeats 3] [--runs 1 100 1000 10000]
"""

from __future__ import annotations

import argparse
import statistics
import time

from foxhunt.scenario import load_scenario
from foxhunt.simulation import Problem, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--runs", type=int, nargs="+", default=[1, 100, 1000, 10000])
    ap.add_argument("--planner", default="gradient")
    ap.add_argument("--criterion", default="D")
    args = ap.parse_args()
    problem = Problem.from_scenario(load_scenario("default"))
    print(f"{args.planner}/{args.criterion}, default scenario, K = {problem.steps} steps, "
          f"median of {args.repeats} repeats")
    print(f"{'M':>8} {'seconds':>9} {'run-steps/s':>13} {'plan us/run-step':>17}")
    for m in args.runs:
        secs, plan = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = simulate(problem, args.planner, args.criterion, range(m), keep_trajectories=False)
            secs.append(time.perf_counter() - t0)
            plan.append(res.plan_seconds)
        s = statistics.median(secs)
        print(f"{m:>8} {s:>9.3f} {m * problem.steps / s:>13.0f} {1e6 * statistics.median(plan) / (m * problem.steps):>17.2f}")


if __name__ == "__main__":
    main()
