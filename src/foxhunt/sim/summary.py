"""The headline figures of a result, one builder per kind of result, one set of conventions.

Final values are at k = K. `RMSE_THRESHOLD` is the one "found" level of every summary: the
first time the RMSE (or, for one run, the error) is below it. The key names are the output
files' (docs/reference/outputs.md): a Monte Carlo row (`montecarlo`, `demo`, `sweep`), one run's
summary (`run`), an estimate with its 95 % ellipse (`locate`, and `plan`'s answers), and the
goodness of fit of an estimate (`locate`, `plan`).
"""

from __future__ import annotations

import math

import numpy as np

from foxhunt.estimators.fit import Fit
from foxhunt.linalg import error_ellipse_axes
from foxhunt.sim import metrics
from foxhunt.sim.montecarlo import label
from foxhunt.sim.problem import Problem
from foxhunt.sim.results import SimResult

RMSE_THRESHOLD = 50.0  # m: "found", for first_time_rmse_below_50m
LIMIT_PLANNER = "clairvoyant"  # the planner whose final bound is the limit of `efficiency`


def add_efficiency(rows: list[dict]) -> list[dict]:
    """Every study_row gains `efficiency` = the clairvoyant row's final bound (same criterion) / its
    own final bound (1 for the limit itself, below 1 for a planner short of it), or None where the
    rows have no clairvoyant row of its criterion. In place; returns rows."""
    limit = {r["criterion"]: r["final_bound"] for r in rows if r["planner"] == LIMIT_PLANNER}
    for r in rows:
        lim = limit.get(r["criterion"])
        r["efficiency"] = None if lim is None or not r["final_bound"] > 0 else float(lim / r["final_bound"])
    return rows


def study_row(result: SimResult, problem: Problem, threshold: float = RMSE_THRESHOLD) -> dict:
    """A Monte Carlo configuration: final RMSE, bound, ANEES, first time below the threshold, costs, counts."""
    tab = result.sums.table(problem.dt)
    run_steps = result.runs * problem.steps
    return {
        "label": label(result.planner, result.criterion),
        "planner": result.planner,
        "criterion": result.criterion,
        "runs": result.runs,
        "final_rmse": float(tab["rmse"][-1]),
        "final_bound": float(tab["bound"][-1]),
        "final_anees": float(tab["anees"][-1]),
        "final_mean_sqrt_trace_p": float(tab["mean_sqrt_trace_p"][-1]),
        metrics.first_time_key(threshold): metrics.first_time_below(tab["rmse"], tab["t"], threshold),
        # None where the planning time was not measured (backend "numba")
        "plan_us_per_run_step": _finite_or_none(1e6 * result.plan_seconds / run_steps),
        "plan_ms_per_step": _finite_or_none(1e3 * result.plan_seconds / problem.steps),
        "run_time": result.run_seconds,
        "infeasible_run_steps": result.sums.infeasible,
        "estimator": problem.estimation.method,
        "rejected_run_steps": int(result.sums.rejected.sum()),
        "restarted_run_steps": result.sums.restarted,
        "degenerate_run_steps": result.sums.degenerate,
        "impossible_run_steps": result.sums.impossible,
        **height_summary(result),
    }


def height_summary(result: SimResult) -> dict:
    """An unknown emitter height's figures (means over the runs; none where the height is known)."""
    h = result.height
    if h is None:
        return {}
    return {
        "final_height_mean": float(np.mean(h["mean"])),
        "final_height_std": float(np.mean(h["std"])),
        "final_height_bound": float(np.mean(h["bound"])),
        "height_warning": h["warning"],
    }


def run_summary(result: SimResult, problem: Problem) -> dict:
    """One run (result of a single run, with trajectories): the same figures for that run."""
    tr = result.trajectories
    assert tr is not None and tr.runs == 1, "run_summary: one run with its trajectories"
    error = np.linalg.norm(tr.est[0] - tr.truth[0], axis=-1)  # the truth of each step (a moving emitter's moves)
    return {
        "planner": result.planner,
        "criterion": result.criterion,
        "steps": problem.steps,
        "final_error": float(error[-1]),
        "final_sqrt_trace_p": float(np.sqrt(np.trace(tr.cov[0, -1]))),
        "final_bound": float(tr.bound[0, -1]),
        metrics.first_time_key(RMSE_THRESHOLD).replace("rmse", "error"): metrics.first_time_below(
            error, problem.times, RMSE_THRESHOLD
        ),
        "infeasible_steps": int(tr.infeasible[0].sum()),
        "estimator": problem.estimation.method,
        "rejected_steps": int(tr.rejected[0].sum()),
        "restarted_steps": int(tr.restarted[0].sum()),
        "degenerate_steps": int(tr.degenerate[0].sum()),
        "impossible_steps": int(tr.impossible[0].sum()),
        "run_time": result.run_seconds,
        **height_summary(result),
    }


def ellipse95(cov: np.ndarray) -> dict:
    """The 95 % error ellipse of cov (2, 2) [m^2]: semi-axes [m], the major axis counter-clockwise
    from east and as a compass bearing (0..180) [deg]."""
    a, b, angle = (float(v) for v in error_ellipse_axes(cov))
    orient = math.degrees(angle)
    return {"semi_major": a, "semi_minor": b, "orientation_deg": orient, "bearing_deg": (90.0 - orient) % 180.0}


def estimate_summary(mean: np.ndarray, cov: np.ndarray) -> dict:
    """An estimate (2,) [m] with its covariance (2, 2) [m^2] and 95 % ellipse (`locate`)."""
    return {
        "estimate": {"x": float(mean[0]), "y": float(mean[1])},
        "covariance": cov.tolist(),
        "ellipse95": ellipse95(cov),
    }


def fit_summary(fit: Fit) -> dict:
    """The goodness of fit of one estimate (estimators.fit.Fit): {"chi2", "dof", "p_value"}; chi2
    and p_value are None where not finite (p_value where dof <= 0)."""
    return {
        "chi2": _finite_or_none(float(fit.chi2)),
        "dof": int(fit.dof),
        "p_value": _finite_or_none(float(fit.p_value)),
    }


def fit_text(fit: Fit) -> str:
    """'chi2 = 301.2 for 298 dof, p = 0.45' (p = - where dof <= 0)."""
    p = float(fit.p_value)
    return f"chi2 = {float(fit.chi2):.4g} for {fit.dof} dof, p = {format(p, '.2g') if math.isfinite(p) else '-'}"


def _finite_or_none(x: float) -> float | None:
    return x if np.isfinite(x) else None
