"""Estimator study: RMSE / bound, ANEES and cost of every estimator on the default
scenario with gradient/D, the default (gsf) beside the paper's EKF from wider priors, the share of
confidently wrong runs in 10 000, the closed-loop cost at M = 10 000, and outliers with and without
the chi-square gate.

Writes docs/estimators.md and its figures (docs/estimators_*.png) and prints the tables.

    python benchmarks/study_estimators.py [--runs 1000] [--nees-runs 10000] [--out docs]

About 15 minutes on a shared 2-core machine (the particle filter takes most of it).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from foxhunt import estimators
from foxhunt.outputs import files, plots
from foxhunt.scenario import load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, metrics, montecarlo, simulate

ESTIMATORS = ["gsf", "ekf", "iekf", "ukf", "pf"]
DEFAULT = estimators.DEFAULT_ESTIMATOR
RATIO_TARGET, FROM_STEP, ANEES_SHARE = (
    1.1,
    30,
    0.9,
)  # RMSE within 1.1x the bound, ANEES inside on 90 % of the steps, from step 30
LATE_TARGET, LATE_STEP = 1.5, 100  # every registered estimator within 1.5x the bound from step 100
NEES_QUANTILE, NEES_SHARE = 0.999, 0.003  # at most 0.3 % of runs with final NEES above the chi-square 0.999 quantile
COST_TARGET, COST_RUNS = 3.0, 10_000  # closed loop at most 3x the EKF's per run-step at M = 10 000
PRIORS = (10_000.0, 20_000.0)  # wider priors [m]
OUTLIER_FRACTION, OUTLIER_METRES, GATE = 0.05, 300.0, 0.999
OUTLIER_TARGET = 1.5  # gated final RMSE within 1.5x the clean one


def problem_for(method: str, prior_std: float | None = None, **measurement) -> Problem:
    sc = load_scenario("default")
    over: dict = {"estimator": {"method": method}}
    if measurement:
        over["measurement"] = measurement
    if prior_std is not None:
        over["prior"] = {"mean": sc.prior.mean, "std": prior_std}
    return problem_from_scenario(sc.with_overrides(**over))


def with_gate(pr: Problem, gate: float | None) -> Problem:
    return replace(pr, estimation=replace(pr.estimation, gate=gate))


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
            st = est.predict(st, pr.estimation.transition, pr.dt, params)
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
        "max_ratio_100": float(ratio[LATE_STEP:].max()),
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


def final_nees_share(pr: Problem, runs: int, chunk: int = 2000) -> tuple[float, int, float]:
    """The share of runs whose final NEES (p - p_hat)^T P^-1 (p - p_hat) exceeds the chi-square
    NEES_QUANTILE quantile (2 dof), their count, and the largest final error [m]."""
    from scipy import stats

    q = stats.chi2.ppf(NEES_QUANTILE, 2)
    above, worst = 0, 0.0
    for start in range(0, runs, chunk):
        tr = simulate(
            pr, "gradient", "D", np.arange(start, min(runs, start + chunk)), keep_trajectories=True
        ).trajectories
        e = tr.est[:, -1] - pr.world.truth
        nees = np.einsum("mi,mij,mj->m", e, np.linalg.inv(tr.cov[:, -1]), e)
        above += int(np.sum(nees > q))
        worst = max(worst, float(np.max(np.linalg.norm(e, axis=-1))))
    return above / runs, above, worst


def loop_costs(runs: int, repeats: int = 5) -> dict[str, list[float]]:
    """Closed-loop cost [us per run-step] of the default estimator and the EKF at M = runs as
    `foxhunt montecarlo` runs them (in chunks sized for memory: the EKF's 10 000 at once, gsf's
    components need smaller ones), no trajectories, alternating (the machine is shared: the
    ratio is taken per pair)."""
    out: dict[str, list[float]] = {DEFAULT: [], "ekf": []}
    for _ in range(repeats):
        for name, times in out.items():
            pr = problem_for(name)
            t0 = time.perf_counter()
            montecarlo(pr, [("gradient", "D")], runs)
            times.append(1e6 * (time.perf_counter() - t0) / (runs * pr.steps))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument(
        "--nees-runs", type=int, default=10_000, help="runs for the share of confidently wrong final estimates"
    )
    ap.add_argument("--cost-runs", type=int, default=COST_RUNS, help="M of the closed-loop cost comparison")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs")
    ap.add_argument("--replay-runs", type=int, default=200, help="runs replayed for the estimator-only cost")
    ap.add_argument("--outlier-estimators", nargs="+", default=[DEFAULT, "ekf", "ukf", "pf"])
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
        row["estimator_us"] = estimator_cost(
            pr, res.trajectories, min(args.replay_runs, runs), 1 if name == "pf" else 3
        )
        rows.append(row)
        print(
            f"{name}: max RMSE/bound k>={FROM_STEP} {row['max_ratio_late']:.3f}, ANEES k>={FROM_STEP} "
            f"[{row['anees_min_late']:.3f}, {row['anees_max_late']:.3f}] ({100 * row['anees_inside_late']:.0f} % "
            f"of steps inside {interval[0]:.3f}..{interval[1]:.3f}), loop {row['loop_us']:.1f} us/run-step, "
            f"estimator {row['estimator_us']:.1f} us/run-step",
            flush=True,
        )

    wide = {}
    for std in PRIORS:
        for name in (DEFAULT, "ekf"):
            tab = simulate(problem_for(name, std), "gradient", "D", idx, keep_trajectories=False).sums.table(1.0)
            wide[(name, std)] = (tab, targets(tab, interval))
            r = wide[(name, std)][1]
            print(
                f"prior {std:g} m, {name}: max RMSE/bound k>={FROM_STEP} {r['max_ratio_late']:.3f}, "
                f"ANEES inside {100 * r['anees_inside_late']:.0f} %",
                flush=True,
            )

    nees = {name: final_nees_share(problem_for(name), args.nees_runs) for name in (DEFAULT, "ekf")}
    for name, (share, count, worst) in nees.items():
        print(
            f"{name}: {count} of {args.nees_runs} runs ({100 * share:.2f} %) with final NEES above the chi-square "
            f"{NEES_QUANTILE} quantile; worst final error {worst:.1f} m",
            flush=True,
        )

    costs = loop_costs(args.cost_runs)
    ratios = [g / e for g, e in zip(costs[DEFAULT], costs["ekf"])]
    print(
        f"closed loop at M = {args.cost_runs}: {DEFAULT} {costs[DEFAULT]}, ekf {costs['ekf']} us/run-step; "
        f"ratios {[round(x, 2) for x in ratios]}",
        flush=True,
    )

    delay = OUTLIER_METRES / load_scenario("default").propagation_speed
    outl = {}
    for name in args.outlier_estimators:
        base = problem_for(name, outlier_fraction=OUTLIER_FRACTION, outlier_delay=delay)
        for gate in (None, GATE):
            res = simulate(with_gate(base, gate), "gradient", "D", idx, keep_trajectories=False)
            tab = res.sums.table(base.dt)
            outl[(name, gate)] = (tab, int(res.sums.rejected.sum()), res.sums.restarted)
            print(
                f"{name} outliers gate={gate}: final RMSE {tab['rmse'][-1]:.2f} m (clean "
                f"{clean[name]['rmse'][-1]:.2f} m), rejected {outl[(name, gate)][1]} run-steps",
                flush=True,
            )

    t = np.arange(len(clean["ekf"]["k"])) * 1.0
    out.mkdir(parents=True, exist_ok=True)
    pair = (DEFAULT, "ekf")
    plots.save_figure(
        plots.ratio_anees_figure(
            t,
            {n: clean[n]["rmse"] / clean[n]["bound"] for n in pair},
            {n: clean[n]["anees"] for n in pair},
            interval,
            f"{DEFAULT} (the default) and the paper's EKF, default scenario, gradient/D, {runs} runs",
            RATIO_TARGET,
        ),
        out / "estimators_ekf.png",
    )
    plots.save_figure(
        plots.ratio_anees_figure(
            t,
            {n: clean[n]["rmse"] / clean[n]["bound"] for n in ESTIMATORS},
            {n: clean[n]["anees"] for n in ESTIMATORS},
            interval,
            f"every estimator, default scenario, gradient/D, {runs} runs",
            RATIO_TARGET,
        ),
        out / "estimators_all.png",
    )
    plots.save_figure(
        plots.ratio_anees_figure(
            t,
            {
                f"{n}, prior {s / 1000:g} km": wide[(n, s)][0]["rmse"] / wide[(n, s)][0]["bound"]
                for s in PRIORS
                for n in pair
            },
            {f"{n}, prior {s / 1000:g} km": wide[(n, s)][0]["anees"] for s in PRIORS for n in pair},
            interval,
            f"wider priors, default scenario otherwise, gradient/D, {runs} runs",
            RATIO_TARGET,
        ),
        out / "estimators_wide.png",
    )
    rmse_out = {}
    for name in args.outlier_estimators:
        rmse_out[f"{name} clean"] = clean[name]["rmse"]
        rmse_out[f"{name} outliers, no gate"] = outl[(name, None)][0]["rmse"]
        rmse_out[f"{name} outliers, gate {GATE}"] = outl[(name, GATE)][0]["rmse"]
    plots.save_figure(
        plots.rmse_figure(t, rmse_out, f"{OUTLIER_FRACTION:.0%} of TOAs {OUTLIER_METRES:g} m late, {runs} runs"),
        out / "estimators_outliers.png",
    )

    elapsed = time.perf_counter() - t_start
    write_doc(out / "estimators.md", rows, clean, wide, nees, costs, outl, interval, runs, args, elapsed)
    print(f"-> {out / 'estimators.md'} ({elapsed:.0f} s)")


def _ok(flag: bool) -> str:
    return "yes" if flag else "**no**"


def _row(r: dict) -> str:
    return (
        f"{r['max_ratio_late']:.3f} | {r['mean_ratio_late']:.3f} | {r['max_ratio_100']:.3f} | {r['anees_min_late']:.3f}.."
        f"{r['anees_max_late']:.3f}, {r['anees_mean_late']:.3f} | {100 * r['anees_inside_late']:.0f} % | "
        f"{r['final_rmse']:.2f} | {r['final_bound']:.2f}"
    )


def write_doc(path, rows, clean, wide, nees, costs, outl, interval, runs, args, elapsed) -> None:
    lo, hi = interval
    by = {r["estimator"]: r for r in rows}
    g, e = by[DEFAULT], by["ekf"]
    ratios = [a / b for a, b in zip(costs[DEFAULT], costs["ekf"])]
    cost_ratio = statistics.median(ratios)
    head = (
        f"| estimator | max RMSE/bound, k >= {FROM_STEP} | mean RMSE/bound, k >= {FROM_STEP} | max RMSE/bound, "
        f"k >= {LATE_STEP} | ANEES k >= {FROM_STEP} (min..max, mean) | steps with ANEES in [{lo:.3f}, {hi:.3f}], "
        f"k >= {FROM_STEP} | final RMSE [m] | final bound [m]"
    )
    lines = [
        "# Estimators: how close to the bound, how trustworthy the covariance",
        "",
        f"Written by `python benchmarks/study_estimators.py --runs {runs} --nees-runs {args.nees_runs} --cost-runs "
        f"{args.cost_runs}` ({elapsed / 60:.1f} min on {platform.machine()}, Python {platform.python_version()}, one "
        "process; the machine was shared, so the costs are indicative). Default scenario (truth and prior mean "
        f"fixed, only the noise varies), planner `gradient`, criterion D, {runs} Monte Carlo runs on common random "
        "numbers; every estimator with its default settings (see [the scenario file](reference/scenario.md)). "
        "The planner steers on each estimator's own covariance, so the trajectories, and with them "
        "the bound, differ a little between estimators.",
        "",
        f"## 1. The default, `{DEFAULT}`, beside the paper's EKF",
        "",
        f"![{DEFAULT} and the EKF: RMSE / bound and ANEES](estimators_ekf.png)",
        "",
        f"Over the first 60 steps the EKF's RMSE is up to {e['max_ratio_first60']:.1f} times the bound and its "
        f"ANEES up to {e['max_anees_first60']:.0f} (1 is consistent); from step {FROM_STEP} on it is up to "
        f"{e['max_ratio_late']:.2f} times the bound and its ANEES {e['anees_min_late']:.2f}..{e['anees_max_late']:.2f}, "
        f"against a 95 % interval of {lo:.3f}..{hi:.3f} for {runs} runs: linearized at a wrong estimate in the first "
        "steps, from a 3 km prior against a range-difference band a few metres wide, it bakes the error into its "
        f"covariance. `{DEFAULT}`, the Gaussian-sum filter (`foxhunt.estimators.mixture`), is from step {FROM_STEP} on "
        f"within {g['max_ratio_late']:.3f} times the bound with its ANEES inside the interval on "
        f"{100 * g['anees_inside_late']:.0f} % of the steps.",
        "",
        "### Why a Gaussian sum, chosen by measurement",
        "",
        "From a wide prior the first bands cross in several places (the posterior has several modes) and a band "
        "is curved across the prior, so no single Gaussian can follow it. The candidates measured on this "
        "scenario (same study, earlier runs, 200-1000 runs each): the particle filter attains the bound but costs "
        f"{by['pf']['loop_us']:.0f} µs per run-step in the closed loop (table below); a fixed grid of Gaussians over "
        "the prior fails from a 10 or 20 km prior (components kilometres wide are not linear); one Gaussian split "
        "only along the first band follows the band's tangent, not its curve, and loses the emitter where the band "
        "bends (a UAV flying through the emitter; a 20 km prior in `locate`); collapsing the mixture as soon as "
        "the current measurement is linear across it merged modes along a nearly straight band and ended "
        "5.6 km off with a 400 m ellipse. What is left, and what `gsf` does: a coarse grid of the prior (one "
        "prior standard deviation apart), every component split where the range difference is nonlinear across "
        "it (the three-point Gauss-Hermite measure of the second-order term, in units of R): along the band for "
        "one range difference, along the more nonlinear principal axis for two or more (three UAVs; splitting "
        "along the least-informed axis only left the emitter's component 45 m off after the first update of the "
        "3-UAV round trip of tests/test_ingest.py from a 20 km prior, with a weight of 1e-4), weights from the "
        "innovation likelihoods, pruning below 1e-3 (at M = 10 000 the closed loop cost 5.3 µs per run-step with "
        "1e-5, 2.6 with 1e-4, 1.7 with 1e-3, for the same accuracy here and, since the split along the more "
        "nonlinear axis, in the 3-UAV round trips from priors 3 to 30 km wide; before it, 1e-4 and up dropped the "
        "emitter's weak component there: from a 20 km prior 1e-4 ended 21.5 m off with a 1.7 m ellipse), and a "
        "run collapsed to one Gaussian only when both h "
        "and its Jacobian are linear across the whole mixture. The hunt's cost is in the first 10-20 steps; after "
        "that it is the EKF on a covariance small enough for the EKF, checked for nonlinearity every 5 updates. The "
        "first update, the dearest (about 260 components per run before the prune), is shared by the runs of a "
        "batch: they start from the same grid with the UAVs at the same place, so each component is tested and its "
        "gain computed once for all of them (the same bits as run by run).",
        "",
        "## 2. Every estimator",
        "",
        "![RMSE / bound and ANEES of every estimator](estimators_all.png)",
        "",
        head + " | closed loop [µs/run-step] | estimator alone [µs/run-step] |",
        "|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['estimator']} | {_row(r)} | {r['loop_us']:.1f} | {r['estimator_us']:.1f} |")
    lines += [
        "",
        f"The closed-loop cost here is at M = {runs} with trajectories kept (planning, steering, measuring, the "
        "estimator, the metrics) per run-step; the estimator alone is its init, predict and update replayed on "
        "the recorded positions and measurements of the first runs (median of 3 repeats; 1 for the particle filter).",
        "",
        "## 3. Wider priors",
        "",
        "The prior's standard deviation 10 km and 20 km instead of 3 km (same mean, same truth).",
        "",
        "![wider priors: RMSE / bound and ANEES](estimators_wide.png)",
        "",
        head.replace("| estimator |", "| prior | estimator |") + " |",
        "|:---|:---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for std in PRIORS:
        for name in (DEFAULT, "ekf"):
            lines.append(f"| {std / 1000:g} km | {name} | {_row(wide[(name, std)][1])} |")
    share_g, count_g, worst_g = nees[DEFAULT]
    share_e, count_e, worst_e = nees["ekf"]
    lines += [
        "",
        f"## 4. Confidently wrong: the final NEES in {args.nees_runs} runs",
        "",
        f"A run is confidently wrong at the end when (p - p_hat)^T P^-1 (p - p_hat) exceeds the chi-square "
        f"{NEES_QUANTILE} quantile (2 dof, 13.8): for a consistent filter {100 * (1 - NEES_QUANTILE):.1f} % of the runs.",
        "",
        "| estimator | runs above | share | largest final error [m] |",
        "|:---|---:|---:|---:|",
        f"| {DEFAULT} | {count_g} | {100 * share_g:.2f} % | {worst_g:.1f} |",
        f"| ekf | {count_e} | {100 * share_e:.2f} % | {worst_e:.1f} |",
        "",
        f"## 5. Cost at M = {args.cost_runs}",
        "",
        f"The closed loop (gradient/D, `sim.montecarlo` as `foxhunt montecarlo` runs it: chunks sized for memory, "
        f"no trajectories kept, numpy) of `{DEFAULT}` and of the EKF, run alternately "
        f"{len(ratios)} times [µs per run-step]: `{DEFAULT}` {', '.join(f'{x:.2f}' for x in costs[DEFAULT])}; "
        f"`ekf` {', '.join(f'{x:.2f}' for x in costs['ekf'])}; ratio per pair {', '.join(f'{x:.2f}' for x in ratios)}, "
        f"median {cost_ratio:.2f}. `--backend numba` compiles the EKF's closed loop only: `{DEFAULT}` has no numba "
        "path (with `--backend numba` it runs on numpy).",
        "",
        "## 6. Outliers and the gate",
        "",
        f"{OUTLIER_FRACTION:.0%} of the TOAs arrive {OUTLIER_METRES:g} m (= {OUTLIER_METRES / 299792458.0:.4g} s) "
        f"late (`outlier_fraction = {OUTLIER_FRACTION}`, `outlier_delay = {OUTLIER_METRES / 299792458.0:.6g}`), the "
        f"first emissions included; the gate is `gate = {GATE}` (reject when the NIS exceeds the chi-square {GATE} quantile).",
        "",
        "![RMSE with outliers, with and without the gate](estimators_outliers.png)",
        "",
        "| estimator | clean final RMSE [m] | clean final bound [m] | outliers, no gate [m] | outliers, gated [m] | "
        f"gated / clean | rejected run-steps (of {runs * (len(clean['ekf']['k']) - 1)}) | restarts |",
        "|:---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in args.outlier_estimators:
        c = clean[name]["rmse"][-1]
        ng, gg = outl[(name, None)], outl[(name, GATE)]
        lines.append(
            f"| {name} | {c:.2f} | {clean[name]['bound'][-1]:.2f} | {ng[0]['rmse'][-1]:.2f} | "
            f"{gg[0]['rmse'][-1]:.2f} | {gg[0]['rmse'][-1] / c:.2f} | {gg[1]} | {gg[2]} |"
        )
    lines += [
        "",
        "With one TOA of the two late, the range difference is off by 300 m, about 70 standard deviations. "
        "Without the gate a single such measurement in the first steps drives every estimator to a wrong place. "
        "The gate cannot tell an outlier from a good measurement while the prior is wide, so a filter can take "
        "one in and afterwards reject every good measurement; `gate_patience` (default 5) restarts such a run "
        "from the prior (the restarts column).",
        "",
        "## 7. Targets",
        "",
        "| target | estimator | measured | met |",
        "|:---|:---|:---|:---|",
    ]
    for name, r in [(DEFAULT, g)] + [(f"{DEFAULT}, prior {s / 1000:g} km", wide[(DEFAULT, s)][1]) for s in PRIORS]:
        lines.append(
            f"| RMSE <= {RATIO_TARGET} x bound for every k >= {FROM_STEP} | {name} | max "
            f"{r['max_ratio_late']:.3f} | {_ok(r['max_ratio_late'] <= RATIO_TARGET)} |"
        )
        lines.append(
            f"| ANEES inside [{lo:.3f}, {hi:.3f}] on >= {ANEES_SHARE:.0%} of the steps k >= {FROM_STEP} | {name} | "
            f"{100 * r['anees_inside_late']:.0f} % | {_ok(r['anees_inside_late'] >= ANEES_SHARE)} |"
        )
    lines.append(
        f"| final NEES above the chi-square {NEES_QUANTILE} quantile in <= {100 * NEES_SHARE:.1f} % of "
        f"{args.nees_runs} runs | {DEFAULT} | {100 * share_g:.2f} % | {_ok(share_g <= NEES_SHARE)} |"
    )
    lines.append(
        f"| closed loop <= {COST_TARGET:g} x the EKF's per run-step at M = {args.cost_runs} | {DEFAULT} | "
        f"{cost_ratio:.2f} x | {_ok(cost_ratio <= COST_TARGET)} |"
    )
    for name in args.outlier_estimators:
        gr = outl[(name, GATE)][0]["rmse"][-1] / clean[name]["rmse"][-1]
        lines.append(
            f"| gated final RMSE <= {OUTLIER_TARGET} x clean | {name} | {gr:.2f} | {_ok(gr <= OUTLIER_TARGET)} |"
        )
    for r in rows:
        lines.append(
            f"| RMSE <= {LATE_TARGET} x bound for every k >= {LATE_STEP} | {r['estimator']} | max "
            f"{r['max_ratio_100']:.3f} | {_ok(r['max_ratio_100'] <= LATE_TARGET)} |"
        )
    lines += [
        "",
        'The EKF is the paper\'s, kept bit for bit (`method = "ekf"`), as the reference the others are measured '
        "against; it is the one registered estimator that stays above 1.5x the bound. For a consistent filter "
        "about 5 % of the steps fall outside the per-step 95 % interval by chance, and neighbouring steps are "
        "strongly correlated.",
        "",
    ]
    files.atomic_write(path, lambda f: f.write("\n".join(lines)))


if __name__ == "__main__":
    main()
