"""Measurement-error study (range-dependent noise, UAV position errors, receiver clock offsets and
an unknown emitter height): the final RMSE and bound against each
error's size, with and without the filter (and the planners, which plan with the filter's model)
modelling it, and how the paths change.

Writes docs/realism.md and its figures (docs/realism_*.png) and prints the tables.

    python benchmarks/study_realism.py [--runs 800] [--path-runs 16] [--height-runs 100] [--bias-runs 200] [--out docs]
    python benchmarks/study_realism.py --only-bias [--bias-runs 200] [--method gsf]   # the bias states' table alone

About 12 minutes at the defaults on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import platform
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from foxhunt import __version__
from foxhunt.estimators import get_estimator
from foxhunt.estimators.gnss_bias import with_gnss_bias
from foxhunt.models.noisy_tdoa import as_calibrated
from foxhunt.outputs import files, plots
from foxhunt.scenario import Scenario, load_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import montecarlo, sensor_errors, simulate
from foxhunt.sim.problem import Estimation

REFERENCE_RANGE = 8000.0  # m: about the UAVs' range to the emitter in the first minutes (10 km at the start)
EXPONENTS = [0.0, 1.0, 2.0, 3.0, 4.0]  # path_loss_exponent n
POSITION_STDS = [0.0, 2.0, 5.0, 10.0, 20.0]  # m, white GNSS error per axis
BIAS_STDS = [2.0, 5.0, 10.0]  # m, Gauss-Markov bias per axis (white 0)
BIAS_TAU = 60.0  # s
LOST = 10.0  # a run whose final error exceeds LOST x the cell's final bound is lost
PLANNERS = [("gradient", "D"), ("mission", "D")]  # the paper's and the best one of docs/planners.md
CLOCK_STDS = [0.0, 1.0, 3.0, 10.0, 30.0]  # ns, clock_offset_std
CLOCK_DRIFTS = [1e-11, 1e-10, 1e-9]  # s/sqrt(s), clock_drift_std (with 10 ns of constant offset)
REFERENCE = [1000.0, -2000.0]  # m: the reference emitter, a known site behind the UAVs' start
HEIGHTS = [0.0, 100.0, 300.0, 500.0, 1000.0]  # m: the emitter's true height; the prior's mean is 0
HEIGHT_STD = 300.0  # m: [prior] altitude_std where the height is modelled
BIAS_SEED = 20261222  # the random bias scenarios' draws (not tuned on: drawn once, reported as they came)
BIAS_RANDOM = 6  # random scenarios
BIAS_VARIANTS = ("white", "augmented", "consider")  # how the filter models the bias (bias_states_study)
GAUSSIAN_FILTERS = ("ekf", "ukf")  # the other filters with the bias states (the same code path), measured too
THIRD_UAV = {"position": [1000.0, -1500.0], "altitude": 1000.0, "heading": 90.0, "speed": 40.0, "max_turn_rate": 6.0}
GEOMETRIES = {
    "observable: UAVs at 300 m and 2500 m": (300.0, 2500.0),
    "weakly observable: both UAVs at 1000 m (default)": (1000.0, 1000.0),
}


def scenario(
    exponent: float = 0.0, position_std: float = 0.0, bias_std: float = 0.0, modelled: bool = True
) -> Scenario:
    """The default scenario with the given errors; modelled False: the filter is not told of them."""
    sc = load_scenario("default")
    over: dict = {"estimator": {"model_range_noise": modelled, "model_position_errors": modelled}}
    if exponent:
        over["measurement"] = {"reference_range": REFERENCE_RANGE, "path_loss_exponent": exponent}
    if position_std or bias_std:
        extra = {
            "position_std": position_std,
            "position_bias_std": bias_std,
            "position_bias_tau": BIAS_TAU if bias_std else None,
        }
        over["uav"] = [{**u.model_dump(), **extra} for u in sc.uav]
    return sc.with_overrides(**over)


def bias_scenario(
    bias_std: float, tau: float, position_std: float = 0.0, exponent: float = 0.0, n_uav: int = 2
) -> Scenario:
    """The default scenario with a GNSS bias (bias_std [m], tau [s]) and white error position_std [m] on every
    UAV, range-dependent noise of exponent n (sigma_toa at REFERENCE_RANGE), and a third UAV (THIRD_UAV) when
    n_uav = 3; the filter models the errors (model_position_errors = true)."""
    sc = load_scenario("default")
    extra = {"position_std": position_std, "position_bias_std": bias_std, "position_bias_tau": tau}
    uavs = [u.model_dump() for u in sc.uav] + ([THIRD_UAV] if n_uav == 3 else [])
    over: dict = {"uav": [{**u, **extra} for u in uavs]}
    if exponent:
        over["measurement"] = {"reference_range": REFERENCE_RANGE, "path_loss_exponent": exponent}
    return sc.with_overrides(**over)


def bias_cells() -> dict[str, Scenario]:
    """The bias-estimation study's cells: docs' own (section 3's 10 m cell), a second geometry (bias 5 m,
    tau 120 s, white 2 m, n = 2) and BIAS_RANDOM scenarios drawn with BIAS_SEED (bias std 2..20 m,
    tau 30..300 s log-uniform, white 0 or 1..10 m, 2 or 3 UAVs: the four combinations first, then at random)."""
    cells = {
        "default, bias 10 m, tau 60 s": bias_scenario(10.0, 60.0),
        "bias 5 m, tau 120 s, white 2 m, n = 2": bias_scenario(5.0, 120.0, 2.0, 2.0),
    }
    rng = np.random.default_rng(BIAS_SEED)
    for i in range(BIAS_RANDOM):
        bias, tau = rng.uniform(2.0, 20.0), float(np.exp(rng.uniform(np.log(30.0), np.log(300.0))))
        white_on, three = (i % 2 == 1, i // 2 % 2 == 1) if i < 4 else (bool(rng.integers(2)), bool(rng.integers(2)))
        white = rng.uniform(1.0, 10.0) if white_on else 0.0
        n_uav = 3 if three else 2
        label = f"random {i + 1}: bias {bias:.1f} m, tau {tau:.0f} s, white {white:.1f} m, {n_uav} UAVs"
        cells[label] = bias_scenario(round(bias, 1), round(tau), round(white, 1), n_uav=n_uav)
    return cells


@dataclass(frozen=True)
class _ConsiderEstimation(Estimation):
    """The estimation with the biases as Schmidt-Kalman consider parameters (not updated), for the study."""

    def estimator(self):
        assert self.bias is not None
        b = self.bias
        return with_gnss_bias(get_estimator(self.method), b.bias_std, b.bias_tau, b.std**2, consider=True)


def bias_variant(sc: Scenario, variant: str):
    """The problem of sc with the filter modelling the bias as `variant`: "white" (R + J_s (Sigma_w + Sigma_b)
    J_s^T, independent from step to step: the filter before bias states), "augmented" (the biases as states,
    the default) or "consider" (Schmidt-Kalman)."""
    pr = problem_from_scenario(sc)
    if variant == "white":
        return replace(pr, estimation=replace(pr.estimation, bias=None))
    if variant == "consider":
        e = pr.estimation
        return replace(pr, estimation=_ConsiderEstimation(**{f: getattr(e, f) for f in e.__dataclass_fields__}))
    return pr


def bias_states_study(runs: int, method: str = "gsf", variants: tuple[str, ...] = BIAS_VARIANTS) -> dict:
    """{cell: {variant: (final RMSE, bound, mean sqrt trace P, ANEES)}} over runs 0..runs-1, gradient/D."""
    out: dict = {}
    for label, sc in bias_cells().items():
        sc = sc.with_overrides(estimator={"method": method})
        out[label] = {}
        for variant in variants:
            pr = bias_variant(sc, variant)
            tab = montecarlo(pr, [("gradient", "D")], runs)[0].sums.table(pr.dt)
            row = tuple(float(tab[k][-1]) for k in ("rmse", "bound", "mean_sqrt_trace_p", "anees"))
            out[label][variant] = row
            print(
                f"{method} {label}, {variant}: final RMSE {row[0]:.2f} m, bound {row[1]:.2f} m (x{row[0] / row[1]:.2f}), "
                f"sqrt trace P {row[2]:.2f} m, ANEES {row[3]:.2f}",
                flush=True,
            )
    return out


def clock_scenario(std_ns: float, calibrated: bool, drift: float = 0.0, exponent: float = 0.0) -> Scenario:
    """The default scenario with receiver clock offsets (std_ns [ns], drift [s/sqrt(s)]) and the reference
    emitter at REFERENCE (sigma_toa the emitter's); calibrated False: the filter takes the raw z."""
    over: dict = {
        "measurement": {"clock_offset_std": std_ns * 1e-9, "clock_drift_std": drift},
        "estimator": {"model_clock_offsets": calibrated},
        "reference": {"position": REFERENCE},
    }
    if exponent:
        over["measurement"] |= {"reference_range": REFERENCE_RANGE, "path_loss_exponent": exponent}
    return load_scenario("default").with_overrides(**over)


def differential_bound(res, pr) -> float:
    """sqrt(mean trace J_K^-1) [m] of the calibrated measurement along each run's path
    (sensor_errors.calibrated_information), what a filter of z_cal can reach."""
    tr = res.trajectories
    truth = np.broadcast_to(pr.world.truth, (len(tr.est), 2))
    model = as_calibrated(
        pr.world.model,
        pr.world.reference.position,
        pr.world.reference.model.emitter_altitude,
        pr.world.reference.model.sigma_toa,
    )
    info = sensor_errors.calibrated_information(model, truth, tr.positions[:, 1:], pr.estimation.prior_cov)[:, -1]
    return float(np.sqrt(np.mean(np.trace(np.linalg.inv(info), axis1=-2, axis2=-1))))


def clock_sweep(values: list[float], make, runs: int, label: str) -> dict:
    """For every value, calibrated and not: (RMSE, joint bound, differential bound, median error, lost)."""
    out: dict = {"calibrated": [], "raw": []}
    for v in values:
        for key, rows in out.items():
            sc = make(v, key == "calibrated")
            rmse, bound, res, pr = final(sc, runs)
            err = final_errors(res, pr)
            row = (rmse, bound, differential_bound(res, pr), float(np.median(err)), int(np.sum(~(err <= LOST * bound))))
            rows.append(row)
            print(
                f"{label} = {v:g}, {key}: final RMSE {rmse:.2f} m, joint bound {bound:.2f} m, differential bound "
                f"{row[2]:.2f} m, median {row[3]:.2f} m, {row[4]} lost",
                flush=True,
            )
    return out


def final(sc: Scenario, runs: int, planner: str = "gradient", criterion: str = "D"):
    """Final RMSE and bound [m] over runs 0..runs-1, the result (with trajectories) and the problem."""
    pr = problem_from_scenario(sc)
    res = montecarlo(pr, [(planner, criterion)], runs, keep_trajectories=True)[0]
    tab = res.sums.table(pr.dt)
    return float(tab["rmse"][-1]), float(tab["bound"][-1]), res, pr


def final_errors(res, pr) -> np.ndarray:
    """Each run's final error |p_hat_K - p| (M,) [m]."""
    return np.linalg.norm(res.trajectories.est[:, -1] - pr.world.truth, axis=-1)


def sweep(label: str, values: list[float], make, runs: int) -> dict:
    """Final (RMSE, bound, median error, runs lost, ANEES, mean sqrt trace P) of every value, modelled and not:
    {"modelled": [(rmse, bound, median, lost, anees, sqrt_p)], "ignored": [...]}."""
    out: dict = {"modelled": [], "ignored": []}
    for v in values:
        for key, modelled in (("modelled", True), ("ignored", False)):
            if v == 0 and key == "ignored":  # no error: nothing to model, the same cell
                out[key].append(out["modelled"][-1])
                continue
            rmse, bound, res, pr = final(make(v, modelled), runs)
            err = final_errors(res, pr)
            tab = res.sums.table(pr.dt)
            out[key].append(
                (
                    rmse,
                    bound,
                    float(np.median(err)),
                    int(np.sum(~(err <= LOST * bound))),
                    float(tab["anees"][-1]),
                    float(tab["mean_sqrt_trace_p"][-1]),
                )
            )
            print(
                f"{label} = {v:g}, {key}: final RMSE {rmse:.2f} m, bound {bound:.2f} m, median {out[key][-1][2]:.2f} m, "
                f"{out[key][-1][3]} lost",
                flush=True,
            )
    return out


def height_scenario(truth_height: float, modelled: bool, altitudes: tuple[float, float]) -> Scenario:
    """The default scenario with the emitter at truth_height, the UAVs at `altitudes` and the prior's
    height mean 0 with std HEIGHT_STD (modelled) or 0 (not: the filter takes the height as 0 m)."""
    sc = load_scenario("default")
    uav = [{**u.model_dump(), "altitude": a} for u, a in zip(sc.uav, altitudes)]
    return sc.with_overrides(
        emitter={"altitude": truth_height},
        uav=uav,
        prior={"altitude": 0.0, "altitude_std": HEIGHT_STD if modelled else 0.0},
    )


def height_sweep(runs: int) -> dict:
    """For every geometry, true height and modelled or not: final (RMSE, bound, ANEES, lost, height RMSE,
    mean height std, mean height bound, warning) over runs 0..runs-1 (one batch: simulate keeps the
    height's outcome, SimResult.height)."""
    out: dict = {}
    for geo, alts in GEOMETRIES.items():
        for z in HEIGHTS:
            for modelled in (True, False):
                pr = problem_from_scenario(height_scenario(z, modelled, alts))
                res = simulate(pr, "gradient", "D", np.arange(runs))
                tab = res.sums.table(pr.dt)
                rmse, bound = float(tab["rmse"][-1]), float(tab["bound"][-1])
                err = np.linalg.norm(res.trajectories.est[:, -1] - pr.world.truth, axis=-1)
                row = [rmse, bound, float(tab["anees"][-1]), int(np.sum(~(err <= LOST * bound)))]
                if res.height is not None:
                    h = res.height
                    row += [
                        float(np.sqrt(np.mean((h["mean"] - z) ** 2))),
                        float(np.mean(h["std"])),
                        float(np.mean(h["bound"])),
                        h["warning"],
                    ]
                out[(geo, z, modelled)] = row
                print(
                    f"height {geo}, z_e = {z:g} m, {'modelled' if modelled else 'not modelled'}: "
                    + ", ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in row),
                    flush=True,
                )
    return out


def mean_distance(tr, truth: np.ndarray) -> float:
    """Mean horizontal distance [m] of every UAV to the point truth (2,) (the emitter, or the reference)
    over the mission's steps and runs."""
    return float(np.mean(np.linalg.norm(tr.positions[:, 1:] - truth, axis=-1)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=800, help="Monte Carlo runs per sweep cell")
    ap.add_argument("--path-runs", type=int, default=16, help="runs per planner for the paths")
    ap.add_argument("--height-runs", type=int, default=100, help="runs per cell of the unknown height's sweep")
    ap.add_argument("--only-height", action="store_true", help="run the height's sweep alone and print it (no doc)")
    ap.add_argument("--bias-runs", type=int, default=200, help="runs per cell of the bias states' study")
    ap.add_argument("--only-bias", action="store_true", help="run the bias states' study alone and print it (no doc)")
    ap.add_argument("--method", default="gsf", help="the estimator of --only-bias (gsf, ekf, iekf, ukf)")
    ap.add_argument("--out", default="docs")
    args = ap.parse_args()
    out = Path(args.out)
    t_start = time.perf_counter()
    if args.only_bias:
        bias_states_study(args.bias_runs, args.method)
        print(f"({time.perf_counter() - t_start:.0f} s)")
        return
    t0 = time.perf_counter()
    heights = height_sweep(args.height_runs)
    height_seconds = time.perf_counter() - t0
    if args.only_height:
        print(f"({height_seconds:.0f} s)")
        return

    ranged = sweep("path_loss_exponent", EXPONENTS, lambda n, m: scenario(exponent=n, modelled=m), args.runs)
    placed = sweep("position_std", POSITION_STDS, lambda s, m: scenario(position_std=s, modelled=m), args.runs)
    biased = sweep("position_bias_std", BIAS_STDS, lambda s, m: scenario(bias_std=s, modelled=m), args.runs)
    t0 = time.perf_counter()
    bias_states = bias_states_study(args.bias_runs)
    bias_seconds = time.perf_counter() - t0
    gaussian = {m: bias_states_study(args.bias_runs, m, ("white", "augmented")) for m in GAUSSIAN_FILTERS}
    for m in GAUSSIAN_FILTERS:  # the same filter without any GNSS error: its own consistency from the wide prior
        rmse, bound, res, pr = final(scenario().with_overrides(estimator={"method": m}), args.bias_runs)
        gaussian[m]["no GNSS error"] = (rmse, bound, float(res.sums.table(pr.dt)["anees"][-1]))
    clocked = clock_sweep(CLOCK_STDS, lambda v, cal: clock_scenario(v, cal), args.runs, "clock_offset_std [ns]")
    drifting = clock_sweep(
        CLOCK_DRIFTS, lambda v, cal: clock_scenario(10.0, cal, drift=v), args.runs, "clock_drift_std [s/sqrt(s)]"
    )

    styles = {"modelled": (0, "-"), "not modelled": (3, "--")}
    for name, values, res, xlabel, title in (
        ("range", EXPONENTS, ranged, "path_loss_exponent n", f"sigma_toa (r / {REFERENCE_RANGE:g} m)^(n/2)"),
        ("position", POSITION_STDS, placed, "position_std [m] (white)", "UAV GNSS error, white per step"),
        ("bias", BIAS_STDS, biased, f"position_bias_std [m] (tau {BIAS_TAU:g} s)", "UAV GNSS bias, Gauss-Markov"),
    ):
        series = {
            "modelled": tuple(np.array(res["modelled"]).T[:2]),
            "not modelled": tuple(np.array(res["ignored"]).T[:2]),
        }
        plots.save_figure(
            plots.sweep_figure(
                np.array(values, dtype=float),
                [f"{v:g}" for v in values],
                xlabel,
                series,
                styles,
                f"{title}; gradient/D, {args.runs} runs",
            ),
            out / f"realism_{name}.png",
        )
    cal, raw = np.array(clocked["calibrated"]).T, np.array(clocked["raw"]).T
    nan = np.full(len(CLOCK_STDS), np.nan)
    clock_series = {
        "calibrated (bound: differential)": (cal[0], cal[2]),
        "not calibrated": (raw[0], raw[1]),
        "joint bound [p, offsets]": (nan, cal[1]),
    }
    clock_styles = {
        "calibrated (bound: differential)": (0, "-"),
        "not calibrated": (3, "--"),
        "joint bound [p, offsets]": (2, ":"),
    }
    plots.save_figure(
        plots.sweep_figure(
            np.array(CLOCK_STDS),
            [f"{v:g}" for v in CLOCK_STDS],
            "clock_offset_std [ns]",
            clock_series,
            clock_styles,
            f"receiver clock offsets, reference at {REFERENCE}; gradient/D, {args.runs} runs",
        ),
        out / "realism_clock.png",
    )

    high_low = GEOMETRIES["observable: UAVs at 300 m and 2500 m"]
    unknown = height_scenario(500.0, True, high_low)  # the prior N(0, HEIGHT_STD^2), the truth 500 m
    cases = {
        "n = 0 (today)": scenario(),
        "n = 4": scenario(exponent=4.0),
        "position_std 20 m": scenario(position_std=20.0),
        "position bias 10 m (tau 60 s)": scenario(bias_std=10.0),
        "UAVs at 300 / 2500 m, height 500 m known": unknown.with_overrides(
            prior={"altitude": 500.0, "altitude_std": 0.0}
        ),
        f"UAVs at 300 / 2500 m, height 500 m unknown (prior std {HEIGHT_STD:g} m)": unknown,
    }
    paths: dict = {}
    panels: dict = {}
    for planner, criterion in PLANNERS:
        for case, sc in cases.items():
            rmse, bound, res, pr = final(sc, args.path_runs, planner, criterion)
            tr = res.trajectories
            paths[(planner, case)] = (mean_distance(tr, pr.world.truth), rmse, bound)
            print(
                f"paths {planner}/{criterion}, {case}: mean distance {paths[(planner, case)][0]:.0f} m, "
                f"final RMSE {rmse:.2f} m, bound {bound:.2f} m",
                flush=True,
            )
            if case in ("n = 0 (today)", "n = 4"):
                panels[f"{planner}/{criterion}, {case}"] = (tr.positions[0], tr.est[0], tr.cov[0])
    clock_cases = {
        "no offsets, not calibrated (today)": clock_scenario(0.0, False),
        "10 ns, calibrated": clock_scenario(10.0, True),
        "no offsets, not calibrated, n = 2": clock_scenario(0.0, False, exponent=2.0),
        "10 ns, calibrated, n = 2": clock_scenario(10.0, True, exponent=2.0),
    }
    clock_paths: dict = {}
    for planner, criterion in PLANNERS:
        for case, sc in clock_cases.items():
            rmse, bound, res, pr = final(sc, args.path_runs, planner, criterion)
            tr = res.trajectories
            clock_paths[(planner, case)] = (
                mean_distance(tr, pr.world.truth),
                mean_distance(tr, np.array(REFERENCE)),
                rmse,
                bound,
            )
            print(
                f"clock paths {planner}/{criterion}, {case}: mean distance {clock_paths[(planner, case)][0]:.0f} m "
                f"(to the reference {clock_paths[(planner, case)][1]:.0f} m), final RMSE {rmse:.2f} m",
                flush=True,
            )
    cons = problem_from_scenario(scenario()).world.constraints
    plots.save_figure(
        plots.trajectories_grid_figure(panels, load_scenario("default").emitter.position, cons, cols=2),
        out / "realism_paths.png",
    )

    elapsed = time.perf_counter() - t_start
    write_doc(
        out / "realism.md",
        ranged,
        placed,
        biased,
        paths,
        args,
        elapsed,
        clocked,
        drifting,
        clock_paths,
        heights,
        height_seconds,
        bias_states,
        bias_seconds,
        gaussian,
    )
    print(f"-> {out / 'realism.md'} ({elapsed:.0f} s)")


def _table(values, res, key: str, unit: str, runs: int) -> list[str]:
    lines = [
        (
            f"| {key} {unit} | modelled: RMSE [m] | bound [m] | median error [m] | lost | not modelled: RMSE [m] | "
            f"bound [m] | median error [m] | lost |"
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for v, mod, ign in zip(values, res["modelled"], res["ignored"]):
        (rm, bm, mm, lm), (ri, bi, mi, li) = mod[:4], ign[:4]
        lines.append(
            f"| {v:g} | {rm:.2f} | {bm:.2f} | {mm:.2f} | {lm}/{runs} | {ri:.2f} | {bi:.2f} | {mi:.2f} | {li}/{runs} |"
        )
    return lines


def _bias_table(values, res, runs: int) -> list[str]:
    lines = [
        (
            "| position_bias_std [m] | modelled: RMSE [m] | bound [m] | sqrt trace P [m] | ANEES | median error [m] | "
            "lost | not modelled: RMSE [m] | bound [m] | ANEES | lost |"
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for v, (rm, bm, mm, lm, am, pm), (ri, bi, _, li, ai, _) in zip(values, res["modelled"], res["ignored"]):
        lines.append(
            f"| {v:g} | {rm:.2f} | {bm:.2f} | {pm:.2f} | {am:.2f} | {mm:.2f} | {lm}/{runs} | {ri:.2f} | {bi:.2f} | "
            f"{ai:.3g} | {li}/{runs} |"
        )
    return lines


def _bias_states_table(study: dict) -> list[str]:
    head = " | ".join(f"{v}: RMSE [m] | bound [m] | sqrt trace P [m] | ANEES" for v in BIAS_VARIANTS)
    lines = [f"| cell | {head} |", "|:---" + "|---:" * (4 * len(BIAS_VARIANTS)) + "|"]
    for label, rows in study.items():
        cells = " | ".join(
            f"{r[0]:.2f} | {r[1]:.2f} | {r[2]:.2f} | {r[3]:.2f}" for r in (rows[v] for v in BIAS_VARIANTS)
        )
        lines.append(f"| {label} | {cells} |")
    return lines


def _gaussian_table(gaussian: dict) -> list[str]:
    head = " | ".join(f"{m} {v}: RMSE / bound | ANEES" for m in GAUSSIAN_FILTERS for v in ("white", "augmented"))
    lines = [f"| cell | {head} |", "|:---" + "|---:" * (4 * len(GAUSSIAN_FILTERS)) + "|"]
    for label in (k for k in gaussian[GAUSSIAN_FILTERS[0]] if k != "no GNSS error"):
        rows = [gaussian[m][label][v] for m in GAUSSIAN_FILTERS for v in ("white", "augmented")]
        lines.append(f"| {label} | " + " | ".join(f"x{r[0] / r[1]:.2f} | {r[3]:.3g}" for r in rows) + " |")
    return lines


def _bias_summary(study: dict) -> dict:
    """Per variant: the largest final RMSE / bound and ANEES over the cells; the cells where the bias states'
    RMSE is below the consider filter's; the smallest RMSE / sqrt trace P of the white-noise filter."""
    out = {
        v: (max(r[v][0] / r[v][1] for r in study.values()), max(r[v][3] for r in study.values())) for v in BIAS_VARIANTS
    }
    out["states_better"] = sum(r["augmented"][0] < r["consider"][0] for r in study.values())
    out["white_overconfident"] = min(r["white"][0] / r["white"][2] for r in study.values())
    out["consider_ok"] = sum(
        r["consider"][0] <= 1.2 * r["consider"][1] and r["consider"][3] <= 1.5 for r in study.values()
    )
    out["states_ok"] = sum(
        r["augmented"][0] <= 1.2 * r["augmented"][1] and r["augmented"][3] <= 1.5 for r in study.values()
    )
    return out


def _clock_table(values, res, key: str, unit: str, runs: int) -> list[str]:
    lines = [
        (
            f"| {key} {unit} | calibrated: RMSE [m] | differential bound [m] | joint bound [m] | median error [m] | "
            "lost | not calibrated: RMSE [m] | median error [m] | lost |"
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for v, (rc, bc, dc, mc, lc), (rr, _, _, mr, lr) in zip(values, res["calibrated"], res["raw"]):
        lines.append(
            f"| {v:g} | {rc:.2f} | {dc:.2f} | {bc:.2f} | {mc:.2f} | {lc}/{runs} | {rr:.2f} | {mr:.2f} | {lr}/{runs} |"
        )
    return lines


def _height_table(heights: dict, geo: str) -> list[str]:
    rows = [
        (
            "| true height [m] | RMSE [m] | bound [m] | ANEES | lost | height RMSE [m] | height std [m] | height bound [m] "
            "| not modelled: RMSE [m] | bound, height known [m] | ANEES | lost |"
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for z in HEIGHTS:
        a, b = heights[(geo, z, True)], heights[(geo, z, False)]
        rows.append(
            f"| {z:g} | {a[0]:.2f} | {a[1]:.2f} | {a[2]:.2f} | {a[3]} | {a[4]:.1f} | {a[5]:.1f} | {a[6]:.1f} "
            f"| {b[0]:.2f} | {b[1]:.2f} | {b[2]:.3g} | {b[3]} |"
        )
    return rows


def write_doc(
    path: Path,
    ranged,
    placed,
    biased,
    paths,
    args,
    elapsed,
    clocked,
    drifting,
    clock_paths,
    heights,
    height_seconds,
    bias_states,
    bias_seconds,
    gaussian,
) -> None:
    r4m, r4i = ranged["modelled"][-1], ranged["ignored"][-1]
    p20m, p20i = placed["modelled"][-1], placed["ignored"][-1]
    b10m, b10i = biased["modelled"][-1], biased["ignored"][-1]
    bs = _bias_summary(bias_states)
    b_own = bias_states["default, bias 10 m, tau 60 s"]
    b_white, b_states = b_own["white"], b_own["augmented"]
    w10 = placed["modelled"][POSITION_STDS.index(10.0)]
    d = {k: v[0] for k, v in paths.items()}
    c10c, c10r = clocked["calibrated"][CLOCK_STDS.index(10.0)], clocked["raw"][CLOCK_STDS.index(10.0)]
    c30c, c30r = clocked["calibrated"][-1], clocked["raw"][-1]
    below = max([v for v, c, r in zip(CLOCK_STDS, clocked["calibrated"], clocked["raw"]) if r[0] < c[0]], default=0.0)
    cd, k0, k2 = clock_paths, "no offsets, not calibrated, n = 2", "10 ns, calibrated, n = 2"
    g_obs, g_weak = list(GEOMETRIES)
    ho, hn, hw = heights[(g_obs, 500.0, True)], heights[(g_obs, 500.0, False)], heights[(g_weak, 500.0, True)]
    lines = [
        (
            "# Measurement errors: what range-dependent noise, UAV position errors, receiver clock offsets and an unknown "
            "emitter height cost"
        ),
        "",
        (
            f"Written by `python benchmarks/study_realism.py --runs {args.runs} --path-runs {args.path_runs} --height-runs "
            f"{args.height_runs} --bias-runs {args.bias_runs}` (foxhunt "
            f"{__version__}; {elapsed / 60:.1f} min on {platform.machine()}, a 2-core machine shared with other work). "
            "Every number below is from that run and written by the script; the prose around them is its template. "
            f"The default scenario (emitter at [6000, 8000] m, UAVs from [0, 0] and [2000, 0] at 1000 m, 300 s), the "
            f"default estimator (`gsf`), planner `gradient` with criterion D, runs 0..{args.runs - 1} on common random "
            "numbers (every cell the same TOA noise and the same GNSS draws). *bound* = sqrt(mean trace J_K^-1) along "
            "each run's own path, with the errors in it; *lost* = the runs whose final error exceeds "
            f"{LOST:g} x the cell's final bound ([What exactly is computed]"
            "(explanations/maths.md)). *Not modelled* = `[estimator] model_range_noise = false` / "
            "`model_position_errors = false`: the filter assumes sigma_toa at every range and exact UAV positions; the "
            "planner, which plans with the filter's model, does too, so the path (and with it the bound) changes as well. "
            "Every cell of the tables is the Monte Carlo that `foxhunt sweep` runs over the same keys: "
            "`foxhunt sweep benchmarks/realism_sweep.toml` gives the first table's cells (tests/test_realism_sweep.py "
            "checks a sweep's cells against this script's, to the bit, for every error source)."
        ),
        "",
        "## Headline",
        "",
        (
            f"- Range-dependent noise, n = 4 (sigma_toa at {REFERENCE_RANGE:g} m): final RMSE {r4m[0]:.2f} m modelled, "
            f"{r4i[0]:.2f} m not (bound {r4m[1]:.2f} m and {r4i[1]:.2f} m); at n = 0 {ranged['modelled'][0][0]:.2f} m."
        ),
        (
            f"- White GNSS error of 20 m per axis: final RMSE {p20m[0]:.2f} m modelled ({p20m[3]}/{args.runs} runs lost), "
            f"{p20i[0]:.2f} m not ({p20i[3]}/{args.runs} lost, median error {p20i[2]:.2f} m); bound {p20m[1]:.2f} m "
            f"(exact positions: RMSE {placed['modelled'][0][0]:.2f} m, bound {placed['modelled'][0][1]:.2f} m). A filter "
            "told the positions are exact becomes overconfident and some runs lock onto a wrong point."
        ),
        (
            f"- Gauss-Markov GNSS bias of 10 m (tau {BIAS_TAU:g} s): the filter carries each UAV's bias as states "
            f"(section 3): final RMSE {b10m[0]:.2f} m against a bound of {b10m[1]:.2f} m, sqrt trace P {b10m[5]:.2f} m, "
            f"ANEES {b10m[4]:.2f} ({args.runs} runs). Folded into R as white noise of the same variance (the filter "
            f"before the bias states; {args.bias_runs} runs): RMSE {b_white[0]:.2f} m, bound {b_white[1]:.2f} m, but "
            f"sqrt trace P {b_white[2]:.2f} m and ANEES {b_white[3]:.1f}: confidently wrong. Not modelled: RMSE "
            f"{b10i[0]:.2f} m (ANEES {b10i[4]:.3g}). The bias does not average out: the bound is {b10m[1]:.2f} m against "
            f"{w10[1]:.2f} m for 10 m of white error."
        ),
        (
            f"- Paths: with n = 4 the UAVs fly at a mean distance of {d[('gradient', 'n = 4')]:.0f} m from the emitter "
            f"under gradient/D ({d[('gradient', 'n = 0 (today)')]:.0f} m at n = 0) and {d[('mission', 'n = 4')]:.0f} m "
            f"under mission/D ({d[('mission', 'n = 0 (today)')]:.0f} m at n = 0)."
        ),
        (
            f"- Receiver clock offsets of 10 ns (3 m of range each), calibrated against a reference emitter at "
            f"{REFERENCE}: final RMSE {c10c[0]:.2f} m (differential bound {c10c[2]:.2f} m, joint bound {c10c[1]:.2f} m); "
            f"not calibrated {c10r[0]:.2f} m ({c10r[4]}/{args.runs} lost); no offsets, no calibration "
            f"{clocked['raw'][0][0]:.2f} m. At 30 ns: {c30c[0]:.2f} m calibrated, {c30r[0]:.2f} m not. The calibration "
            "costs the reference's noise at every step (R + R_ref): the joint bound, which learns the offsets over all "
            f"the steps, is {100 * (1 - c10c[1] / c10c[2]):.0f} % below the differential one at 10 ns. Without offsets "
            f"the calibration costs x{clocked['calibrated'][0][0] / clocked['raw'][0][0]:.2f} in RMSE; the raw z is "
            f"better up to {below:g} ns of offsets here."
        ),
        (
            f"- Paths with the calibration and n = 2: gradient/D flies at {cd[('gradient', k2)][1]:.0f} m from the reference "
            f"({cd[('gradient', k0)][1]:.0f} m without offsets and calibration) and {cd[('gradient', k2)][0]:.0f} m from the "
            f"emitter ({cd[('gradient', k0)][0]:.0f} m); mission/D at {cd[('mission', k2)][1]:.0f} m from the reference "
            f"({cd[('mission', k0)][1]:.0f} m) and {cd[('mission', k2)][0]:.0f} m from the emitter "
            f"({cd[('mission', k0)][0]:.0f} m): the planners trade distance to the emitter for distance to the reference."
        ),
        (
            f"- Unknown emitter height (the emitter at 500 m, the prior's height N(0, {HEIGHT_STD:g}^2)), UAVs at 300 m and "
            f"2500 m: final RMSE {ho[0]:.2f} m modelled (bound {ho[1]:.2f} m, ANEES {ho[2]:.2f}; the height found to "
            f"{ho[4]:.1f} m RMSE, its bound {ho[6]:.1f} m), {hn[0]:.1f} m not modelled (the filter told 0 m; ANEES "
            f"{hn[2]:.3g}). With both UAVs at 1000 m the height is only weakly observable (its bound {hw[6]:.0f} m of "
            f"the prior's {HEIGHT_STD:g} m)."
        ),
        "",
        "## 1. Range-dependent noise",
        "",
        (
            f"sigma_i = sigma_toa (r_i / r_ref)^(n/2) with r_ref = {REFERENCE_RANGE:g} m (the start is ~10 km away, the "
            "end a few km): n = 0 is today's constant noise. Closer than r_ref the noise is smaller than sigma_toa, "
            "farther it is larger, so the larger n, the more the distance flown at matters."
        ),
        "",
        *_table(EXPONENTS, ranged, "path_loss_exponent", "n", args.runs),
        "",
        "![final RMSE and bound against n](realism_range.png)",
        "",
        "## 2. UAV position errors, white",
        "",
        (
            "Each UAV reports its position with a white horizontal GNSS error of position_std per axis per step; the "
            "TOAs are taken at the true positions. Modelled, the filter adds J_s Sigma_s J_s^T to R (Ho, Lu & "
            "Kovavisaruch 2007)."
        ),
        "",
        *_table(POSITION_STDS, placed, "position_std", "[m]", args.runs),
        "",
        "![final RMSE and bound against position_std](realism_position.png)",
        "",
        f"## 3. UAV position errors, a bias (Gauss-Markov, tau = {BIAS_TAU:g} s)",
        "",
        (
            "position_std 0, position_bias_std as below. The bound is the covariance recursion over the emitter and the "
            "biases (the bias is learnt only as far as the geometry separates it from the emitter's position). "
            "*Modelled*: the filter carries each UAV's horizontal bias b^i as two states (estimators.gnss_bias): "
            "b_k = phi b_{k-1} + w_k with phi = exp(-T / tau) and var w = (1 - phi^2) position_bias_std^2, the "
            "measurement h(p; s - b) with R's white part only (R + J_s Sigma_w J_s^T); the planners plan on the "
            "position's marginal covariance. *ANEES* = the mean over runs of e^T P^-1 e / 2, e the final 2-D position "
            "error and P the filter's 2-D position covariance (the marginal block): 1 for a consistent filter."
        ),
        "",
        *_bias_table(BIAS_STDS, biased, args.runs),
        "",
        "![final RMSE and bound against position_bias_std](realism_bias.png)",
        "",
        "**Bias states, a consider filter, or white noise.** "
        + (
            "Each cell below with the filter modelling the bias three ways: *white* = folded into R as white noise of "
            "the same variance, R + J_s (Sigma_w + Sigma_b) J_s^T independent from step to step (the filter before "
            "the bias states); *augmented* = the bias states (the default); *consider* = a Schmidt-Kalman consider "
            "filter (the biases' covariance P_bb and their correlation P_xb with the emitter carried, the biases not "
            "updated: the gain's bias rows are zero). Cells: this section's 10 m cell, a second geometry, and "
            f"{BIAS_RANDOM} scenarios drawn once with seed {BIAS_SEED} and not tuned on (bias std 2..20 m, tau 30..300 s "
            "log-uniform, white error 0 or 1..10 m, 2 or 3 UAVs; the third at [1000, -1500] m). gsf, gradient/D, runs "
            f"0..{args.bias_runs - 1} per cell ({bias_seconds / 60:.1f} min for the table); each variant's bound is "
            "along its own paths (the planner plans with the filter's covariance)."
        ),
        "",
        *_bias_states_table(bias_states),
        "",
        (
            f"Largest final RMSE / bound over the cells: white x{bs['white'][0]:.2f}, augmented "
            f"x{bs['augmented'][0]:.2f}, consider x{bs['consider'][0]:.2f}; largest ANEES: white {bs['white'][1]:.1f}, "
            f"augmented {bs['augmented'][1]:.2f}, consider {bs['consider'][1]:.2f}. The bias states' RMSE is below the "
            f"consider filter's in {bs['states_better']} of {len(bias_states)} cells; RMSE <= 1.2 x bound and "
            f"ANEES <= 1.5 hold in {bs['states_ok']} (bias states) and {bs['consider_ok']} (consider) of them, and the "
            "bias states, the nearer to the bound, are the default. The white-noise filter's error is "
            f"at least x{bs['white_overconfident']:.1f} its sqrt trace P in every cell (ANEES {b_white[3]:.0f} in the "
            f"10 m cell, against {b_states[3]:.2f} with the bias states)."
        ),
        "",
        (
            f"The {' and '.join(GAUSSIAN_FILTERS)} take the same bias states (the same code path: an n-D Gaussian over "
            "[p, b]) but do not meet those targets; white against the bias states, final RMSE / bound and ANEES, "
            f"runs 0..{args.bias_runs - 1}:"
        ),
        "",
        *_gaussian_table(gaussian),
        "",
        (
            "Without any GNSS error, from the default's 3 km prior: "
            + ", ".join(
                f"{m} RMSE / bound x{gaussian[m]['no GNSS error'][0] / gaussian[m]['no GNSS error'][1]:.2f}, ANEES "
                f"{gaussian[m]['no GNSS error'][2]:.2f}"
                for m in GAUSSIAN_FILTERS
            )
            + ". The EKF is inconsistent from the wide prior already, and with the bias states its RMSE can exceed "
            "the white-noise filter's (the bias states may take up its first linearizations' errors: a reading, not "
            "measured); the UKF with the bias states has the smaller median error but loses a few runs to errors of "
            f"kilometres. The Gaussian-sum filter, which splits where h is nonlinear, meets the targets in "
            f"{bs['states_ok']} of {len(bias_states)} cells: it is the default, and the filter the targets are for."
        ),
        "",
        "## 4. How the paths change",
        "",
        (
            f"Runs 0..{args.path_runs - 1}, the filter modelling the errors. Mean distance = the UAVs' horizontal "
            "distance from the emitter averaged over steps, UAVs and runs."
        ),
        "",
        "| planner | case | mean distance [m] | final RMSE [m] | final bound [m] |",
        "|:---|:---|---:|---:|---:|",
        *[f"| {p}/D | {c} | {v[0]:.0f} | {v[1]:.2f} | {v[2]:.2f} |" for (p, c), v in paths.items()],
        "",
        "![run 0's paths, n = 0 and n = 4](realism_paths.png)",
        "",
        "## 5. Receiver clock offsets",
        "",
        (
            "Every receiver's clock is off by a constant drawn per run, N(0, clock_offset_std^2), so range difference j "
            "is off by c (b_1 - b_j). A reference emitter at a known position "
            f"({REFERENCE} m, on the ground, sigma_toa the emitter's) is heard at every step. *Calibrated* "
            "(`[estimator] model_clock_offsets = true`): the filter takes z - (z_ref - h(p_ref; s)), whose error is "
            "v - v_ref whatever the offsets, with covariance R + R_ref; *differential bound* = the bound of that "
            "measurement along each run's path; *joint bound* = the bound over [p, offsets] with the reference's "
            "measurements as separate information (the column `bound` of metrics.csv), the lower limit. *Not "
            "calibrated* (`model_clock_offsets = false`): the filter takes the raw z (biased by the offsets) with R; "
            "the reference is still there, so the joint bound is the same data's."
        ),
        "",
        *_clock_table(CLOCK_STDS, clocked, "clock_offset_std", "[ns]", args.runs),
        "",
        "![final RMSE and bound against clock_offset_std](realism_clock.png)",
        "",
        (
            "With a random walk on top (clock_offset_std 10 ns, clock_drift_std as below; over the 300 s "
            "the walk's std is clock_drift_std x sqrt(300 s)): the calibration cancels it as it does the constant part, "
            "while the joint bound loses what it learnt of the offsets as they wander."
        ),
        "",
        *_clock_table(CLOCK_DRIFTS, drifting, "clock_drift_std", "[s/sqrt(s)]", args.runs),
        "",
        (
            f"How the paths change (runs 0..{args.path_runs - 1}): with constant TOA noise R_ref does not depend on "
            "where the UAVs are, so the calibration scales R and the planner's criterion only; with range-dependent "
            f"noise (n = 2, sigma_toa at {REFERENCE_RANGE:g} m) R_ref grows with the distance to the reference, and the "
            "planner (dR/ds through R_ref) weighs the distance to both emitters."
        ),
        "",
        "| planner | case | mean distance to the emitter [m] | to the reference [m] | final RMSE [m] | final bound [m] |",
        "|:---|:---|---:|---:|---:|---:|",
        *[f"| {p}/D | {c} | {v[0]:.0f} | {v[1]:.0f} | {v[2]:.2f} | {v[3]:.2f} |" for (p, c), v in clock_paths.items()],
        "",
        "## 6. Unknown emitter height",
        "",
        (
            f"The emitter's true height as below, the prior's N(0, {HEIGHT_STD:g}^2) (`[prior] altitude = 0`, "
            f"`altitude_std = {HEIGHT_STD:g}`; the bank of gsf filters over 41 height nodes, estimators.height). *bound* = "
            "the horizontal Schur complement of the Fisher information over [x, y, z_e] with the height's prior; *height "
            "bound* its ((J^-1)_zz)^(1/2); *not modelled* = `altitude_std = 0`: the filter takes the height as 0 m, its "
            f"bound the known (true) height's. gradient/D, runs 0..{args.height_runs - 1} per cell "
            f"({height_seconds / 60:.1f} min for the section)."
        ),
        "",
        *[line for geo in GEOMETRIES for line in (f"**{geo}**", "", *_height_table(heights, geo), "")],
        (
            "Where the height is observable (UAVs at different altitudes) the bank finds it and the horizontal error "
            "stays at its bound whatever the height; not modelled, a height error of a few hundred metres biases every "
            "run by tens to hundreds of metres. With every UAV at one altitude z the ranges depend on (z - z_e)^2: "
            "z_e and its mirror 2 z - z_e give the same measurements, and g = dh/dz_e = 0 where the emitter is at the "
            "UAVs' altitude; far away g is small for any height. The height's bound then stays near its prior std and "
            "the loop says so (SimResult.height['warning'])."
        ),
        *[f"- {geo}, true height {z:g} m: {row[7]}" for (geo, z, mod), row in heights.items() if mod and row[7]],
        "",
        "## What this study does not cover",
        "",
        (
            "An unknown emitter height is not combined with UAV position errors, clock offsets or a reference "
            "emitter (the scenario refuses it); mission and clairvoyant plan with the prior's height variance, not "
            "each run's posterior. The GNSS error is "
            "horizontal only (the altitudes stay exact). The bias states are in the closed loop's filters (gsf, ekf, "
            "iekf, ukf); the particle filter refuses a modelled bias, and so do `locate`, `plan` and `fly` (the UAVs "
            "heard change from one measurement to the next, which the per-UAV bias states do not follow). Clock offsets "
            "without a reference emitter cannot be calibrated by the 2-D filters (no clock states; the scenario "
            "refuses it unless model_clock_offsets = false), and a reference together with UAV position errors is "
            "not modelled."
        ),
        "",
    ]
    files.atomic_write(path, lambda f: f.write("\n".join(lines)))


if __name__ == "__main__":
    main()
