"""Estimator study (issue 5): RMSE / bound, ANEES and cost of every estimator on the default
scenario with gradient/D, and the outlier case with and without the chi-square gate.

Writes docs/estimators.md and its figures (docs/estimators_*.png) and prints the tables.

    python benchmarks/study_estimators.py [--runs 1000] [--out docs]

About 15 minutes for 1000 runs on a shared 2-core machine (the particle filter takes most of it).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from foxhunt import estimators
from foxhunt.outputs import files, plots
from foxhunt.scenario import load_scenario
from foxhunt.sim import Problem, metrics, simulate

ESTIMATORS = ["ekf", "iekf", "ukf", "pf"]
RATIO_TARGET, FROM_STEP = 1.2, 100  # RMSE within 1.2x the bound from step 100 on
OUTLIER_FRACTION, OUTLIER_METRES, GATE = 0.05, 300.0, 0.999
OUTLIER_TARGET = 1.5  # gated final RMSE within 1.5x the clean one


def problem_for(method: str, **measurement) -> Problem:
    sc = load_scenario("default")
    over = {"estimator": {"method": method}}
    if measurement:
        over["measurement"] = measurement
    return Problem.from_scenario(sc.with_overrides(**over))


def with_gate(pr: Problem, gate: float | None) -> Problem:
    from dataclasses import replace

    return replace(pr, gate=gate)


def estimator_cost(pr: Problem, tr, runs: int, repeats: int) -> float:
    """Estimator-only cost [us per run-step]: init + predict + update replayed on recorded
    positions and measurements of `runs` runs (median of `repeats`)."""
    est, params = estimators.get_estimator(pr.estimation.method), pr.estimation.params
    idx = np.arange(runs)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        st = est.init(pr.estimation.prior_mean, pr.estimation.prior_cov, idx, pr.seed, params)
        for k in range(1, pr.steps + 1):
            st = est.predict(st, pr.estimation.process_noise, params)
            st, _ = est.update(st, tr.z[:runs, k], tr.positions[:runs, k], pr.world.model, params)
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times) / (runs * pr.steps)


def targets(tab, interval):
    ratio = tab["rmse"] / tab["bound"]
    late = slice(FROM_STEP, None)
    anees = tab["anees"][late]
    inside = (anees >= interval[0]) & (anees <= interval[1])
    return {
        "max_ratio_late": float(ratio[late].max()),
        "mean_ratio_late": float(ratio[late].mean()),
        "anees_min_late": float(anees.min()),
        "anees_max_late": float(anees.max()),
        "anees_mean_late": float(anees.mean()),
        "anees_inside_late": float(inside.mean()),
        "final_rmse": float(tab["rmse"][-1]),
        "final_bound": float(tab["bound"][-1]),
        "final_anees": float(tab["anees"][-1]),
        "max_ratio_first60": float(ratio[1:61].max()),
        "max_anees_first60": float(tab["anees"][1:61].max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs")
    ap.add_argument("--cost-runs", type=int, default=200, help="runs replayed for the estimator-only cost")
    ap.add_argument("--outlier-estimators", nargs="+", default=["ekf", "ukf", "pf"])
    args = ap.parse_args()
    t_start = time.perf_counter()
    runs, out = args.runs, args.out
    interval = metrics.anees_interval(runs)
    idx = np.arange(runs)

    clean, rows = {}, []
    for name in ESTIMATORS:
        pr = problem_for(name)
        res = simulate(pr, "gradient", "D", idx, keep_trajectories=True)
        tab = res.sums.table(pr.dt)
        clean[name] = tab
        row = {"estimator": name, **targets(tab, interval)}
        row["loop_us"] = 1e6 * res.run_seconds / (runs * pr.steps)
        cost_runs = min(args.cost_runs, runs)
        row["estimator_us"] = estimator_cost(pr, res.trajectories, cost_runs, 1 if name == "pf" else 3)
        rows.append(row)
        print(f"{name}: max RMSE/bound k>={FROM_STEP} {row['max_ratio_late']:.3f}, ANEES k>={FROM_STEP} "
              f"[{row['anees_min_late']:.3f}, {row['anees_max_late']:.3f}] ({100 * row['anees_inside_late']:.0f} % "
              f"of steps inside {interval[0]:.3f}..{interval[1]:.3f}), loop {row['loop_us']:.1f} us/run-step, "
              f"estimator {row['estimator_us']:.1f} us/run-step", flush=True)

    delay = OUTLIER_METRES / load_scenario("default").propagation_speed
    outl = {}
    for name in args.outlier_estimators:
        base = problem_for(name, outlier_fraction=OUTLIER_FRACTION, outlier_delay=delay)
        for gate in (None, GATE):
            res = simulate(with_gate(base, gate), "gradient", "D", idx, keep_trajectories=False)
            tab = res.sums.table(base.dt)
            outl[(name, gate)] = (tab, int(res.sums.rejected.sum()), res.sums.restarted)
            print(f"{name} outliers gate={gate}: final RMSE {tab['rmse'][-1]:.2f} m (clean "
                  f"{clean[name]['rmse'][-1]:.2f} m), rejected {outl[(name, gate)][1]} run-steps", flush=True)

    t = np.arange(len(clean["ekf"]["k"])) * 1.0
    out.mkdir(parents=True, exist_ok=True)
    plots.save_figure(plots.ratio_anees_figure(
        t, {"ekf": clean["ekf"]["rmse"] / clean["ekf"]["bound"]}, {"ekf": clean["ekf"]["anees"]}, interval,
        f"EKF, default scenario, gradient/D, {runs} runs", RATIO_TARGET), out / "estimators_ekf.png")
    plots.save_figure(plots.ratio_anees_figure(
        t, {n: clean[n]["rmse"] / clean[n]["bound"] for n in ESTIMATORS}, {n: clean[n]["anees"] for n in ESTIMATORS},
        interval, f"every estimator, default scenario, gradient/D, {runs} runs", RATIO_TARGET), out / "estimators_all.png")
    rmse_out = {}
    for name in args.outlier_estimators:
        rmse_out[f"{name} clean"] = clean[name]["rmse"]
        rmse_out[f"{name} outliers, no gate"] = outl[(name, None)][0]["rmse"]
        rmse_out[f"{name} outliers, gate {GATE}"] = outl[(name, GATE)][0]["rmse"]
    plots.save_figure(plots.rmse_figure(
        t, rmse_out, f"{OUTLIER_FRACTION:.0%} of TOAs {OUTLIER_METRES:g} m late, {runs} runs"), out / "estimators_outliers.png")

    elapsed = time.perf_counter() - t_start
    write_doc(out / "estimators.md", rows, clean, outl, interval, runs, elapsed, args.outlier_estimators)
    print(f"-> {out / 'estimators.md'} ({elapsed:.0f} s)")


def _ok(flag: bool) -> str:
    return "yes" if flag else "**no**"


def write_doc(path, rows, clean, outl, interval, runs, elapsed, outlier_names) -> None:
    lo, hi = interval
    lines = [
        "# Estimators: how close to the bound, how trustworthy the covariance",
        "",
        f"Written by `python benchmarks/study_estimators.py --runs {runs}` ({elapsed / 60:.1f} min on "
        f"{platform.machine()}, Python {platform.python_version()}, one process; the machine was shared, so "
        "the costs are indicative). Default scenario (truth and prior mean fixed, only the noise varies), "
        f"planner `gradient`, criterion D, {runs} Monte Carlo runs on common random numbers; every estimator "
        "with its default settings (see [The scenario file](../README.md#the-scenario-file) in the README). "
        "The planner steers on each estimator's own covariance, so the trajectories, and with them the bound, "
        "differ a little between estimators.",
        "",
        "## 1. The EKF, measured first",
        "",
        "![EKF: RMSE / bound and ANEES](estimators_ekf.png)",
        "",
    ]
    e = next(r for r in rows if r["estimator"] == "ekf")
    lines += [
        f"Over the first 60 steps the EKF's RMSE is up to {e['max_ratio_first60']:.1f} times the bound and its "
        f"ANEES up to {e['max_anees_first60']:.0f} (1 is consistent); from step {FROM_STEP} on the RMSE is still "
        f"up to {e['max_ratio_late']:.2f} times the bound (mean {e['mean_ratio_late']:.2f}) and the ANEES "
        f"{e['anees_min_late']:.2f}..{e['anees_max_late']:.2f}, against a 95 % interval of {lo:.3f}..{hi:.3f} "
        f"for {runs} runs. The linearization at a wrong estimate in the first steps, from a 3 km prior against "
        "a range-difference band a few metres wide, is baked into the covariance and never undone.",
        "",
        "## 2. Every estimator",
        "",
        "![RMSE / bound and ANEES of every estimator](estimators_all.png)",
        "",
        f"| estimator | max RMSE/bound, k >= {FROM_STEP} | mean RMSE/bound, k >= {FROM_STEP} | ANEES k >= {FROM_STEP} "
        f"(min..max, mean) | steps with ANEES in [{lo:.3f}, {hi:.3f}] | final RMSE [m] | final bound [m] | "
        "closed loop [µs/run-step] | estimator alone [µs/run-step] |",
        "|:---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['estimator']} | {r['max_ratio_late']:.3f} | {r['mean_ratio_late']:.3f} | {r['anees_min_late']:.3f}.."
            f"{r['anees_max_late']:.3f}, {r['anees_mean_late']:.3f} | {100 * r['anees_inside_late']:.0f} % | "
            f"{r['final_rmse']:.2f} | {r['final_bound']:.2f} | {r['loop_us']:.1f} | {r['estimator_us']:.1f} |"
        )
    lines += [
        "",
        "The closed-loop cost is the whole step (planning, steering, measuring, the estimator, the metrics) per "
        "run-step; the estimator alone is its init, predict and update replayed on the recorded positions "
        "and measurements of the first runs (median of 3 repeats; 1 for the particle filter).",
        "",
        "## 3. Outliers and the gate",
        "",
        f"{OUTLIER_FRACTION:.0%} of the TOAs arrive {OUTLIER_METRES:g} m (= {OUTLIER_METRES / 299792458.0:.4g} s) "
        f"late (`outlier_fraction = {OUTLIER_FRACTION}`, `outlier_delay = {OUTLIER_METRES / 299792458.0:.6g}`); the gate "
        f"is `gate = {GATE}` (reject when the NIS exceeds the chi-square {GATE} quantile).",
        "",
        "![RMSE with outliers, with and without the gate](estimators_outliers.png)",
        "",
        "| estimator | clean final RMSE [m] | clean final bound [m] | outliers, no gate [m] | outliers, gated [m] | "
        f"gated / clean | rejected run-steps (of {runs * (len(clean['ekf']['k']) - 1)}) | restarts |",
        "|:---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in outlier_names:
        c = clean[name]["rmse"][-1]
        ng, g = outl[(name, None)], outl[(name, GATE)]
        lines.append(f"| {name} | {c:.2f} | {clean[name]['bound'][-1]:.2f} | {ng[0]['rmse'][-1]:.2f} | "
                     f"{g[0]['rmse'][-1]:.2f} | {g[0]['rmse'][-1] / c:.2f} | {g[1]} | {g[2]} |")
    lines += [
        "",
        "With one TOA of the two late, the range difference is off by 300 m, about 70 standard deviations; "
        f"with {OUTLIER_FRACTION:.0%} late TOAs that is {2 * OUTLIER_FRACTION * (1 - OUTLIER_FRACTION):.1%} of "
        "the run-steps. Without the gate a single such measurement in the first steps, when the prior is "
        "wide, drives every estimator to a wrong place. The gate cannot tell an outlier from a good measurement "
        "then either, so a filter can take one in and afterwards reject every good measurement; `gate_patience` "
        "(default 5) restarts such a run from the prior (the restarts column), and the spikes in the figure are "
        "runs restarting late. A clean RMSE far above its bound means some clean runs diverged; the gate's "
        "restarts can then make the gated case better than the clean one.",
    ]
    best = min(rows, key=lambda r: r["max_ratio_late"])
    ratio_ok = [r for r in rows if r["max_ratio_late"] <= RATIO_TARGET]
    lines += [
        "",
        "## 4. Targets",
        "",
        "| target | estimator | measured | met |",
        "|:---|:---|:---|:---|",
    ]
    for r in rows:
        lines.append(f"| RMSE <= {RATIO_TARGET} x bound for every k >= {FROM_STEP} | {r['estimator']} | max "
                     f"{r['max_ratio_late']:.3f} | {_ok(r['max_ratio_late'] <= RATIO_TARGET)} |")
    for r in rows:
        lines.append(f"| ANEES inside [{lo:.3f}, {hi:.3f}] for k >= {FROM_STEP} | {r['estimator']} | "
                     f"{r['anees_min_late']:.3f}..{r['anees_max_late']:.3f}; {100 * r['anees_inside_late']:.0f} % of "
                     f"steps inside; mean {r['anees_mean_late']:.3f} | "
                     f"{_ok(r['anees_inside_late'] == 1.0)} (every step); {_ok(lo <= r['anees_mean_late'] <= hi)} (mean) |")
    for name in outlier_names:
        g = outl[(name, GATE)][0]["rmse"][-1] / clean[name]["rmse"][-1]
        lines.append(f"| gated final RMSE <= {OUTLIER_TARGET} x clean | {name} | {g:.2f} | {_ok(g <= OUTLIER_TARGET)} |")
    lines += [
        "",
        f"Best RMSE/bound from step {FROM_STEP}: `{best['estimator']}` ({best['max_ratio_late']:.3f}). "
        f"Estimators within {RATIO_TARGET} x the bound: {', '.join(r['estimator'] for r in ratio_ok) or 'none'}. "
        f"For a consistent filter about 5 % of the steps fall outside the per-step 95 % interval by chance, and "
        "neighbouring steps are strongly correlated, so \"every step inside\" is a harsher test than the interval "
        "is made for; both readings are given.",
        "",
    ]
    files.atomic_write(path, lambda f: f.write("\n".join(lines)))


if __name__ == "__main__":
    main()
