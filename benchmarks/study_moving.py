"""A moving emitter on the default scenario: the estimators and the one-step planners against the
posterior Cramér-Rao bound.

The built-in default scenario with [emitter] motion = "constant_velocity", velocity [10, 0] m/s,
acceleration_std 0.1 m/s^2 and [prior] velocity_std 10 m/s (the prior's mean velocity [0, 0]: the
filter must learn the 10 m/s). Runs 0..M-1 on common random numbers; per row: the final RMSE and
bound (the position part of the posterior Cramér-Rao bound along each run's true path), RMSE / bound,
the final ANEES and the share of the steps from k = 30 whose ANEES lies inside its 95 % interval
(the targets: RMSE / bound <= 1.15 and a share >= 0.9, for the default estimator gsf with gradient-D).

    python benchmarks/study_moving.py [--runs 1000] [--estimator-runs 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from foxhunt import scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import metrics, simulate

MOVING = {"motion": "constant_velocity", "velocity": [10.0, 0.0], "acceleration_std": 0.1}


def row(label: str, est: str, planner: str, crit: str, runs: int) -> str:
    sc = scenario.load_scenario("default").with_overrides(
        emitter=MOVING, prior={"velocity_std": 10.0}, estimator={"method": est}
    )
    pr = problem_from_scenario(sc)
    t0 = time.perf_counter()
    res = simulate(pr, planner, crit, range(runs), keep_trajectories=False)
    wall = time.perf_counter() - t0
    tab = res.sums.table(pr.dt)
    lo, hi = metrics.anees_interval(runs)
    a = tab["anees"][30:]
    share = float(np.mean((a >= lo) & (a <= hi)))
    rmse, bound = tab["rmse"][-1], tab["bound"][-1]
    t50 = metrics.first_time_below(tab["rmse"], tab["t"], 50.0)
    return (
        f"| {label} | {est} | {runs} | {rmse:.2f} | {bound:.2f} | {rmse / bound:.3f} | {tab['anees'][-1]:.2f} "
        f"| {share:.3f} | [{lo:.2f}, {hi:.2f}] | {'-' if t50 is None else f'{t50:.0f}'} | {wall:.1f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--estimator-runs", type=int, default=200)
    a = ap.parse_args()
    print(
        "| config | estimator | runs | final RMSE [m] | final bound [m] | RMSE / bound | final ANEES "
        "| ANEES in its interval (k >= 30) | interval | first t RMSE < 50 m [s] | wall [s] |"
    )
    print("|:---|:---|---:|---:|---:|---:|---:|---:|:---|---:|---:|")
    print(row("gradient-D", "gsf", "gradient", "D", a.runs), flush=True)
    for planner, crit in (("gradient", "A"), ("gradient", "E"), ("search", "D"), ("toward", "D"), ("straight", "D")):
        label = f"{planner}-{crit}" if planner in ("gradient", "search") else planner
        print(row(label, "gsf", planner, crit, a.estimator_runs), flush=True)
    for est in ("ekf", "iekf", "ukf", "pf"):
        print(row("gradient-D", est, "gradient", "D", a.estimator_runs), flush=True)


if __name__ == "__main__":
    main()
