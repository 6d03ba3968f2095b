"""Closed-loop cost of the default estimator (gsf) against the EKF at M = 10 000 (the target:
at most 3x per run-step), measured as `docs/estimators.md` section 5 measures it
(`study_estimators.loop_costs`: `sim.montecarlo`, gradient/D, default scenario, chunks sized for
memory, no trajectories kept, numpy; gsf and ekf alternately, the ratio taken per pair because the
machine is shared).

    python benchmarks/bench_gsf_cost.py [--runs 10000] [--repeats 5]

About 20 s per pair at M = 10 000.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from study_estimators import COST_RUNS, COST_TARGET, DEFAULT, loop_costs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=COST_RUNS)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    costs = loop_costs(args.runs, args.repeats)
    ratios = [g / e for g, e in zip(costs[DEFAULT], costs["ekf"])]
    for g, e, r in zip(costs[DEFAULT], costs["ekf"], ratios):
        print(f"{DEFAULT} {g:.2f}  ekf {e:.2f} us/run-step  ratio {r:.2f}")
    med = statistics.median(ratios)
    print(
        f"M = {args.runs}: median ratio {med:.2f} (target <= {COST_TARGET:g}: {'met' if med <= COST_TARGET else 'not met'})"
    )


if __name__ == "__main__":
    main()
