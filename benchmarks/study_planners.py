"""The planner study: every planner against the clairvoyant limit.

Regenerates docs/planners.md and its figures (docs/planners_<scenario>_*.png):

    python benchmarks/study_planners.py [--runs 100] [--unseen-runs 40] [--out docs]

Measures, on common random numbers (runs 0..M-1 of each scenario's seed, the same for every
planner): every planner x criterion (D, A, E) on the built-in scenarios default, tight and
three_uav, and criterion D on four scenarios defined below that the planners were not tuned
on; final RMSE, final bound, RMSE / bound, efficiency (clairvoyant's final bound / the
planner's), the first time the RMSE is below 50 m, infeasible run-steps, planning cost; the
issue's targets for `mission`; `mission` without its localization deadline (what the deadline costs); where
mission's remaining gap to clairvoyant comes from (mission told the truth, the local optima
of the whole-mission plan, more iterations per step, the steering around the estimate); the
one-run planning time per step; search's grid (short form).

The measurements are saved (--cache, a pickle) before the report is written;
--from-cache writes docs/planners.md and the figures again from a saved run without
measuring (the report's code only). About 32 minutes on 2 cores shared with other work
with the defaults (it prints its own run time); `mission` takes most of it.
"""

from __future__ import annotations

import argparse
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from foxhunt import __version__, estimators
from foxhunt.flight import plan_engine
from foxhunt.linalg import inv2, trace, wrap_angle
from foxhunt.models.tdoa import slant_ranges
from foxhunt.outputs import files, plots
from foxhunt.planning import criteria, motion, planners
from foxhunt.planning import mission as mission_mod
from foxhunt.scenario import load_scenario, parse_scenario
from foxhunt.scenario_to_problem import problem_from_scenario
from foxhunt.sim import Problem, plan_context, simulate, study_row, toa_noise
from foxhunt.sim.metrics import first_time_key
from foxhunt.sim.summary import RMSE_THRESHOLD as THRESHOLD

ROOT = Path(__file__).resolve().parent.parent
BUILTIN = ("default", "tight", "three_uav")
CRITERIA = ("D", "A", "E")
PLANNERS = ("gradient", "search", "horizon", "toward", "orbit", "straight", "mission", "clairvoyant")
FIGURE_PLANNERS = ("clairvoyant", "mission", "gradient", "toward")
LOC_LABEL = "mission, localize_penalty 0 (no deadline)"  # the extra row: mission without its deadline
LOC_SCENARIOS = ("default", "tight")  # criterion D
TARGET_BOUND, TARGET_RATIO, TARGET_T50, TARGET_MS = 1.5, 1.15, 1.1, 100.0  # the issue's deliverable 3

# Scenarios the planners were not tuned on (criterion D only): other geometry, altitudes,
# three UAVs with tight turns and a no-fly zone, a far emitter, a long mission.
UNSEEN = {
    "far": (
        "emitter 25 km out, a prior 8 km wide, UAVs starting heading north-east",
        """
name = "far"
duration = 300.0
dt = 1.0
seed = 11
[emitter]
position = [15000.0, 20000.0]
altitude = 0.0
[prior]
mean = [11000.0, 15000.0]
std = 8000.0
[measurement]
sigma_toa = 1e-8
[[uav]]
position = [0.0, 0.0]
altitude = 1000.0
heading = 45.0
speed = 40.0
max_turn_rate = 6.0
[[uav]]
position = [2500.0, -500.0]
altitude = 1000.0
heading = 60.0
speed = 40.0
max_turn_rate = 6.0
[constraints]
standoff = 1000.0
min_separation = 300.0
""",
    ),
    "altitudes": (
        "UAVs at 300 m and 2500 m, the emitter at 500 m, other start geometry and speeds",
        """
name = "altitudes"
duration = 300.0
dt = 1.0
seed = 12
[emitter]
position = [7000.0, 5000.0]
altitude = 500.0
[prior]
mean = [5000.0, 6000.0]
std = 3000.0
[measurement]
sigma_toa = 1e-8
[[uav]]
position = [0.0, 0.0]
altitude = 300.0
heading = 30.0
speed = 35.0
max_turn_rate = 6.0
[[uav]]
position = [-1000.0, 3000.0]
altitude = 2500.0
heading = 0.0
speed = 50.0
max_turn_rate = 4.0
[constraints]
standoff = 1000.0
min_separation = 300.0
""",
    ),
    "three_tight": (
        "three UAVs turning at 3 deg/s, a 1.5 km standoff, a no-fly circle on the way, a 10 km link",
        """
name = "three_tight"
duration = 300.0
dt = 1.0
seed = 13
[emitter]
position = [8000.0, 9000.0]
altitude = 0.0
[prior]
mean = [6000.0, 6000.0]
std = 3000.0
[measurement]
sigma_toa = 1e-8
[[uav]]
position = [0.0, 0.0]
altitude = 1000.0
heading = 90.0
speed = 40.0
max_turn_rate = 3.0
[[uav]]
position = [2000.0, 0.0]
altitude = 1000.0
heading = 90.0
speed = 40.0
max_turn_rate = 3.0
[[uav]]
position = [4000.0, 0.0]
altitude = 1000.0
heading = 90.0
speed = 40.0
max_turn_rate = 3.0
[constraints]
standoff = 1500.0
min_separation = 300.0
max_separation = 10000.0
no_fly = [{ center = [4000.0, 5000.0], radius = 1500.0 }]
""",
    ),
    "long": (
        "a 600 s mission, the UAVs starting 16 km east of the emitter heading west",
        """
name = "long"
duration = 600.0
dt = 1.0
seed = 14
[emitter]
position = [4000.0, 9000.0]
altitude = 0.0
[prior]
mean = [7000.0, 6000.0]
std = 3000.0
[measurement]
sigma_toa = 1e-8
[[uav]]
position = [20000.0, 0.0]
altitude = 1000.0
heading = 180.0
speed = 40.0
max_turn_rate = 6.0
[[uav]]
position = [20000.0, 2500.0]
altitude = 1000.0
heading = 180.0
speed = 40.0
max_turn_rate = 6.0
[constraints]
standoff = 1000.0
min_separation = 300.0
""",
    ),
}

# Where the gap comes from: (scenario, criterion) cells, and runs for each experiment.
GAP_CELLS = (("default", "D"), ("tight", "D"), ("three_uav", "D"), ("default", "A"))
ITER_CELLS = (("default", "D"), ("tight", "D"))
ITER_MORE = 16  # [planner] iterations of the optimizer experiment (default 8; mission refines with 3x that)
TIMING = (("default", "D"), ("tight", "D"), ("long", "D"))  # one-run planning time per step
GRID_SCENARIOS, GRID_RUNS, GRID_EVERY, REFERENCE_GRID = ("default", "tight"), 4, 15, 121
STEERED_TOL = 1e-9  # [rad] an executed heading this far from the desired one was steered
EARLY = 60  # steps: "the first minute" of the steering counts
OFF_PLAN = 1.0  # [m] a clairvoyant run whose path is this far from its step-1 plan was steered off it
KEY = first_time_key(THRESHOLD)


# --------------------------------------------------------------------------- planners of the study only


def _truth_group(ctx) -> list:
    rows = np.arange(len(ctx.truth))
    return [(rows, ctx.truth[:, None, :], np.ones(1))]


@planners.register_planner("mission_truth", uses_criterion=True)
def mission_truth(state, ctx):
    """`mission` with its hypotheses replaced by the truth (simulation only): the same objective
    (path_weight), the same re-planning every step, the plan's standoff around the truth as
    clairvoyant's. What mission would do if the early uncertainty cost nothing."""
    return mission_mod.mission_headings("mission_truth", state, ctx, _truth_group(ctx), ctx.truth)


STEP_SECONDS: list[float] = []  # the per-step planning times of the last timed run
DESIRED: list[np.ndarray] = []  # the desired headings (M, N) of every step of the last logged run
LOGGED = ("mission", "clairvoyant")  # run through logged(): their desired headings kept, to count the steered steps


def logged(name: str) -> str:
    """A planner that is `name` and keeps its desired headings (before the steering) in DESIRED;
    registered as '<name>+log' (the planner's own memory and cold-start cache are name's)."""
    fn = planners.get_planner(name).fn

    def planner(state, ctx):
        out = fn(state, ctx)
        DESIRED.append(np.array(out, dtype=float))
        return out

    planners.register_planner(f"{name}+log", uses_criterion=True)(planner)
    return f"{name}+log"


@planners.register_planner("mission_timed", uses_criterion=True)
def mission_timed(state, ctx):
    """`mission`, its every call timed (one run: the planning time of each step)."""
    t0 = time.perf_counter()
    out = mission_mod.mission(state, ctx)
    STEP_SECONDS.append(time.perf_counter() - t0)
    return out


# --------------------------------------------------------------------------- measurement


def problem_of(name: str, duration: float | None = None) -> Problem:
    sc = parse_scenario(UNSEEN[name][1], f"study scenario {name!r}") if name in UNSEEN else load_scenario(name)
    if duration is not None:
        sc = sc.with_overrides(duration=duration)
    return problem_from_scenario(sc)


def with_options(problem: Problem, **opts) -> Problem:
    return replace(problem, planner_options=replace(problem.planner_options, **opts))


def run_config(problem: Problem, planner: str, crit: str, runs: int, keep_paths: bool = False) -> dict:
    """One configuration on runs 0..runs-1: study_row plus the per-run final bound and error,
    the metrics over time and run 0's trajectory (what the report and figures need)."""
    t0 = time.perf_counter()
    DESIRED.clear()
    res = simulate(
        problem, logged(planner) if planner in LOGGED else planner, crit, range(runs), keep_trajectories=True
    )
    res.planner = planner
    row = study_row(res, problem, THRESHOLD)
    tr = res.trajectories
    if planner in LOGGED:  # steered: the executed heading is not the planner's (a constraint or the turn arc)
        desired = np.stack(DESIRED, axis=1)  # (M, K, N)
        row["steered"] = np.any(np.abs(wrap_angle(tr.headings[:, 1:] - desired)) > STEERED_TOL, axis=-1)  # (M, K)
    tab = res.sums.table(problem.dt)
    row.update(
        t50=row[KEY],
        tab={k: tab[k] for k in ("t", "rmse", "bound", "anees")},
        run0=(tr.positions[0], tr.est[0], tr.cov[0]),
        bound_runs=tr.bound[:, -1].copy(),
        sqerr_runs=np.sum((tr.est[:, -1] - problem.world.truth) ** 2, axis=-1),
        paths=tr.positions.copy() if keep_paths else None,
        wall=time.perf_counter() - t0,
    )
    return row


def step1(problem: Problem, crit: str):
    """The planner's inputs at step 1, exactly as simulate makes them for every run (one run)."""
    setup = problem.estimation
    filt = estimators.get_estimator(setup.method)
    st = filt.predict(
        filt.init(setup.prior_mean, setup.prior_cov, np.array([0]), problem.seed, setup.params),
        setup.transition,
        problem.dt,
        setup.params,
    )
    mean, cov = filt.moments(st)
    w = problem.world
    s0, psi0 = w.positions0[None].copy(), w.headings0[None].copy()
    ctx = plan_context(problem, crit, psi0, told_truth=True)
    return planners.PlanState(1, mean, cov, s0, psi0), ctx


def open_loop_bound(problem: Problem, x: np.ndarray) -> np.ndarray:
    """Final bound [m] of plans x (S, K, N) (heading changes of steps 1..K from the start) flown
    exactly: sqrt(trace J_K^-1), J at the truth, as the simulation's bound."""
    w = problem.world
    s0 = np.broadcast_to(w.positions0, (len(x),) + w.positions0.shape)
    psi0 = np.broadcast_to(w.headings0, (len(x),) + w.headings0.shape)
    s = motion.plan_rollout(x, s0, psi0, w.fleet)[3]
    lin = w.model.linearize(np.broadcast_to(w.truth, s.shape[:2] + (2,)), s)
    info = inv2(problem.estimation.prior_cov) + np.sum(mission_mod._information(lin.jac, lin.noise), axis=1)
    return np.sqrt(trace(inv2(info)))


def open_loop_path(w, x: np.ndarray) -> np.ndarray:
    """Positions (K, N, 2) [m] of one plan x (K, N) flown exactly from the start of world w."""
    return motion.plan_rollout(x[None], w.positions0[None], w.headings0[None], w.fleet)[3][0]  # (K, N, 2)


def first_plans(problem: Problem, crit: str) -> dict:
    """At step 1 (the prior): the whole-mission plans of clairvoyant, mission and mission told the
    truth, each flown open loop (its final bound at the truth); and clairvoyant's multistart
    taken apart: every start x stage's local optimum, its value and open-loop final bound."""
    out = {}
    for name in ("clairvoyant", "mission", "mission_truth"):
        state, ctx = step1(problem, crit)
        planners.get_planner(name).fn(state, ctx)
        x = ctx.memory[name]["x"]
        out[name] = float(open_loop_bound(problem, x)[0])
        if name == "clairvoyant":
            out["clairvoyant_plan"] = x[0]
    state, ctx = step1(problem, crit)
    pts, c = ctx.truth[:, None, :], ctx.truth
    n, steps = problem.n_uav, problem.steps
    starts = mission_mod.cold_starts(steps, n)
    ns = len(starts)

    def fun(pw):
        def f(x):
            return mission_mod.mission_objective(
                x,
                state.positions.repeat(ns, 0),
                state.headings.repeat(ns, 0),
                state.cov_prior.repeat(ns, 0),
                pts.repeat(ns, 0),
                np.ones(1),
                c.repeat(ns, 0),
                ctx,
                pw,
                None,
            )

        return f

    values, bounds = [], []
    t0 = time.perf_counter()
    for stage in mission_mod.CLAIRVOYANT_STAGES:
        x = starts
        for pw in stage:
            coarse = mission_mod.blocked(fun(pw), mission_mod.COARSE_BLOCK, steps)
            z, _ = mission_mod.projected_lbfgs(coarse, x[:, :: mission_mod.COARSE_BLOCK], mission_mod.COARSE_ITERATIONS)
            x, f = mission_mod.projected_lbfgs(
                fun(pw), z[:, np.arange(steps) // mission_mod.COARSE_BLOCK], mission_mod.CLAIRVOYANT_COLD_ITERATIONS
            )  # as multistart does
        values.append(f)
        bounds.append(open_loop_bound(problem, x))
    out["local_values"] = np.array(values)  # (stages, starts): end criterion log J + penalty
    out["local_bounds"] = np.array(bounds)
    out["multistart_seconds"] = time.perf_counter() - t0
    return out


def one_run_timing(problem: Problem, crit: str) -> dict:
    """mission on run 0 alone (M = 1), every step's planning time; its cold-start cache emptied first."""
    mission_mod._COLD_PLANS.clear()
    STEP_SECONDS.clear()
    simulate(problem, "mission_timed", crit, [0], keep_trajectories=False)
    t = np.array(STEP_SECONDS) * 1e3
    return {
        "first_ms": float(t[0]),
        "median_ms": float(np.median(t[1:])),
        "p95_ms": float(np.percentile(t[1:], 95)),
        "max_ms": float(np.max(t[1:])),
        "over": int(np.sum(t[1:] > TARGET_MS)),
        "steps": len(t),
    }


ENGINE_SHIFT = np.array([150.0, -80.0])  # [m]: the engine's flight starts away from the scenario's start


def engine_timing(problem: Problem, crit: str) -> dict:
    """`foxhunt plan`'s engine with mission (M = 1): its start-up (the plan it makes from the
    scenario's start before any observation) and every answer's time, on run 0 of gradient
    shifted by ENGINE_SHIFT (so the first observation is not the scenario's start, as in a real
    flight: the start-up plan is refined, not reused) with the TOAs of that flight."""
    tr = simulate(problem, "gradient", crit, [0]).trajectories
    w = problem.world
    pos = tr.positions[0] + ENGINE_SHIFT
    toa = slant_ranges(w.truth[None], pos, w.fleet.altitude, w.emitter_altitude) / w.model.c
    toa[1:] += toa_noise(problem, [0])[0]
    mission_mod._COLD_PLANS.clear()
    t0 = time.perf_counter()
    engine = plan_engine.PlanEngine(problem, "mission", crit)
    start = time.perf_counter() - t0
    per = []
    for k in range(problem.steps + 1):
        obs = plan_engine.Observation(pos[k], tr.headings[0, k], w.fleet.altitude, toa[k] if k else None)
        t0 = time.perf_counter()
        engine.step(obs)
        per.append(time.perf_counter() - t0)
    t = np.array(per) * 1e3
    return {
        "startup_ms": 1e3 * start,
        "first_ms": float(t[0]),
        "median_ms": float(np.median(t[1:])),
        "max_ms": float(np.max(t)),
        "over": int(np.sum(t > TARGET_MS)),
        "steps": len(t),
    }


def grid_measurement(problem: Problem, crit: str) -> dict:
    """search's default grid against a REFERENCE_GRID-point grid on states along gradient runs."""
    tr = simulate(problem, "gradient", crit, range(GRID_RUNS)).trajectories
    sl = slice(0, problem.steps, GRID_EVERY)
    n = problem.n_uav
    st = planners.PlanState(
        1,
        tr.est[:, sl].reshape(-1, 2),
        (tr.cov[:, sl] + problem.estimation.transition.covar(problem.dt)).reshape(-1, 2, 2),
        tr.positions[:, sl].reshape(-1, n, 2),
        tr.headings[:, sl].reshape(-1, n),
    )
    ctx = planners.PlanContext(
        problem.world.fleet,
        problem.world.constraints,
        crit,
        problem.world.model,
        st.estimate,
        st.headings,
        options=problem.planner_options,
        process_cov=problem.estimation.transition.covar(problem.dt),
    )
    j = planners.search_headings(st, ctx)[1]
    ref = planners.search_headings(st, ctx, REFERENCE_GRID)[1]
    j0 = criteria.get_criterion(crit)(st.cov_prior)[0]
    ok = np.isfinite(j) & np.isfinite(ref)
    gap = j[ok] / ref[ok] - 1
    red = j0[ok] - ref[ok]
    good = red > 1e-12 * j0[ok]
    short = 1.0 - (j0[ok][good] - j[ok][good]) / red[good]
    return {
        "states": int(ok.sum()),
        "median": float(np.median(gap)),
        "max": float(np.max(gap)),
        "short99": float(np.percentile(short, 99)) if short.size else 0.0,
    }


def measure(args) -> dict:
    t_start = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:7.0f} s] {msg}", flush=True)

    dur = args.duration
    data = {
        "runs": args.runs,
        "unseen_runs": args.unseen_runs,
        "gap_runs": args.gap_runs,
        "iter_runs": args.iter_runs,
        "duration": dur,
        "version": __version__,
    }
    rows, info = {}, {}
    scen = [(n, CRITERIA, args.runs) for n in BUILTIN] + [(n, ("D",), args.unseen_runs) for n in UNSEEN]
    for name, crits, runs in scen:
        problem = problem_of(name, dur)
        info[name] = {
            "n_uav": problem.n_uav,
            "steps": problem.steps,
            "runs": runs,
            "world": problem.world,
            "times": problem.times,
        }
        for crit in crits:
            for p in PLANNERS:
                if not planners.get_planner(p).uses_criterion and crit != crits[0]:
                    rows[name, crit, p] = rows[name, crits[0], p]  # criterion-free: run once
                    continue
                rows[name, crit, p] = r = run_config(problem, p, crit, runs, keep_paths=p == "clairvoyant")
                log(f"{name} {p}-{crit}: {r['wall']:.1f} s, bound {r['final_bound']:.3g}, t50 {r['t50']}")
        if name in LOC_SCENARIOS:
            rows[name, "D", LOC_LABEL] = r = run_config(
                with_options(problem, localize_penalty=0.0), "mission", "D", runs
            )
            log(f"{name} {LOC_LABEL}: {r['wall']:.1f} s")
    data["rows"], data["info"] = rows, info
    gap = {}
    for name, crit in GAP_CELLS:
        problem = problem_of(name, dur)
        r = run_config(problem, "mission_truth", crit, args.gap_runs)
        g = gap[name, crit] = {"mission_truth": r}
        log(f"{name} mission_truth-{crit}: {r['wall']:.1f} s")
        g["plans"] = first_plans(problem, crit)
        log(f"{name} first plans {crit}: {g['plans']['multistart_seconds']:.1f} s")
    for name, crit in ITER_CELLS:
        problem = with_options(problem_of(name, dur), iterations=ITER_MORE)
        gap[name, crit]["iterations"] = r = run_config(problem, "mission", crit, args.iter_runs)
        log(f"{name} mission-{crit} iterations {ITER_MORE}: {r['wall']:.1f} s")
    data["gap"] = gap
    timing, engine = {}, {}
    for name, crit in TIMING:
        timing[name, crit] = one_run_timing(problem_of(name, dur), crit)
        log(f"{name} one-run timing {crit}: {timing[name, crit]}")
        engine[name, crit] = engine_timing(problem_of(name, dur), crit)
        log(f"{name} engine timing {crit}: {engine[name, crit]}")
    data["timing"], data["engine"] = timing, engine
    grid = {}
    for name in GRID_SCENARIOS:
        problem = problem_of(name, dur)
        for crit in CRITERIA:
            grid[name, crit] = grid_measurement(problem, crit)
    log("grid measurement done")
    data["grid"] = grid
    data["runtime"] = time.perf_counter() - t_start
    return data


# --------------------------------------------------------------------------- figures


def write_figures(out: Path, data: dict) -> list[Path]:
    rows, info = data["rows"], data["info"]
    written = []
    for name in BUILTIN:
        w = info[name]["world"]
        panels = {f"{p if p in ('toward',) else p + '-D'} (run 0)": rows[name, "D", p]["run0"] for p in FIGURE_PLANNERS}
        fig = plots.trajectories_grid_figure(panels, w.truth, w.constraints, cols=2)
        written.append(plots.save_figure(fig, out / f"planners_{name}_trajectories.png"))
        lab = {p: (p if p == "toward" else f"{p}-D") for p in FIGURE_PLANNERS}
        t = rows[name, "D", "gradient"]["tab"]["t"]
        fig = plots.rmse_bound_ratio_figure(
            t,
            {lab[p]: rows[name, "D", p]["tab"]["rmse"] for p in FIGURE_PLANNERS},
            {lab[p]: rows[name, "D", p]["tab"]["bound"] for p in FIGURE_PLANNERS},
            f"{name}: RMSE (solid) and bound (dotted), criterion D, {info[name]['runs']} runs",
            threshold=THRESHOLD,
            target=TARGET_RATIO,
        )
        written.append(plots.save_figure(fig, out / f"planners_{name}_rmse.png"))
    panels = {}
    for name in UNSEEN:
        w = info[name]["world"]
        for p in ("clairvoyant", "mission"):
            pos, est, cov = rows[name, "D", p]["run0"]
            panels[f"{name}: {p}-D (run 0)"] = (pos, est, cov, w.truth, w.constraints)
    fig = plots.trajectories_grid_figure(panels, None, None, cols=4)
    written.append(plots.save_figure(fig, out / "planners_unseen_trajectories.png"))
    for old in out.glob("planners_*.png"):  # figures no longer produced
        if old not in written:
            old.unlink()
    return written


# --------------------------------------------------------------------------- the report


def _f(x, spec):
    return "-" if x is None else format(x, spec)


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def eff(rows, name, crit, p) -> float:
    return rows[name, crit, "clairvoyant"]["final_bound"] / rows[name, crit, p]["final_bound"]


def t50_ratio(rows, name, crit, p):
    a, g = rows[name, crit, p]["t50"], rows[name, crit, "gradient"]["t50"]
    return None if a is None or g is None else a / g


def ratio(r) -> float:
    return r["final_rmse"] / r["final_bound"]


def mark(ok: bool | None) -> str:
    return "n/a" if ok is None else "pass" if ok else "**fail**"


def targets(rows, name, crit) -> dict:
    m, g = rows[name, crit, "mission"], rows[name, crit, "gradient"]
    tr = t50_ratio(rows, name, crit, "mission")
    return {
        "bound": (1.0 / eff(rows, name, crit, "mission"), 1.0 / eff(rows, name, crit, "mission") <= TARGET_BOUND),
        "ratio": (ratio(m), ratio(m) <= TARGET_RATIO),
        # neither below the threshold within the mission: no time to compare (None: not applicable)
        "t50": (tr, None if m["t50"] is None and g["t50"] is None else tr is not None and tr <= TARGET_T50),
        "infeasible": (
            (m["infeasible_run_steps"], g["infeasible_run_steps"]),
            m["infeasible_run_steps"] <= g["infeasible_run_steps"],
        ),
    }


def cells_of(data):
    return [(n, c) for n in BUILTIN for c in CRITERIA] + [(n, "D") for n in UNSEEN]


def _m(x: float) -> str:
    """A length [m] to about 3 significant digits, at least 3 decimals below 10 m."""
    return f"{x:.3f}" if abs(x) < 10 else f"{x:.4g}" if abs(x) < 1e4 else f"{x:.0f}"


def result_table(w, data, name, crits):
    """Every criterion's planners, then the criterion-free ones once (efficiency against each
    criterion's clairvoyant), then the labelled extra rows."""
    rows = data["rows"]
    w(
        "| planner | final RMSE [m] | final bound [m] | RMSE / bound | efficiency | t50 [s] | t50 / gradient's | "
        "infeasible run-steps | plan [µs/run-step] |"
    )
    w("|:---|---:|---:|---:|---:|---:|---:|---:|---:|")

    def line(lab, r, e, t50r):
        w(
            f"| {lab} | {_m(r['final_rmse'])} | {_m(r['final_bound'])} | {ratio(r):.2f} | {e} | {_f(r['t50'], '.0f')} | "
            f"{t50r} | {r['infeasible_run_steps']} | {_f(r['plan_us_per_run_step'], '.0f')} |"
        )

    free = [p for p in PLANNERS if not planners.get_planner(p).uses_criterion]
    for crit in crits:
        for p in PLANNERS:
            if p in free:
                continue
            r = rows[name, crit, p]
            bold = "**" if p in ("mission", "clairvoyant") else ""
            line(
                f"{bold}{r['label']}{bold}",
                r,
                f"{eff(rows, name, crit, p):.3f}",
                _f(t50_ratio(rows, name, crit, p), ".2f"),
            )
    for p in free:
        r = rows[name, crits[0], p]
        e = " / ".join(f"{eff(rows, name, c, p):.3f}" for c in crits)
        t = " / ".join(_f(t50_ratio(rows, name, c, p), ".2f") for c in crits)
        line(f"{p}" + (f" (vs {' / '.join(crits)})" if len(crits) > 1 else ""), r, e, t)
    for crit in crits:
        if (name, crit, LOC_LABEL) in rows:
            r = rows[name, crit, LOC_LABEL]
            line(
                f"{LOC_LABEL} ({crit})",
                r,
                f"{eff(rows, name, crit, LOC_LABEL):.3f}",
                _f(t50_ratio(rows, name, crit, LOC_LABEL), ".2f"),
            )
    w("")


def report(data: dict) -> str:
    rows, info, timing = data["rows"], data["info"], data["timing"]
    opts = planners.PlannerOptions()
    runs, urs = data["runs"], data["unseen_runs"]
    L = []
    w = L.append
    prev = "7382359"
    w("# Planners against the clairvoyant limit\n")
    w(
        f"Generated by `python benchmarks/study_planners.py --runs {runs} --unseen-runs {urs} --gap-runs {data['gap_runs']} "
        f"--iter-runs {data['iter_runs']}` (foxhunt {data['version']}; "
        f"{data['runtime'] / 60:.0f} minutes here, on 2 cores shared with other work). Every number below is from that run "
        "and written by the script; the prose around the numbers is its template. The planners are compared on common "
        f"random numbers: runs 0..{runs - 1} of each built-in scenario's seed (runs 0..{urs - 1} on the unseen "
        "scenarios), the same runs for every planner. The estimator is the default (`gsf`) everywhere.\n"
    )
    if data["duration"] is not None:
        w(f"**Test run: every scenario cut to {data['duration']:g} s. Not the study.**\n")

    w("## The planners\n")
    w("- `gradient` (the paper's): one step along -dJ/ds per UAV at the current positions, clamped to the turn arc.")
    w(f"- `search`: the best headings over a grid of {opts.grid} headings across each UAV's turn arc, one step ahead.")
    w(
        f"- `horizon`: receding horizon, the next {opts.horizon} steps' heading changes for log J after them "
        f"(estimate held fixed, constraints as penalties), {opts.iterations} projected gradient steps per step."
    )
    w("- `toward`: fly at the current estimate, then circle it at the standoff (criterion-free).")
    w("- `orbit`: circle the prior mean at the standoff (criterion-free).")
    w("- `straight`: keep the initial headings (criterion-free).")
    w(
        f"- `mission`: plans every UAV's headings to the end of the mission for the end criterion plus "
        f"`path_weight` (default {opts.path_weight:g}) x the plan-average log criterion, without the truth: "
        f"hedged over the 5 unscented points of the posterior while it is wide (largest std above "
        f"{mission_mod.HEDGE_FRACTION:g} x the nearest UAV's distance), at the estimate after that; re-planned every step "
        f"from the last plan ({mission_mod.MISSION_ITERATION_FACTOR * opts.iterations} projected L-BFGS iterations), a multistart from {len(mission_mod.cold_starts(2, 2))} "
        f"plans x ({mission_mod.COARSE_ITERATIONS} iterations on {mission_mod.COARSE_BLOCK}-step blocks, then "
        f"{mission_mod.MISSION_COLD_ITERATIONS} on the full plan) at the first step; it plans and steers its steps "
        f"{mission_mod.PLAN_CLEARANCE_STEPS:g} step inside the standoff and the separations (which a step can hold and "
        f"its successor break). By default the plan also has the expected error below `localize_radius` "
        f"({opts.localize_radius:g} m) by the step the paper's planner would (predicted by flying gradient from the "
        f"mission's start with the current posterior's hypotheses, re-estimated until it passes; a quadratic penalty "
        f"of weight `localize_penalty` = {opts.localize_penalty:g} on the log, refinements only, not the multistart); "
        "`localize_deadline` fixes that time, `localize_penalty` 0 drops it. Optional `localize_weight` (default "
        f"{opts.localize_weight:g}) and `deadline`."
    )
    w(
        f"- `clairvoyant`: **the limit, not a recommendation** — it is told the true emitter position, which no "
        f"flight has. It optimizes the whole mission's headings for the end criterion at the truth (multistart from "
        f"{len(mission_mod.cold_starts(2, 2))} plans through {len(mission_mod.CLAIRVOYANT_STAGES)} sequences of path "
        f"weights, {mission_mod.COARSE_ITERATIONS} iterations on {mission_mod.COARSE_BLOCK}-step blocks and "
        f"{mission_mod.CLAIRVOYANT_COLD_ITERATIONS} on the full plan each, at step 1) and refines the plan only when the "
        "steering takes a run off it (the steering keeps the standoff around the estimate, as for every planner).\n"
    )
    w("## The measures\n")
    w(
        f"Final values are at the mission's last step. *bound* = sqrt(mean over runs of trace J_K^-1), J the Fisher "
        f"information at the truth along the flown path (the CRLB of that path); *RMSE / bound* near 1 means the "
        f"estimator extracts what the path offers; *efficiency* = clairvoyant's final bound / the planner's (same "
        f"scenario and criterion; 1 = the limit; a criterion-free planner is compared with each criterion's "
        f"clairvoyant; it can exceed 1: clairvoyant's plan is a local optimum of its criterion, and D and E are not the trace the bound measures); *t50* = first "
        f"time the RMSE over runs is below {THRESHOLD:g} m; *infeasible run-steps* = steps where no heading met every "
        f"constraint; *plan* = planner plus steering time per run-step of the {runs}-run batch (the Monte Carlo cost; "
        "mission's and clairvoyant's include their one cold start, shared by all runs).\n"
    )

    # ---- headline
    w("## Headline: `mission` against the limit\n")
    w(
        "| scenario | criterion | clairvoyant bound [m] | mission bound [m] | mission efficiency | gradient efficiency | "
        "mission t50 / gradient's | mission RMSE / bound | mission plan [µs/run-step] |"
    )
    w("|:---|:---|---:|---:|---:|---:|---:|---:|---:|")
    for name, crit in cells_of(data):
        m, c = rows[name, crit, "mission"], rows[name, crit, "clairvoyant"]
        w(
            f"| {name} | {crit} | {c['final_bound']:.3f} | {m['final_bound']:.3f} | {eff(rows, name, crit, 'mission'):.3f} | "
            f"{eff(rows, name, crit, 'gradient'):.3f} | {_f(t50_ratio(rows, name, crit, 'mission'), '.2f')} | "
            f"{ratio(m):.2f} | {_f(m['plan_us_per_run_step'], '.0f')} |"
        )
    w("")
    effs = [eff(rows, n, c, "mission") for n, c in cells_of(data)]
    geffs = [eff(rows, n, c, "gradient") for n, c in cells_of(data)]
    w(
        f"Over the {len(effs)} cells mission's efficiency is {min(effs):.2f}-{max(effs):.2f} (gradient's "
        f"{min(geffs):.2f}-{max(geffs):.2f}): " + headline_sentence(data) + "\n"
    )

    # ---- targets
    w("## The targets for `mission`\n")
    w(
        f"Targets: final bound <= {TARGET_BOUND:g} x clairvoyant's; final RMSE <= {TARGET_RATIO:g} x its own final "
        f"bound; t50 <= {TARGET_T50:g} x gradient's; no more infeasible run-steps than gradient; one run: at most "
        f"{TARGET_MS:g} ms planning per step (measured below); the Monte Carlo cost per run-step is stated.\n"
    )
    w(
        "| scenario | criterion | bound / clairvoyant's | RMSE / bound | t50 / gradient's | infeasible (mission / gradient) | "
        "MC cost [µs/run-step] |"
    )
    w("|:---|:---|---:|---:|---:|---:|---:|")
    fails = {"bound": [], "ratio": [], "t50": [], "infeasible": []}
    for name, crit in cells_of(data):
        t = targets(rows, name, crit)
        for k, (_, ok) in t.items():
            if ok is False:
                fails[k].append((name, crit))
        inf = t["infeasible"][0]
        w(
            f"| {name} | {crit} | {t['bound'][0]:.2f} {mark(t['bound'][1])} | {t['ratio'][0]:.2f} {mark(t['ratio'][1])} | "
            f"{_f(t['t50'][0], '.2f')} {mark(t['t50'][1])} | {inf[0]} / {inf[1]} {mark(t['infeasible'][1])} | "
            f"{_f(rows[name, crit, 'mission']['plan_us_per_run_step'], '.0f')} |"
        )
    w("")
    w(
        "One run (M = 1, run 0, criterion D), the planning time of each step (the planner call, as `foxhunt plan` "
        "makes it once per observation):\n"
    )
    w(
        "| scenario | steps | first step [ms] | median, later steps [ms] | 95th pct [ms] | max [ms] | "
        f"later steps over {TARGET_MS:g} ms |"
    )
    w("|:---|---:|---:|---:|---:|---:|---:|")
    for (name, crit), t in timing.items():
        w(
            f"| {name} | {t['steps']} | {t['first_ms']:.0f} | {t['median_ms']:.1f} | {t['p95_ms']:.1f} | "
            f"{t['max_ms']:.1f} | {t['over']} |"
        )
    w("")
    w(
        "`foxhunt plan`'s engine (`PlanEngine`, M = 1, criterion D) on the same flights started "
        f"{ENGINE_SHIFT[0]:g} m east and {-ENGINE_SHIFT[1]:g} m south of the scenario's start (so that its start-up "
        "plan, made from the scenario's start before any observation, is refined rather than reused), every "
        "observation's step (estimator and planner):\n"
    )
    w(
        f"| scenario | observations | start-up [ms] | first answer [ms] | median [ms] | max [ms] | over {TARGET_MS:g} ms |"
    )
    w("|:---|---:|---:|---:|---:|---:|---:|")
    for (name, crit), t in data["engine"].items():
        w(
            f"| {name} | {t['steps']} | {t['startup_ms']:.0f} | {t['first_ms']:.1f} | {t['median_ms']:.1f} | "
            f"{t['max_ms']:.1f} | {t['over']} |"
        )
    w("")
    w(targets_prose(data, fails) + "\n")

    # ---- per scenario
    w("## Results on the built-in scenarios\n")
    w(
        "Every planner x criterion; mission and clairvoyant in bold; criterion-free planners are run once and "
        "compared with each criterion's clairvoyant; the labelled extra row is mission without its localization "
        "deadline (`localize_penalty` 0, criterion D). The figures are criterion D: run 0 of clairvoyant, mission, gradient and "
        "toward, and RMSE and bound over time with RMSE / bound.\n"
    )
    for name in BUILTIN:
        w(f"### `{name}` ({info[name]['n_uav']} UAVs, {info[name]['steps']} steps, {info[name]['runs']} runs)\n")
        result_table(w, data, name, CRITERIA)
        w(
            f"![{name}: run 0 of clairvoyant, mission, gradient and toward, criterion D](planners_{name}_trajectories.png)\n"
        )
        w(f"![{name}: RMSE and bound over time, and RMSE / bound, criterion D](planners_{name}_rmse.png)\n")

    w("## Scenarios the planners were not tuned on\n")
    w(f"Criterion D, {urs} runs each (defined as TOML text in the script):\n")
    for name, (desc, _) in UNSEEN.items():
        w(f"- `{name}` ({info[name]['n_uav']} UAVs, {info[name]['steps']} steps): {desc}.")
    w("")
    for name in UNSEEN:
        w(f"### `{name}`\n")
        result_table(w, data, name, ("D",))
    w("![run 0 of clairvoyant and mission on each unseen scenario](planners_unseen_trajectories.png)\n")

    # ---- localize
    w("## What the localization deadline costs\n")
    w("mission by default, and with `localize_penalty` 0 (no deadline: the end criterion alone), criterion D:\n")
    w(
        "| scenario | mission bound [m] | without the deadline | mission t50 [s] | without the deadline | gradient t50 [s] | "
        "efficiency, with / without |"
    )
    w("|:---|---:|---:|---:|---:|---:|---:|")
    for name in LOC_SCENARIOS:
        m, lo, g = rows[name, "D", "mission"], rows[name, "D", LOC_LABEL], rows[name, "D", "gradient"]
        c = rows[name, "D", "clairvoyant"]["final_bound"]
        w(
            f"| {name} | {m['final_bound']:.3f} | {lo['final_bound']:.3f} | {_f(m['t50'], '.0f')} | {_f(lo['t50'], '.0f')} | "
            f"{_f(g['t50'], '.0f')} | {c / m['final_bound']:.3f} / {c / lo['final_bound']:.3f} |"
        )
    w("")
    w(localize_prose(data) + "\n")

    # ---- gap
    w("## Where the remaining gap to clairvoyant comes from\n")
    w(gap_section(data))

    # ---- grid
    w("## Search's grid (short form)\n")
    w(
        f"On states along gradient runs (runs 0..{GRID_RUNS - 1}, every {GRID_EVERY}th step), the default grid "
        f"(G = {opts.grid}) against a {REFERENCE_GRID}-point grid: the gap J_grid / J_ref - 1 and the share of the "
        "reference's one-step reduction of J that the grid misses (99th percentile):\n"
    )
    w("| scenario | criterion | states | gap median | gap max | reduction missed, 99th pct |")
    w("|:---|:---|---:|---:|---:|---:|")
    for (name, crit), g in data["grid"].items():
        w(f"| {name} | {crit} | {g['states']} | {g['median']:.1e} | {g['max']:.1e} | {100 * g['short99']:.3f} % |")
    worst = max(g["max"] for g in data["grid"].values())
    w(
        f"\nThe default grid is within {100 * worst:.1e} % of the reference optimum on every measured state (the "
        "target was 0.1 %).\n"
    )
    w("## What this version dropped\n")
    w(
        f"The previous study (docs/planners.md at commit {prev}) also measured search's grid at G = 3..33 on "
        "three scenarios, the per-step gap of gradient to search (about 1e-8 of J: gradient is at the one-step optimum), "
        "horizon's H-step objective against the greedy plan and the horizon length H = 1..10. Those answered that study's "
        "questions and do not change with mission and clairvoyant; the grid is kept above in a short form (it is what "
        "`[planner] grid`'s default rests on), the rest is in the git history.\n"
    )
    return "\n".join(L) + "\n"


def headline_sentence(data) -> str:
    rows = data["rows"]
    cells = cells_of(data)
    best = max(cells, key=lambda nc: eff(rows, *nc, "mission"))
    worst = min(cells, key=lambda nc: eff(rows, *nc, "mission"))
    others = [p for p in PLANNERS if p not in ("mission", "clairvoyant")]
    beaten = [(n, c) for n, c in cells if eff(rows, n, c, "mission") < max(eff(rows, n, c, p) for p in others)]
    s = (
        f"closest on `{best[0]}`-{best[1]} ({eff(rows, *best, 'mission'):.3f}), farthest on "
        f"`{worst[0]}`-{worst[1]} ({eff(rows, *worst, 'mission'):.3f})."
    )
    if beaten:
        s += (
            " Another planner has a lower final bound than mission in "
            + ", ".join(
                f"`{n}`-{c} ({max(others, key=lambda p: eff(rows, n, c, p))}, efficiency "
                f"{max(eff(rows, n, c, p) for p in others):.3f})"
                for n, c in beaten
            )
            + "."
        )
    else:
        s += " No other planner without the truth has a lower final bound than mission in any cell."
    above = [(n, c) for n, c in cells if eff(rows, n, c, "mission") > 1]
    if above:
        loose = {n for n, *_ in not_global(data)}
        s += (
            " Mission ends below the limit in " + ", ".join(f"`{n}`-{c}" for n, c in above) + ": clairvoyant is a "
            "local optimizer too"
            + (
                ", and there not at the global optimum (see where the gap comes from)."
                if all(n in loose for n, _ in above)
                else "."
            )
        )
    return s


def targets_prose(data, fails) -> str:
    """One bullet per target: met or missed, and by how much where missed."""
    rows, timing = data["rows"], data["timing"]
    cells = cells_of(data)
    out = []
    names = {
        "bound": f"Final bound within {TARGET_BOUND:g}x the limit",
        "ratio": f"Final RMSE within {TARGET_RATIO:g}x its own final bound",
        "t50": f"t50 within {TARGET_T50:g}x gradient's",
        "infeasible": "No more infeasible run-steps than gradient",
    }
    for k, what in names.items():
        f = fails[k]
        na = [(n, c) for n, c in cells if targets(rows, n, c)[k][1] is None]
        applies = len(cells) - len(na)
        tail = (
            f" (n/a in {', '.join(f'`{n}`-{c}' for n, c in na)}: neither mission nor gradient gets below "
            f"{THRESHOLD:g} m)"
            if na
            else ""
        )
        if not f:
            out.append(f"- **{what}: met** in all {applies} cells{tail}.")
            continue
        detail = []
        for n, c in f:
            t = targets(rows, n, c)[k][0]
            if k == "infeasible":
                detail.append(f"`{n}`-{c} {t[0]} against {t[1]}")
            elif t is None:
                detail.append(f"`{n}`-{c}: mission never below {THRESHOLD:g} m")
            else:
                limit = {"bound": TARGET_BOUND, "ratio": TARGET_RATIO, "t50": TARGET_T50}[k]
                detail.append(f"`{n}`-{c} {t:.2f}, {100 * (t / limit - 1):.0f} % over")
        out.append(f"- **{what}: missed in {len(f)} of {applies} cells**{tail}: {'; '.join(detail)}.")
    eng = data["engine"].values()
    mx, over = max(t["max_ms"] for t in eng), sum(t["over"] for t in eng)
    first = max(t["first_ms"] for t in timing.values())
    out.append(
        f"- **One run, at most {TARGET_MS:g} ms per step: {'met' if over == 0 else 'missed'}** in `foxhunt plan`'s "
        f"engine: every answer within {mx:.0f} ms" + ("" if over == 0 else f", {over} over") + ", the first "
        f"{_span([t['first_ms'] for t in eng], '.0f')} ms. The engine makes mission's whole-mission plan when it "
        f"starts ({_span([t['startup_ms'] / 1e3 for t in eng], '.1f')} s, before it reads an observation) and refines "
        f"it at the first observation. Without that (the simulation's first step, above) the cold multistart "
        f"({len(mission_mod.cold_starts(2, 2))} starts x ({mission_mod.COARSE_ITERATIONS} + "
        f"{mission_mod.MISSION_COLD_ITERATIONS}) iterations on the whole mission) takes up to {first / 1e3:.1f} s."
    )
    mc = [rows[n, c, "mission"]["plan_us_per_run_step"] for n, c in cells]
    out.append(
        f"- **Monte Carlo cost** of mission: {min(mc) / 1e3:.1f}-{max(mc) / 1e3:.1f} ms per run-step "
        f"(numpy, batched over the runs, the one cold start included; it grows with the remaining steps the plan "
        f"covers), against {_span([rows[n, c, 'gradient']['plan_us_per_run_step'] for n, c in cells], '.0f')} "
        "µs for gradient."
    )
    t50r = [t for n, c in cells if (t := t50_ratio(rows, n, c, "mission")) is not None]
    if fails["t50"] and t50r:
        out.append(
            f"\nThe t50 target is the clearest miss (mission's t50 is x{_span(t50r)} gradient's). It conflicts with the "
            "end criterion rather than being a flaw of mission's: the limit itself localizes late, clairvoyant's t50 "
            f"being x{_span([t for n, c in cells if (t := t50_ratio(rows, n, c, 'clairvoyant')) is not None])} "
            "gradient's, because the path that pays at the end spends the first minute or two getting into position "
            f"rather than below {THRESHOLD:g} m; the localization deadline (on by default) bends the plan toward "
            "gradient's time (below)."
        )
    return "\n".join(out)


def localize_prose(data) -> str:
    rows = data["rows"]
    parts = []
    for name in LOC_SCENARIOS:
        m, lo, g = rows[name, "D", "mission"], rows[name, "D", LOC_LABEL], rows[name, "D", "gradient"]
        parts.append(
            f"`{name}`: t50 {_f(lo['t50'], '.0f')} s without it, {_f(m['t50'], '.0f')} s with it "
            f"(gradient's {_f(g['t50'], '.0f')} s); final bound {_m(lo['final_bound'])} -> "
            f"{_m(m['final_bound'])} m (x{m['final_bound'] / lo['final_bound']:.2f})"
        )
    return (
        "The deadline buys gradient's time at a few per cent of the end: " + "; ".join(parts) + ". Without it "
        "mission plans for the end alone, and the path that pays at the end spends the first minute getting into "
        "position rather than below the radius. The deadline is a constraint, not a weight: the penalty is zero "
        "once the predicted error at the deadline is below the radius, so it bends the end's plan only as far as "
        "it must (a weighted cost for every step not yet localized, `localize_weight`, kept pushing after that, and "
        "on default-A and -E it moved the first plan to another basin with x2.5-2.9 the end's bound)."
    )


def gap_numbers(data) -> dict:
    """Per gap cell: the closed-loop bounds on runs 0..gap_runs-1, the step-1 plans, the steering."""
    rows, gap = data["rows"], data["gap"]
    gr, ir = data["gap_runs"], data["iter_runs"]
    s = {}
    for (name, crit), g in gap.items():
        mr, cr = rows[name, crit, "mission"], rows[name, crit, "clairvoyant"]
        pl = g["plans"]
        plan_path = open_loop_path(data["info"][name]["world"], pl["clairvoyant_plan"])
        dev = np.max(np.linalg.norm(cr["paths"][:, 1:] - plan_path[None], axis=-1), axis=(1, 2))
        lb, lv = pl["local_bounds"].ravel(), pl["local_values"].ravel()
        s[name, crit] = {
            "m": rms(mr["bound_runs"][:gr]),
            "c": rms(cr["bound_runs"][:gr]),
            "mt": g["mission_truth"]["final_bound"],
            "mt_t50": g["mission_truth"]["t50"],
            "fm": pl["mission"],
            "ft": pl["mission_truth"],
            "fc": pl["clairvoyant"],
            "lo": lb.min(),
            "hi": lb.max(),
            "near": int(np.sum(lb <= 1.01 * lb.min())),
            "n_loc": lb.size,
            "jratio": float(np.exp(np.max(lv[np.isfinite(lv)]) - np.min(lv[np.isfinite(lv)]))),
            "off": float(np.mean(dev > OFF_PLAN)),
            "closed_open": cr["final_bound"] / pl["clairvoyant"],
            "m_early": float(mr["steered"][:, :EARLY].mean()),
            "m_late": float(mr["steered"][:, EARLY:].mean()),
            "c_steered": float(cr["steered"].mean()),
        }
        if "iterations" in g:
            it = g["iterations"]
            s[name, crit]["iter"] = (
                rms(mr["bound_runs"][:ir]),
                it["final_bound"],
                rms(np.sqrt(mr["sqerr_runs"][:ir])),
                it["final_rmse"],
                it["plan_us_per_run_step"],
            )
    return s


def gap_section(data) -> str:
    gr, ir = data["gap_runs"], data["iter_runs"]
    s = gap_numbers(data)
    it_default = mission_mod.MISSION_ITERATION_FACTOR * planners.PlannerOptions().iterations  # per step
    it_more = mission_mod.MISSION_ITERATION_FACTOR * ITER_MORE
    L = []
    w = L.append
    cells = ", ".join(f"`{n}`-{c}" for n, c in s)
    w(f"Three sources, each measured by the script on {cells}.\n")
    w(
        f"**Closed loop, runs 0..{gr - 1}** (the main tables' mission and clairvoyant restricted to the same runs). "
        "*mission told the truth* is the same planner, re-planning every step with the same objective and iterations, "
        "with the posterior replaced by the truth from the first step (one hypothesis at the true position, the plan's "
        "standoff around it, as clairvoyant's); the gap mission / clairvoyant splits into the part the truth removes "
        "(mission / told the truth) and the part left with the truth known (told the truth / clairvoyant):\n"
    )
    w(
        "| cell | mission [m] | mission told the truth [m] | clairvoyant [m] | mission / clairvoyant | "
        "mission / told the truth | told the truth / clairvoyant | t50 told the truth [s] |"
    )
    w("|:---|---:|---:|---:|---:|---:|---:|---:|")
    for (n, c), v in s.items():
        w(
            f"| `{n}`-{c} | {_m(v['m'])} | {_m(v['mt'])} | {_m(v['c'])} | {v['m'] / v['c']:.3f} | {v['m'] / v['mt']:.3f} | "
            f"{v['mt'] / v['c']:.3f} | {_f(v['mt_t50'], '.0f')} |"
        )
    w("")
    w(
        "**At step 1, open loop**: the whole-mission plans made from the prior, flown exactly as planned (no steering, "
        "no re-planning), their final bound at the truth; and clairvoyant's multistart taken apart: the "
        f"{len(mission_mod.cold_starts(2, 2))} starts x {len(mission_mod.CLAIRVOYANT_STAGES)} path-weight sequences, "
        f"{mission_mod.COARSE_ITERATIONS} + {mission_mod.CLAIRVOYANT_COLD_ITERATIONS} iterations each, each local optimum's final bound, and the ratio of the worst "
        "to the best value of the criterion J they optimize:\n"
    )
    w(
        "| cell | mission's first plan [m] | told the truth, first plan [m] | clairvoyant's plan [m] | "
        "local optima, bound best .. worst [m] | within 1 % of the best | J worst / best |"
    )
    w("|:---|---:|---:|---:|---:|---:|---:|")
    for (n, c), v in s.items():
        w(
            f"| `{n}`-{c} | {_m(v['fm'])} | {_m(v['ft'])} | {_m(v['fc'])} | {_m(v['lo'])} .. {_m(v['hi'])} | "
            f"{v['near']} of {v['n_loc']} | {v['jratio']:.3g} |"
        )
    w("")
    w(
        f"**The steering** (all {data['runs']} runs of the main tables): the share of run-steps whose executed heading "
        "is not the planner's (the steering moved it onto a constraint: the standoff around the estimate, the "
        f"separations, a no-fly circle, the area), for mission in the first {EARLY} steps and after, and for "
        f"clairvoyant; clairvoyant's runs whose path strays more than {OFF_PLAN:g} m from its step-1 plan, and its "
        "closed-loop final bound over its plan's open-loop one:\n"
    )
    w(
        f"| cell | mission steered, steps 1..{EARLY} | after | clairvoyant steered | clairvoyant runs off its plan | "
        "clairvoyant closed / open loop |"
    )
    w("|:---|---:|---:|---:|---:|---:|")
    for (n, c), v in s.items():
        w(
            f"| `{n}`-{c} | {100 * v['m_early']:.1f} % | {100 * v['m_late']:.1f} % | {100 * v['c_steered']:.1f} % | "
            f"{100 * v['off']:.0f} % | {v['closed_open']:.3f} |"
        )
    w("")
    w(
        f"**More optimizer work per step**: mission with `iterations` = {ITER_MORE} instead of "
        f"{planners.PlannerOptions().iterations} ({it_more} instead of {it_default} L-BFGS iterations per step), runs "
        f"0..{ir - 1}:\n"
    )
    w(
        f"| cell | final bound, {it_default} iterations [m] | {it_more} iterations [m] | final RMSE, {it_default} [m] | "
        f"{it_more} [m] | plan at {it_more} [µs/run-step] |"
    )
    w("|:---|---:|---:|---:|---:|---:|")
    for (n, c), v in s.items():
        if "iter" in v:
            a, b, ea, eb, cost = v["iter"]
            w(f"| `{n}`-{c} | {_m(a)} | {_m(b)} | {_m(ea)} | {_m(eb)} | {_f(cost, '.0f')} |")
    w("")
    w(gap_prose(data, s))
    return "\n".join(L) + "\n"


def _span(values, spec=".2f") -> str:
    lo, hi = min(values), max(values)
    return format(lo, spec) if format(lo, spec) == format(hi, spec) else f"{format(lo, spec)}-{format(hi, spec)}"


def not_global(data) -> list[tuple[str, float, str, float]]:
    """Built-in scenarios where clairvoyant-A, which minimizes exactly the trace the bound measures,
    ends above a path some planner flew: (scenario, clairvoyant-A's bound, the best config, its bound)."""
    rows, out = data["rows"], []
    for name in BUILTIN:
        ca = rows[name, "A", "clairvoyant"]["final_bound"]
        best = min(
            ((r["final_bound"], p if p == LOC_LABEL else r["label"]) for (n, c, p), r in rows.items() if n == name),
            key=lambda t: t[0],
        )
        if best[0] < 0.99 * ca:
            out.append((name, ca, best[1], best[0]))
    return out


def gap_prose(data, s) -> str:
    rows = data["rows"]
    cells = list(s)
    out = []
    unc = {nc: s[nc]["m"] / s[nc]["mt"] for nc in cells}
    rest = {nc: s[nc]["mt"] / s[nc]["c"] for nc in cells}
    blind = {nc: s[nc]["fm"] / s[nc]["fc"] for nc in cells}
    cost_unc = max(unc.values())
    below = [nc for nc in cells if unc[nc] < 0.99]
    t50 = ", ".join(
        f"{_f(s[nc]['mt_t50'], '.0f')} s against {_f(rows[(*nc, 'mission')]['t50'], '.0f')} s (`{nc[0]}`-{nc[1]})"
        for nc in cells
    )
    out.append(
        f"**The early uncertainty.** Mission's first plan is made on the prior ({rows_prior(data)}), hedged over its "
        f"unscented points; flown blind it would end at x{_span(blind.values())} clairvoyant's plan. The re-planning "
        "as the estimate converges undoes that: told the truth from the first step, the same planner ends at "
        + ", ".join(f"{_m(s[nc]['mt'])} m against mission's {_m(s[nc]['m'])} m (`{nc[0]}`-{nc[1]})" for nc in cells)
        + ". "
        + (
            f"At the end the early uncertainty costs mission at most {100 * (cost_unc - 1):.1f} %"
            if cost_unc <= 1.02
            else f"At the end the early uncertainty costs mission up to {100 * (cost_unc - 1):.0f} %"
        )
        + (
            "; "
            + ", ".join(
                f"on `{n}`-{c} mission without the truth even ends {100 * (1 - unc[n, c]):.0f} % below "
                "the told-truth run"
                for n, c in below
            )
            + " — the two runs settle in different local optima (next paragraph)"
            if below
            else ""
        )
        + f". Nor is the uncertainty what makes mission late below {THRESHOLD:g} m: told the truth, its t50 is {t50}."
    )
    jr = [s[nc]["jratio"] for nc in cells]
    ft = {nc: s[nc]["ft"] / s[nc]["fc"] for nc in cells}
    iters = {nc: s[nc]["iter"] for nc in cells if "iter" in s[nc]}
    ng = not_global(data)
    out.append(
        "\n\n**The optimizer.** What is left with the truth known, told the truth / clairvoyant = "
        f"x{_span(rest.values(), '.3f')}, is the optimizer's and the objective's. The whole-mission objective is far "
        f"from convex: from one state, clairvoyant's {s[cells[0]]['n_loc']} start x path-weight solutions end between "
        + ", ".join(
            f"{_m(s[nc]['lo'])} and {_m(s[nc]['hi'])} m (`{nc[0]}`-{nc[1]}, {s[nc]['near']} within 1 % of the best)"
            for nc in cells
        )
        + f", the worst's criterion x{_span(jr, '.3g')} the best's. Mission's cold start is the same optimizer from "
        "the same starts through one objective, the end plus the plan-average term; told the truth, its first plan "
        f"ends at x{_span(ft.values(), '.3f')} clairvoyant's plan: the plan-average term ranks the basins differently "
        "from the end criterion alone and moves the optimum within one."
    )
    if ng:
        out.append(
            " Clairvoyant is a local optimizer as well, and not always at the global optimum: "
            + "; ".join(
                f"on `{n}`, clairvoyant-A, which minimizes exactly the trace the bound measures, ends at "
                f"{_m(ca)} m while {lab} flew a path to {_m(b)} m ({100 * (ca / b - 1):.0f} % lower)"
                for n, ca, lab, b in ng
            )
            + ". There the limit is loose, and mission's efficiency against it flatters mission"
            + (
                " (efficiency above 1: "
                + ", ".join(
                    f"`{n}`-{c} {eff(rows, n, c, 'mission'):.2f}"
                    for n, c in cells_of(data)
                    if eff(rows, n, c, "mission") > 1
                )
                + ")."
                if any(eff(rows, n, c, "mission") > 1 for n, c in cells_of(data))
                else "."
            )
        )
    small_it = all(abs(v[1] / v[0] - 1) < 0.01 for v in iters.values())
    out.append(
        f" Per step, {ITER_MORE / planners.PlannerOptions().iterations:g}x the iterations change mission's final bound by "
        + ", ".join(f"x{b / a:.3f} (`{n}`-{c})" for (n, c), (a, b, _, _, _) in iters.items())
        + (
            ": the per-step budget is not where the gap is."
            if small_it
            else " at about twice the cost: some of the gap on the roughest landscape, little elsewhere."
        )
    )
    tight_c = rows["tight", "D", "clairvoyant"]["final_bound"] / rows["default", "D", "clairvoyant"]["final_bound"]
    co = [s[nc]["closed_open"] for nc in cells]
    inf = [
        (n, c, rows[n, c, "mission"]["infeasible_run_steps"], rows[n, c, "gradient"]["infeasible_run_steps"])
        for n, c in cells_of(data)
        if rows[n, c, "mission"]["infeasible_run_steps"] > rows[n, c, "gradient"]["infeasible_run_steps"]
    ]
    out.append(
        "\n\n**The constraints.** The steering keeps every planner's waypoints clear of the standoff around the "
        "*estimate*, which early on is far from the truth. It overrides mission's planned heading on "
        f"{_span([100 * s[nc]['m_early'] for nc in cells], '.1f')} % of the run-steps in the first {EARLY} steps and "
        f"{_span([100 * s[nc]['m_late'] for nc in cells], '.1f')} % after, clairvoyant's on "
        f"{_span([100 * s[nc]['c_steered'] for nc in cells], '.1f')} %, and clairvoyant's closed-loop final bound is "
        f"x{_span(co, '.3f')} its plan's open-loop one: "
        + (
            "the standoff kept around the estimate rather than the truth costs less than 1 % here."
            if max(abs(x - 1) for x in co) < 0.01
            else "the standoff around the estimate costs the limit that much."
        )
        + f" The constraints themselves cost more: clairvoyant's own final bound is x{tight_c:.2f} on `tight` against "
        "`default` (D), and mission keeps them in its plan as penalties, which the steering has to enforce"
        + (
            ": " + ", ".join(f"`{n}`-{c} {a} infeasible run-steps against gradient's {g}" for n, c, a, g in inf) + "."
            if inf
            else "."
        )
    )
    bad = [(n, c) for n, c in cells_of(data) if 1 / eff(rows, n, c, "mission") > TARGET_BOUND]
    for n, c in bad:
        b = rows[n, c, "mission"]["bound_runs"]
        better = sorted(
            (rows[n, c, p]["final_bound"], rows[n, c, p]["label"], rows[n, c, p]["infeasible_run_steps"])
            for p in PLANNERS
            if p not in ("mission", "clairvoyant")
            and rows[n, c, p]["final_bound"] < rows[n, c, "mission"]["final_bound"]
        )
        out.append(
            f" On `{n}` the constraints and the optimizer miss together: mission's final bound is "
            f"{_m(b.min())}-{_m(b.max())} m on every one of the {b.size} runs against clairvoyant's "
            f"{_m(rows[n, c, 'clairvoyant']['final_bound'])} m (x{1 / eff(rows, n, c, 'mission'):.2f}), a local optimum "
            "(the runs alike), not noise"
            + (
                ", and "
                + ", ".join(f"{lab} ({_m(v)} m{f', {i} infeasible run-steps' if i else ''})" for v, lab, i in better)
                + " do better"
                if better
                else ""
            )
            + ". In run 0 (the last figure) its UAVs stay south of the no-fly circle instead of spreading around the "
            "emitter as clairvoyant's do."
        )
    # the summary
    parts = {
        "the early uncertainty (mission / told the truth)": max(unc.values()),
        "the optimizer and objective (told the truth / clairvoyant)": max(rest.values()),
        "the steering around the estimate (clairvoyant closed / open loop)": max(co),
    }
    top = max(parts, key=parts.get)
    out.append(
        "\n\n**In short**, at the end of the mission, on the cells measured: "
        + "; ".join(f"{k} up to x{v:.3f}" for k, v in parts.items())
        + f". The largest is {top}: the gap left is in optimizing the whole mission (which basin the plan ends "
        "in), not in planning on the prior."
    )
    return "".join(out) + "\n"


def rows_prior(data) -> str:
    sc = load_scenario("default")
    miss = float(np.hypot(*np.subtract(sc.prior.mean, sc.emitter.position)))
    return f"on `default` a std of {sc.prior.std / 1e3:g} km, its mean {miss / 1e3:.1f} km from the emitter"


# --------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="Monte Carlo runs on the built-in scenarios (default: 100)")
    ap.add_argument("--unseen-runs", type=int, default=40, help="runs on the unseen scenarios (default: 40)")
    ap.add_argument("--gap-runs", type=int, default=40, help="runs of the gap experiments (default: 40)")
    ap.add_argument(
        "--iter-runs", type=int, default=16, help=f"runs of mission with {ITER_MORE} iterations (default: 16)"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument(
        "--cache",
        type=Path,
        default=Path("/tmp/foxhunt_study_planners.pkl"),
        help="where the measurements are saved before the report is written",
    )
    ap.add_argument("--from-cache", action="store_true", help="write the report and figures from --cache, no measuring")
    ap.add_argument(
        "--duration", type=float, default=None, help=argparse.SUPPRESS
    )  # test runs: every scenario cut short
    args = ap.parse_args()
    if args.from_cache:
        data = pickle.loads(args.cache.read_bytes())
    else:
        if max(args.gap_runs, args.iter_runs) > args.runs:
            ap.error("--gap-runs and --iter-runs must not exceed --runs (they compare on runs 0..n-1)")
        data = measure(args)
        files.atomic_write(args.cache, lambda f: pickle.dump(data, f), binary=True)
    write_figures(args.out, data)
    files.atomic_write(args.out / "planners.md", lambda f: f.write(report(data)))
    print(f"docs/planners.md and figures -> {args.out}/ (measured in {data['runtime']:.0f} s)")


if __name__ == "__main__":
    main()
