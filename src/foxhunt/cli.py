"""Command line: foxhunt demo | run | montecarlo (SPEC section 6).

Exit codes: 0 success, 2 bad usage or input (one line on stderr naming the
problem, no traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__, io, metrics, plots
from .criteria import CRITERIA
from .estimators import ESTIMATORS
from .planners import PLANNERS
from .scenario import Scenario, ScenarioError, load_scenario
from .simulation import Problem, configurations, label, montecarlo, simulate, summarize

DEMO_CONFIGS = [("gradient", "D"), ("gradient", "A"), ("gradient", "E"), ("straight", "D"), ("toward", "D"), ("orbit", "D")]
RMSE_THRESHOLD = 50.0  # m, for "first time the RMSE is below"


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _int_at_least(lo: int):
    """argparse type: a whole number >= lo."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {v}")
        return v

    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="foxhunt",
        description="Find a radio emitter with UAVs: TDOA extended Kalman filter and D/A/E-optimal path planning.",
        epilog="SCENARIO is a TOML file (see the README's scenario tour) or a built-in name: default.",
    )
    p.add_argument("--version", action="version", version=f"foxhunt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    planners, crits, ests = sorted(PLANNERS), sorted(CRITERIA), list(ESTIMATORS)

    d = sub.add_parser(
        "demo",
        help="the default scenario with every criterion and the baselines; prints a table, writes plots",
        description="Run the built-in default scenario with the gradient planner for the D, A and E criteria "
        "and the straight, toward and orbit baselines, on common random numbers; print a comparison table "
        "and write metrics, summary and plots into DIR.",
    )
    d.add_argument("--out", type=Path, default=Path("foxhunt-demo"), metavar="DIR", help="output folder (default: %(default)s)")
    d.add_argument("--runs", type=_positive_int, default=200, metavar="M", help="Monte Carlo runs (default: %(default)s)")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")

    r = sub.add_parser(
        "run",
        help="one closed-loop run: trajectory.csv, summary.json, plots",
        description="One closed-loop run of SCENARIO. Writes DIR/trajectory.csv (one row per step; columns "
        "in the README), DIR/summary.json and the plots trajectory.png and error.png.",
    )
    r.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in scenario name")
    r.add_argument("--out", type=Path, default=Path("foxhunt-run"), metavar="DIR", help="output folder (default: %(default)s)")
    r.add_argument("--planner", choices=planners, metavar="PLANNER", help=f"planner, overrides [planner] method ({', '.join(planners)})")
    r.add_argument("--criterion", choices=crits, metavar="CRITERION", help=f"criterion, overrides [planner] criterion ({', '.join(crits)})")
    r.add_argument("--seed", type=_non_negative_int, metavar="S", help="overrides the scenario seed")
    r.add_argument("--estimator", choices=ests, metavar="ESTIMATOR", help=f"estimator, overrides [estimator] method ({', '.join(ests)})")
    r.add_argument("--run-index", type=_non_negative_int, default=0, metavar="m",
                   help="which run's random stream to use; equals run m of `montecarlo` (default: 0)")

    m = sub.add_parser(
        "montecarlo",
        help="many runs of several planners/criteria on common random numbers",
        description="Monte Carlo runs 0..M-1 of SCENARIO for every planner x criterion (planners that ignore "
        "the criterion run once), all on the same random numbers. Writes DIR/<config>/metrics.csv, "
        "DIR/summary.json and the plots rmse_vs_bound.png and trajectories.png; prints a table.",
    )
    m.add_argument("scenario", metavar="SCENARIO", help="TOML file or built-in scenario name")
    m.add_argument("--runs", type=_positive_int, required=True, metavar="M", help="number of runs")
    m.add_argument("--out", type=Path, default=Path("foxhunt-montecarlo"), metavar="DIR", help="output folder (default: %(default)s)")
    m.add_argument("--planner", nargs="+", choices=planners, metavar="PLANNER", help=f"planners (default: the scenario's); {', '.join(planners)}")
    m.add_argument("--criterion", nargs="+", choices=crits, metavar="CRITERION", help=f"criteria (default: the scenario's); {', '.join(crits)}")
    m.add_argument("--seed", type=_non_negative_int, metavar="S", help="overrides the scenario seed")
    m.add_argument("--estimator", choices=ests, metavar="ESTIMATOR", help=f"estimator, overrides [estimator] method ({', '.join(ests)})")
    m.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(rows: list[dict], threshold: float = RMSE_THRESHOLD) -> str:
    """The comparison table (Markdown) of `summarize` rows."""
    key = metrics.first_time_key(threshold)
    head = ["config", "final RMSE [m]", "final bound [m]", "RMSE/bound", "final ANEES",
            f"first t RMSE<{threshold:g} m [s]", "plan [µs/run-step]", "plan [ms/step]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---:" if i else ":---" for i in range(len(head))) + "|"]
    for r in rows:
        cells = [r["label"], _fmt(r["final_rmse"], ".2f"), _fmt(r["final_bound"], ".2f"),
                 _fmt(r["final_rmse"] / r["final_bound"], ".2f"), _fmt(r["final_anees"], ".2f"),
                 _fmt(r[key], ".0f"), _fmt(r["plan_us_per_run_step"], ".1f"), _fmt(r["plan_ms_per_step"], ".2f")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _progress_bar(total: int, enabled: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=None if enabled else True, file=sys.stderr,
                dynamic_ncols=True)


def _with_overrides(sc: Scenario, planner=None, criterion=None, seed=None) -> Scenario:
    upd: dict = {}
    if planner or criterion:
        upd["planner"] = {k: v for k, v in (("method", planner), ("criterion", criterion)) if v}
    if seed is not None:
        upd["seed"] = seed
    return sc.with_overrides(**upd) if upd else sc


def _with_estimator(sc: Scenario, name: str | None) -> Scenario:
    return sc.with_overrides(estimator={"method": name}) if name else sc


def cmd_run(args) -> int:
    sc = _with_overrides(load_scenario(args.scenario), args.planner, args.criterion, args.seed)
    sc = _with_estimator(sc, args.estimator)
    problem = Problem.from_scenario(sc)
    res = simulate(problem, sc.planner.method, sc.planner.criterion, [args.run_index])
    tr = res.trajectories
    out: Path = args.out
    t = problem.times
    rows = io.trajectory_rows(
        t, tr.positions[0], problem.fleet.altitude, tr.headings[0], tr.z[0], tr.est[0], tr.cov[0],
        problem.truth, tr.criterion[0], tr.bound[0], tr.infeasible[0], tr.rejected[0],
        tr.restarted[0],
    )
    io.write_csv(out / "trajectory.csv", io.trajectory_columns(problem.n_uav), rows)
    final_error = float(np.linalg.norm(tr.est[0, -1] - problem.truth))
    summary = {
        "version": __version__,
        "scenario": sc.to_dict(),
        "seed": sc.seed,
        "run_index": args.run_index,
        "planner": sc.planner.method,
        "criterion": sc.planner.criterion,
        "steps": problem.steps,
        "final_error": final_error,
        "final_sqrt_trace_p": float(np.sqrt(np.trace(tr.cov[0, -1]))),
        "final_bound": float(tr.bound[0, -1]),
        "infeasible_steps": int(tr.infeasible[0].sum()),
        "estimator": sc.estimator.method,
        "rejected_steps": int(tr.rejected[0].sum()),
        "restarted_steps": int(tr.restarted[0].sum()),
        "run_time": res.run_seconds,
    }
    title = f"{sc.name}: {label(sc.planner.method, sc.planner.criterion)}, run {args.run_index}"
    fig_tr, fig_err = plots.run_figures(
        t, tr.positions[0], tr.est[0], tr.cov[0], problem.truth, tr.bound[0], problem.constraints, title
    )
    plots.save_figure(fig_tr, out / "trajectory.png")
    plots.save_figure(fig_err, out / "error.png")
    io.write_json(out / "summary.json", summary)
    print(
        f"{title}: final error {final_error:.2f} m, sqrt(trace P) {summary['final_sqrt_trace_p']:.2f} m, "
        f"bound {summary['final_bound']:.2f} m, {summary['infeasible_steps']} infeasible steps -> {out}/"
    )
    return 0


def _montecarlo(sc: Scenario, configs, runs: int, out: Path, progress: bool) -> list[dict]:
    t_start = time.perf_counter()
    problem = Problem.from_scenario(sc)
    bar = _progress_bar(len(configs) * problem.steps, progress, f"{len(configs)} configs x {runs} runs")
    try:
        results = montecarlo(problem, configs, runs, progress=bar.update)
    finally:
        bar.close()
    rows, tables = [], {}
    for res in results:
        row = summarize(res, problem, RMSE_THRESHOLD)
        tables[row["label"]] = tab = res.sums.table(problem.dt)
        io.write_metrics_csv(out / row["label"] / "metrics.csv", tab)
        row["metrics_file"] = f"{row['label']}/metrics.csv"
        rows.append(row)
    t = problem.times
    interval = metrics.anees_interval(runs)
    fig = plots.comparison_figure(
        t, {k: v["rmse"] for k, v in tables.items()}, {k: v["bound"] for k, v in tables.items()},
        {k: v["anees"] for k, v in tables.items()}, interval, f"{sc.name}: {runs} runs",
    )
    plots.save_figure(fig, out / "rmse_vs_bound.png")
    # Run 0 again alone for the trajectory panels: bit-identical to run 0 of the batch.
    panels = {}
    for p, c in configs:
        tr = simulate(problem, p, c, [0]).trajectories
        panels[f"{label(p, c)} (run 0)"] = (tr.positions[0], tr.est[0], tr.cov[0])
    plots.save_figure(plots.trajectories_figure(panels, problem.truth, problem.constraints), out / "trajectories.png")
    io.write_json(out / "summary.json", {
        "version": __version__,
        "scenario": sc.to_dict(),
        "seed": sc.seed,
        "runs": runs,
        "anees_95_interval": list(interval),
        "configs": rows,
        "run_time": time.perf_counter() - t_start,
    })
    print(format_table(rows))
    print(f"{len(rows)} configurations x {runs} runs -> {out}/")
    return rows


def cmd_montecarlo(args) -> int:
    sc = _with_estimator(_with_overrides(load_scenario(args.scenario), seed=args.seed), args.estimator)
    configs = configurations(args.planner or [sc.planner.method], args.criterion or [sc.planner.criterion])
    _montecarlo(sc, configs, args.runs, args.out, not args.no_progress)
    return 0


def cmd_demo(args) -> int:
    _montecarlo(load_scenario("default"), DEMO_CONFIGS, args.runs, args.out, not args.no_progress)
    return 0


COMMANDS = {"demo": cmd_demo, "run": cmd_run, "montecarlo": cmd_montecarlo}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except ScenarioError as exc:
        print(f"foxhunt: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"foxhunt: error: cannot write output: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("foxhunt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
