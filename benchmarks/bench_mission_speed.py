"""mission's Monte Carlo cost, today's planner against main's, side by side in one process.

    python benchmarks/bench_mission_speed.py [--runs 50] [--cells default-D,tight-A] [--ref main]

Main's planner is main's src/foxhunt/planning/mission.py read with `git show <ref>:...` and
registered as `mission@ref` (and `clairvoyant@ref`), with main's plan penalty (planners.py's, read
the same way) and this tree's motion, criteria and models (unchanged by the speed-up). Every cell of docs/planners.md (the
built-in default, tight, three_uav with D, A, E and the four unseen scenarios with D, from
benchmarks/study_planners.py) runs main's mission, this tree's, and gradient on the same runs
0..M-1 (common random numbers), the old and the new one after the other in each cell, so a
shared machine's load falls on both alike. Prints per cell: planning time per run-step (the
planner and its steering, as docs/planners.md's "plan"; wall time, and the process CPU time of
the whole simulation per run-step), the final bound of each and new / old, t50 of each and
new / gradient's, infeasible run-steps of each and gradient's. --json saves the rows.
--engine default,tight first times `foxhunt plan`'s engine (M = 1) with each: start-up, answers.
--old-json FILE takes main's rows from an earlier --json instead of running main's mission again
(its results are deterministic; its timing then comes from that earlier process, and the table
says so); --only-old runs main's mission alone (to make such a file).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import study_planners as sp  # benchmarks/ is not a package

from foxhunt.sim import simulate, study_row

CELLS = [f"{s}-{c}" for s in sp.BUILTIN for c in sp.CRITERIA] + [f"{s}-D" for s in sp.UNSEEN]
SOURCE = "src/foxhunt/planning/mission.py"
PLANNERS_SOURCE = "src/foxhunt/planning/planners.py"


def _module(name: str, src: str):
    """Import the source text src as module `name`."""
    path = Path(tempfile.mkdtemp()) / f"{name.rsplit('.', 1)[-1]}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def load_reference(ref: str) -> str:
    """Register `ref`'s mission and clairvoyant as 'mission@ref' and 'clairvoyant@ref', with `ref`'s
    plan penalty (planners._plan_penalty, which this tree made faster). -> the mission name."""

    def show(path: str) -> str:
        return subprocess.run(
            ["git", "show", f"{ref}:{path}"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout

    tag = "".join(ch if ch.isalnum() else "_" for ch in ref)
    _module(f"foxhunt.planning._planners_{tag}", show(PLANNERS_SOURCE))  # its planners register in its own table
    src = show(SOURCE)
    imp = "from foxhunt.planning.planners import PREPARED, PlanState, _plan_penalty, gradient, register_planner"
    assert imp in src, "the reference's mission.py imports otherwise: adapt load_reference"
    src = src.replace(
        imp,
        "from foxhunt.planning.planners import PREPARED, PlanState, gradient, register_planner\n"
        f"from foxhunt.planning._planners_{tag} import _plan_penalty",
    )
    for name in ("mission", "clairvoyant"):
        src = src.replace(f'@register_planner("{name}"', f'@register_planner("{name}@{ref}"')
    _module(f"foxhunt.planning._mission_{tag}", src)
    return f"mission@{ref}"


def run_cell(problem, planner: str, crit: str, runs: int) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    res = simulate(problem, planner, crit, range(runs))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    res.planner = planner
    row = study_row(res, problem, sp.THRESHOLD)
    return {
        "plan_us": row["plan_us_per_run_step"],
        "cpu_us": 1e6 * cpu / (runs * problem.steps),
        "wall_s": wall,
        "bound": row["final_bound"],
        "t50": row[sp.KEY],
        "infeasible": row["infeasible_run_steps"],
    }


def engine_timing(problem, planner: str, crit: str) -> dict:
    """study_planners.engine_timing for any planner: `foxhunt plan`'s engine (M = 1) on run 0 of
    gradient shifted by ENGINE_SHIFT, its start-up and every answer's time [ms]."""
    tr = simulate(problem, "gradient", crit, [0]).trajectories
    w = problem.world
    pos = tr.positions[0] + sp.ENGINE_SHIFT
    toa = sp.slant_ranges(w.truth[None], pos, w.fleet.altitude, w.emitter_altitude) / w.model.c
    toa[1:] += sp.toa_noise(problem, [0])[0]
    for mod in list(sys.modules.values()):  # every mission module's cold-start cache: a fresh start
        if getattr(mod, "_COLD_PLANS", None) is not None and mod.__name__.startswith("foxhunt.planning"):
            mod._COLD_PLANS.clear()
    t0 = time.perf_counter()
    engine = sp.plan_engine.PlanEngine(problem, planner, crit)
    start = time.perf_counter() - t0
    per = []
    for k in range(problem.steps + 1):
        obs = sp.plan_engine.Observation(pos[k], tr.headings[0, k], w.fleet.altitude, toa[k] if k else None)
        t0 = time.perf_counter()
        engine.step(obs)
        per.append(time.perf_counter() - t0)
    t = 1e3 * np.array(per)
    return {
        "startup_ms": 1e3 * start,
        "first_ms": float(t[0]),
        "median_ms": float(np.median(t[1:])),
        "max_ms": float(t.max()),
    }


def _ratio(a, b) -> str:
    return "-" if a is None or b is None else f"{a / b:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--cells", default=",".join(CELLS), help="scenario-criterion, comma separated")
    ap.add_argument("--ref", default="main", help="the git revision of the reference mission.py")
    ap.add_argument("--json", type=Path, help="save the rows here")
    ap.add_argument("--engine", default="", help="scenarios for `foxhunt plan`'s engine timing, comma separated")
    ap.add_argument("--engine-criterion", default="D")
    ap.add_argument("--old-json", type=Path, help="main's rows from an earlier --json (not run again)")
    ap.add_argument("--only-old", action="store_true", help="run main's mission alone (for --old-json)")
    args = ap.parse_args()
    old = load_reference(args.ref)
    if args.engine:
        print(f"# foxhunt plan's engine (M = 1, criterion {args.engine_criterion}); load average {os.getloadavg()}")
        print("| scenario | planner | start-up [ms] | first answer [ms] | median [ms] | max [ms] |")
        print("|:---|:---|---:|---:|---:|---:|")
        for scen in args.engine.split(","):
            for name in (old, "mission"):
                e = engine_timing(sp.problem_of(scen), name, args.engine_criterion)
                print(
                    f"| {scen} | {name} | {e['startup_ms']:.0f} | {e['first_ms']:.1f} | {e['median_ms']:.1f} "
                    f"| {e['max_ms']:.1f} |",
                    flush=True,
                )
        if not args.cells:
            return
    earlier = {r["cell"]: r["old"] for r in json.loads(args.old_json.read_text())} if args.old_json else {}
    print(f"# mission: {args.ref} against this tree, M = {args.runs}; load average at start {os.getloadavg()}")
    if earlier:
        print(f"# {args.ref}'s rows from {args.old_json} (an earlier process: its timing measured then)")
    head = (
        "| cell | plan old [µs/run-step] | plan new | speed-up | CPU old [µs/run-step] | CPU new "
        "| bound old [m] | bound new [m] | new / old | t50 old [s] | t50 new | t50 gradient | new / gradient "
        "| infeasible old / new / gradient |"
    )
    print(head)
    print("|" + "|".join([":---"] + ["---:"] * (head.count("|") - 2)) + "|")
    rows = []
    for cell in args.cells.split(",") if args.cells else []:
        scen, crit = cell.rsplit("-", 1)
        pb = sp.problem_of(scen)
        r_old = earlier[cell] if cell in earlier else run_cell(pb, old, crit, args.runs)
        if args.only_old:
            rows.append({"cell": cell, "old": r_old, "load": os.getloadavg()})
            print(
                f"| {cell} | {r_old['plan_us']:.0f} | {r_old['bound']:.4g} | {r_old['t50']} | {r_old['infeasible']} |"
            )
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1))
            continue
        r_new = run_cell(pb, "mission", crit, args.runs)
        r_grad = run_cell(pb, "gradient", crit, args.runs)
        rows.append({"cell": cell, "old": r_old, "new": r_new, "gradient": r_grad, "load": os.getloadavg()})
        print(
            f"| {cell} | {r_old['plan_us']:.0f} | {r_new['plan_us']:.0f} | {r_old['plan_us'] / r_new['plan_us']:.1f}x "
            f"| {r_old['cpu_us']:.0f} | {r_new['cpu_us']:.0f} "
            f"| {r_old['bound']:.4g} | {r_new['bound']:.4g} | {_ratio(r_new['bound'], r_old['bound'])} "
            f"| {r_old['t50']} | {r_new['t50']} | {r_grad['t50']} | {_ratio(r_new['t50'], r_grad['t50'])} "
            f"| {r_old['infeasible']} / {r_new['infeasible']} / {r_grad['infeasible']} |",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.only_old:
        return
    worst = max(r["new"]["plan_us"] for r in rows)
    spread = [r["new"]["bound"] / r["old"]["bound"] for r in rows]
    print(
        f"\nnew: at most {worst:.0f} µs/run-step; final bound new / old {min(spread):.3f}-{max(spread):.3f}; "
        f"load average at end {os.getloadavg()}"
    )


if __name__ == "__main__":
    main()
